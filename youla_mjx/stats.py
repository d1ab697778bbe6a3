"""Statistics of a comparison over seeds: per class a bootstrap confidence interval of the mean final loss, the
median and IQR of the final loss and of epochs to a loss threshold; per pair of classes a one-sided
Mann-Whitney U test.

Everything is computed from the per-seed numbers alone (scipy.stats: ``bootstrap``, ``mannwhitneyu``), so a
reader can recompute it from ``summary.json``. Two conventions make diverged and slow seeds count as what they
are, rather than drop out:

* a non-finite final loss (a diverged seed) ranks as +inf: worse than every finite loss in the U test and
  the quartiles (a quartile that falls on such seeds is reported as missing), and it makes the mean and its
  interval non-finite (reported as missing);
* a seed that never gets below the threshold has epochs-to-threshold +inf: it ranks after every seed that
  does, and a median or quartile that falls on such seeds is +inf (reported as missing, with the count of
  seeds that got there beside it).
"""

from __future__ import annotations

import inspect
import itertools
import math
from typing import Mapping, Sequence

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95
N_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
METRICS = ("final_loss", "epochs_to_3")

# scipy 1.15 named the bootstrap's generator `rng`; older releases call it `random_state`
_RNG_ARG = "rng" if "rng" in inspect.signature(sps.bootstrap).parameters else "random_state"


def _finite_or_none(v) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def as_ranked(values: Sequence) -> np.ndarray:
    """Float array with None and non-finite entries as +inf (diverged or never reached: the worst rank)."""
    return np.array([np.inf if v is None or not math.isfinite(v) else float(v) for v in values], float)


def mean_ci(values: Sequence[float], confidence: float = CONFIDENCE) -> tuple[float | None, list | None]:
    """``(mean, [lo, hi])``: the mean and its BCa bootstrap interval (``N_RESAMPLES`` resamples, a fixed
    seed). Seeds that all agree give [mean, mean]; one seed, or a non-finite value, gives no interval."""
    x = as_ranked(values)
    if x.size == 0 or not np.all(np.isfinite(x)):
        return None, None
    mean = float(np.mean(x))
    if x.size < 2:
        return mean, None
    if np.all(x == x[0]):
        return mean, [mean, mean]
    res = sps.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=N_RESAMPLES, method="BCa",
                        **{_RNG_ARG: np.random.default_rng(BOOTSTRAP_SEED)})
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(lo) and math.isfinite(hi)):  # BCa undefined (e.g. two distinct values): percentile
        res = sps.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=N_RESAMPLES,
                            method="percentile", **{_RNG_ARG: np.random.default_rng(BOOTSTRAP_SEED)})
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return mean, [lo, hi]


def _quantile(x: np.ndarray, q: float) -> float:
    """numpy's linear quantile of finite and +inf entries, +inf where it sits on or interpolates toward a
    +inf entry (numpy's own rule gives NaN there: inf - inf, or inf times a zero weight)."""
    if x.size == 0:
        return float("nan")
    s = np.sort(x)
    h = (s.size - 1) * q
    lo = int(math.floor(h))
    if h == lo or math.isinf(s[lo]):
        return float(s[lo])
    if math.isinf(s[lo + 1]):
        return math.inf
    return float(np.quantile(s, q))


def _quartiles(values: Sequence) -> tuple[float | None, float | None, float | None]:
    """(q25, median, q75) of ``values`` ranked as :func:`as_ranked`; None where one falls on a +inf entry."""
    x = as_ranked(values)
    return tuple(_finite_or_none(_quantile(x, q)) for q in (0.25, 0.5, 0.75))


def class_stats(final_losses: Sequence[float], epochs_to_3: Sequence[int | None],
                goal_rates: Sequence[float]) -> dict:
    """Per-class statistics over its seeds: ``final_loss_mean``, ``final_loss_ci95`` ([lo, hi]),
    ``final_loss_median`` and ``final_loss_iqr`` ([q25, q75]; a diverged seed ranks as +inf, and an entry
    that falls on such seeds is None), ``epochs_to_3_median``, ``epochs_to_3_iqr`` (the same, for seeds that
    never got below 3), ``epochs_to_3_reached`` (how many did), ``goal_rate_mean`` and ``n_seeds``.

    One seed that leaves the basin can end at 1e5 times the others' loss and carry the mean with it; the
    median and quartiles move at most to a neighbouring seed's value."""
    mean, ci = mean_ci(final_losses)
    f25, fmed, f75 = _quartiles(final_losses)
    q25, med, q75 = _quartiles(epochs_to_3)
    return {"n_seeds": len(final_losses), "final_loss_mean": mean, "final_loss_ci95": ci,
            "final_loss_median": fmed, "final_loss_iqr": [f25, f75],
            "epochs_to_3_median": med, "epochs_to_3_iqr": [q25, q75],
            "epochs_to_3_reached": int(np.sum(np.isfinite(as_ranked(epochs_to_3)))),
            "goal_rate_mean": _finite_or_none(float(np.mean(goal_rates))) if len(goal_rates) else None}


def below(a: Sequence, b: Sequence) -> dict | None:
    """One-sided Mann-Whitney U test of "a ends below b" (``alternative="less"``) on the ranked values
    (:func:`as_ranked`): ``{u, p_value, effect_size}`` with ``u`` scipy's U statistic of ``a`` and
    ``effect_size`` = P(a < b) + P(a = b) / 2 = 1 - u / (n_a n_b), the probability that a seed of ``a`` ends
    below one of ``b``. None when either side has no seed."""
    x, y = as_ranked(a), as_ranked(b)
    if x.size == 0 or y.size == 0:
        return None
    if np.all(np.concatenate([x, y]) == x[0]):  # no information: every value tied
        return {"u": float(x.size * y.size) / 2.0, "p_value": 1.0, "effect_size": 0.5}
    with np.errstate(invalid="ignore"):  # inf - inf in scipy's tie handling of never-reached seeds
        res = sps.mannwhitneyu(x, y, alternative="less")
    u = float(res.statistic)
    return {"u": u, "p_value": float(res.pvalue), "effect_size": 1.0 - u / (x.size * y.size)}


def comparisons(per_class: Mapping[str, Mapping[str, Sequence]]) -> list[dict]:
    """Every ordered pair (a, b) of classes and every metric of :data:`METRICS` that both have:
    ``[{a, b, metric, alternative: "less", u, p_value, effect_size}]`` (:func:`below`). ``per_class``:
    ``{class: {metric: per-seed values}}``."""
    out = []
    for a, b in itertools.permutations(per_class, 2):
        for metric in METRICS:
            if metric in per_class[a] and metric in per_class[b]:
                test = below(per_class[a][metric], per_class[b][metric])
                if test is not None:
                    out.append({"a": a, "b": b, "metric": metric, "alternative": "less", **test})
    return out


DIVERGENCE_FACTOR = 10.0


def divergence(loss_curve: Sequence, eval_history: Mapping, seed: int, skipped_epochs: Sequence[int] = ()
               ) -> dict | None:
    """Whether one seed's training diverged -- its loss rose more than :data:`DIVERGENCE_FACTOR` times above its
    best after the best epoch (or stopped being finite) -- and why, from the certificate at the first
    evaluation at or after that epoch (``eval_history``: ``epochs`` and per-seed lists ``certified``,
    ``stability_margin``, ``map_margin`` as ``summary.json`` holds them). None when it did not diverge.

    Returns ``{best_epoch, best_loss, epoch, loss, eval_epoch, cause}``, epochs 1-based as in
    ``epochs_to_3``. ``cause`` is one of ``"non-finite updates"`` (updates were skipped from the best epoch
    on), ``"ODE unstable"`` (the loop's margin at the origin is >= 0), ``"RK4 map unstable"`` (the ODE is
    certified, its simulated RK4 step is not: a mode beyond RK4's stability region), ``"no equilibrium"``
    (both margins < 0, yet the origin is no equilibrium of the loop), ``"basin"`` (certified there: the
    origin is still locally exponentially stable, and the training states left its basin of attraction), or
    ``"not evaluated"`` (no evaluation after the rise)."""
    loss = as_ranked(loss_curve)
    finite = np.isfinite(loss)
    if not finite.any():
        return None
    best = int(np.argmin(np.where(finite, loss, np.inf)))
    after = np.flatnonzero(~(loss[best + 1:] <= DIVERGENCE_FACTOR * loss[best]))
    if after.size == 0:
        return None
    k = best + 1 + int(after[0])
    out = {"best_epoch": best + 1, "best_loss": float(loss[best]), "epoch": k + 1,
           "loss": _finite_or_none(loss[k]), "eval_epoch": None}
    if any(best + 1 <= e <= k + 1 for e in skipped_epochs):
        return {**out, "cause": "non-finite updates"}
    evals = [i for i, e in enumerate(eval_history.get("epochs", [])) if e >= k + 1]
    if not evals:
        return {**out, "cause": "not evaluated"}
    i = evals[0]
    def value(key):  # the seed's value at evaluation i (None where the history holds none)
        per_eval = eval_history.get(key) or []
        return per_eval[i][seed] if i < len(per_eval) and per_eval[i] is not None else None

    margin, map_margin, certified = value("stability_margin"), value("map_margin"), value("certified")
    out["eval_epoch"] = int(eval_history["epochs"][i])
    if certified:
        cause = "basin"
    elif margin is None or not math.isfinite(margin) or margin >= 0:
        cause = "ODE unstable"
    elif map_margin is not None and (not math.isfinite(map_margin) or map_margin >= 0):
        cause = "RK4 map unstable"
    else:
        cause = "no equilibrium"
    return {**out, "cause": cause}


__all__ = ["class_stats", "comparisons", "below", "mean_ci", "as_ranked", "divergence", "CONFIDENCE"]
