cd /work/main; source .venv/bin/activate
P=youla_mad,youla,residual_mlp,residual_lstm,mlp,lstm
for v in b1 f1 w1 b2 f2 w2; do
  case $v in b*) F="";; f*) F="--xla_cpu_enable_concurrency_optimized_scheduler=false";; w*) F="--xla_cpu_prefer_vector_width=512";; esac
  XLA_FLAGS="$F" /usr/bin/time -v youla bench --plant analytic --policy $P --seeds 5 --batch 16 --epochs 15 --no-cache --out /tmp/cf/$v.json > /tmp/cf/$v.log 2>&1
done
echo done > /tmp/cf/done2
