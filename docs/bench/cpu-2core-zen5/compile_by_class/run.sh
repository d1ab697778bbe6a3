cd /work/main; source .venv/bin/activate
for p in youla_mad youla residual_mlp residual_lstm mlp lstm; do
  youla bench --plant analytic --policy $p --seeds 5 --batch 16 --epochs 2 --no-cache --out /tmp/pc/$p.json > /tmp/pc/$p.log 2>&1
done
youla bench --plant analytic --policy youla_mad,youla,residual_mlp,residual_lstm,mlp,lstm --seeds 5 --batch 16 --epochs 2 --no-cache --out /tmp/pc/all.json > /tmp/pc/all.log 2>&1
echo done > /tmp/pc/done
