"""Statistics of a compare (youla_mjx.stats, youla_train.app.add_statistics) and the per-seed figure."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats as sps

from youla_train import app
from youla_mjx import stats


def test_class_stats_count_never_reached_and_diverged_seeds_as_the_worst():
    st = stats.class_stats([2.4, 2.5, 2.3, 2.6, 2.45], [40, None, 60, 33, None], [1.0, 1.0, 0.5, 1.0, 1.0])
    # sorted epochs 33, 40, 60, never, never: the median is a seed that got there, the upper quartile is not
    assert st["epochs_to_3_median"] == 60.0 and st["epochs_to_3_iqr"] == [40.0, None]
    assert st["epochs_to_3_reached"] == 3 and st["n_seeds"] == 5 and st["goal_rate_mean"] == pytest.approx(0.9)
    assert st["final_loss_mean"] == pytest.approx(2.45)
    lo, hi = st["final_loss_ci95"]
    assert 2.3 <= lo < 2.45 < hi <= 2.6
    want = sps.bootstrap((np.array([2.4, 2.5, 2.3, 2.6, 2.45]),), np.mean, n_resamples=stats.N_RESAMPLES,
                         method="BCa", **{stats._RNG_ARG: np.random.default_rng(stats.BOOTSTRAP_SEED)})
    assert [lo, hi] == [want.confidence_interval.low, want.confidence_interval.high]
    assert st["final_loss_median"] == 2.45 and st["final_loss_iqr"] == [2.4, 2.5]
    # a diverged seed: no mean, no interval (never a mean of the survivors); it ranks last for the quartiles
    st = stats.class_stats([2.4, float("nan"), 2.5], [3, 4, 5], [1.0, 0.0, 1.0])
    assert st["final_loss_mean"] is None and st["final_loss_ci95"] is None
    assert st["final_loss_median"] == 2.5 and st["final_loss_iqr"] == [2.45, None]
    # a seed that left the basin with a finite loss carries the mean, not the median
    st = stats.class_stats([2.4, 2.5, 3.55e5, 2.3, 2.45], [3, 4, 5, 6, 7], [1.0] * 5)
    assert st["final_loss_mean"] > 7e4 and st["final_loss_median"] == 2.45 and st["final_loss_iqr"] == [2.4, 2.5]
    # one seed: no interval; seeds that agree: a point interval
    assert stats.class_stats([2.4], [None], [1.0])["final_loss_ci95"] is None
    assert stats.class_stats([3.0, 3.0], [None, None], [1.0, 1.0])["final_loss_ci95"] == [3.0, 3.0]
    assert stats.class_stats([3.0, 3.0], [None, None], [1.0, 1.0])["epochs_to_3_median"] is None
    # a quartile between a seed that got there and one that never did is "never", on either side of the midpoint
    assert stats.class_stats([2.0] * 3, [10, 20, None], [1.0] * 3)["epochs_to_3_iqr"] == [15.0, None]
    assert stats.class_stats([2.0] * 4, [10, 20, 30, None], [1.0] * 4)["epochs_to_3_iqr"] == [17.5, None]
    assert stats.class_stats([2.0] * 6, [10, 20, 30, 40, None, None], [1.0] * 6)["epochs_to_3_iqr"] == [22.5, None]


def test_mann_whitney_below_is_one_sided_with_the_probability_of_ending_below():
    t = stats.below([1, 2, 3], [4, 5, 6])
    assert t == {"u": 0.0, "p_value": pytest.approx(0.05), "effect_size": 1.0}  # exact: 1 of C(6, 3) orders
    t = stats.below([4, 5, 6], [1, 2, 3])
    assert t["p_value"] == pytest.approx(1.0) and t["effect_size"] == 0.0
    # a diverged or never-reached seed ranks last
    assert stats.below([1.0, 2.0], [float("nan"), 3.0])["effect_size"] == 1.0
    assert stats.below([None, None], [5, 6])["effect_size"] == 0.0
    tie = stats.below([None, None], [None, None])
    assert tie == {"u": 2.0, "p_value": 1.0, "effect_size": 0.5}


def _summary():
    rng = np.random.default_rng(1)
    policies = {}
    for name, base in (("youla_mad", 2.3), ("residual_lstm", 2.6), ("lqr", 19.0)):
        seeds = []
        for s in range(6):
            fl = float(base + 0.1 * rng.normal()) if name != "lqr" else 19.0
            seeds.append({"seed": s, "final_loss": fl, "epochs_to_3": None if name == "lqr" else int(30 + 10 * s),
                          "goal_rate": 1.0, "loss_curve": [] if name == "lqr" else list(np.linspace(10, fl, 20)),
                          "failed": False, "certified": name != "residual_lstm", "stability_margin": -0.5,
                          "map_margin": -0.5, "eval_cost": 3.0, "collision_rate": 0.9, })
        policies[name] = {"n_params": 7000, "seeds": seeds, "final_loss": {"mean": 0.0, "min": 0.0, "max": 0.0}}
    return {"config": {"plant": "analytic", "preset": "reference", "seeds": 6, "epochs": 20}, "policies": policies}


def test_summary_statistics_are_reproducible_from_the_per_seed_numbers():
    summary = json.loads(json.dumps(app.add_statistics(_summary())))  # as summary.json holds it
    for name, p in summary["policies"].items():
        seeds = p["seeds"]
        assert p["stats"] == stats.class_stats([s["final_loss"] for s in seeds], [s["epochs_to_3"] for s in seeds],
                                               [s["goal_rate"] for s in seeds])
    by = {(c["a"], c["b"], c["metric"]): c for c in summary["comparisons"]}
    assert len(by) == 3 * 2 * 2
    c = by["youla_mad", "residual_lstm", "final_loss"]
    a = [s["final_loss"] for s in summary["policies"]["youla_mad"]["seeds"]]
    b = [s["final_loss"] for s in summary["policies"]["residual_lstm"]["seeds"]]
    want = sps.mannwhitneyu(a, b, alternative="less")
    assert c["u"] == want.statistic and c["p_value"] == want.pvalue and c["alternative"] == "less"
    assert c["effect_size"] == pytest.approx(1 - want.statistic / 36)
    assert by["youla_mad", "lqr", "epochs_to_3"]["effect_size"] == 1.0  # LQR's seeds never train below 3
    md = app.table({**summary, "wall_s": 1.0})
    assert "final loss mean [95 % CI] | final loss median (IQR)" in md
    assert "| lqr | 19.000 [19.000, 19.000] | 19.000 (19.000-19.000) | never (never-never) | 0/6 |" in md
    st = summary["policies"]["youla_mad"]["stats"]
    f25, f75 = st["final_loss_iqr"]
    assert f"| youla_mad | {st['final_loss_mean']:.3f} [" in md
    assert f"| {st['final_loss_median']:.3f} ({f25:.3f}-{f75:.3f}) | 55 (" in md
    # a seed whose final loss is not finite ranks last: the upper quartile falls on it
    summary["policies"]["lqr"]["seeds"][0]["final_loss"] = None
    summary["policies"]["lqr"]["seeds"][1]["final_loss"] = None
    md = app.table({**app.add_statistics(summary), "wall_s": 1.0})
    assert "| lqr | — [—] | 19.000 (19.000-failed) | never (never-never) | 0/6 |" in md
    assert f"| residual_lstm | {c['p_value']:.3g} ({c['effect_size']:.2f}) |" in md


def test_seed_distributions_figure(tmp_path):
    from youla_viz import figures

    summary = app.add_statistics(_summary())
    summary["policies"]["youla_mad"]["seeds"][0]["final_loss"] = math.nan  # a diverged seed is drawn too
    out = figures.seed_distributions(summary, tmp_path / "seed_distributions.png")
    assert out.stat().st_size > 10_000
    import matplotlib.image

    h, w = matplotlib.image.imread(out).shape[:2]
    assert w > 1000 and h > 200


def _history(certified, margin, map_margin):
    """An eval history of two seeds evaluated at epochs 0, 10, 20, 30; seed 1 gets the given values at 20."""
    base = {"epochs": [0, 10, 20, 30], "certified": [[True, True]] * 4, "stability_margin": [[-0.5, -0.5]] * 4,
            "map_margin": [[-0.5, -0.5]] * 4}
    for key, v in (("certified", certified), ("stability_margin", margin), ("map_margin", map_margin)):
        base[key] = [row[:] for row in base[key]]
        base[key][2][1] = v
    return base


@pytest.mark.parametrize("certified,margin,map_margin,cause", [
    (True, -0.5, -0.5, "basin"), (False, 0.3, 0.4, "ODE unstable"), (False, -0.5, 2.0, "RK4 map unstable"),
    (False, -0.5, -0.5, "no equilibrium"), (False, None, None, "ODE unstable")])
def test_a_diverging_seed_is_found_and_its_cause_read_from_the_next_certificate(certified, margin, map_margin,
                                                                               cause):
    curve = [10.0, 5.0, 3.0, 2.0] + [2.1] * 10 + [30.0, 4e5] + [4e5] * 10  # best 2.0 at epoch 4, 30 > 20 at 15
    d = stats.divergence(curve, _history(certified, margin, map_margin), seed=1)
    assert d == {"best_epoch": 4, "best_loss": 2.0, "epoch": 15, "loss": 30.0, "eval_epoch": 20, "cause": cause}
    # the other seed's certificate is not read for this one
    assert stats.divergence(curve, _history(certified, margin, map_margin), seed=0)["cause"] == "basin"


def test_divergence_needs_a_tenfold_rise_after_the_best_epoch():
    assert stats.divergence([10.0, 5.0, 2.0, 19.9, 3.0], {"epochs": [5]}, seed=0) is None  # 19.9 < 10 x 2
    assert stats.divergence([100.0, 5.0, 2.0], {}, seed=0) is None                        # falling: no rise
    d = stats.divergence([3.0, 2.0, float("nan")], {"epochs": [0]}, seed=0)              # non-finite counts
    assert d["epoch"] == 3 and d["loss"] is None and d["cause"] == "not evaluated"
    d = stats.divergence([3.0, 2.0, 50.0], {"epochs": [3]}, seed=0, skipped_epochs=[3])
    assert d["cause"] == "non-finite updates"
