"""Statistics over the members of a set (NumPy, on the metrics of their runs, MODEL.md §7).

- `summarize`: mean and population std of every key over the runs that did not diverge;
  for `score` (the keys of `intervals`) also a 95 % percentile-bootstrap interval of the
  mean (`bootstrap_interval`, seeded); `v_rms.pooled`, the set's budget
  (`pooled_v_rms`); `settling_s.median` and `settling_s.settled` (the fraction of runs
  that settle).
- `pooled_v_rms`: the budget of a set, the root of the mean of its members' squared v_rms.
- `bound_fraction`: (1 − score) / (1 − score_bound), which needs the bound at the run's
  (or the set's pooled) budget (`flexjax.bound`); here the formula, with 0 for zero
  voltage.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flexjax.divergence import STATUS_KEYS

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "CONFIDENCE",
    "bootstrap_interval",
    "bound_fraction",
    "pooled_v_rms",
    "summarize",
]

CONFIDENCE = 0.95  # of the bootstrap interval of a set's mean score
BOOTSTRAP_RESAMPLES = 10_000


def bound_fraction(score: float, score_bound: float, v_rms: float | None = None) -> float:
    """(1 − score) / (1 − score_bound): the share of the bound's reduction that a run (or
    a set) achieves, with `score_bound` the bound's score at the same budget (a run's own
    v_rms; a set's pooled v_rms with its mean score, `pooled_v_rms`). A zero-voltage run
    (`v_rms` == 0, where the bound's score is 1 too) has 0 by convention.

    Raises ValueError when `score_bound` ≥ 1 at a non-zero budget (no headroom: the
    fraction is undefined)."""
    if v_rms is not None and float(v_rms) == 0.0:
        return 0.0
    headroom = 1.0 - float(score_bound)
    if not headroom > 0:
        raise ValueError(f"score_bound={score_bound!r} leaves no headroom at v_rms={v_rms!r} V")
    return (1.0 - float(score)) / headroom


def pooled_v_rms(v_rms: Sequence[float] | np.ndarray) -> float:
    """The budget of a set (MODEL.md §7): the root of the mean of its members' squared
    v_rms (V)."""
    v = np.asarray(v_rms, dtype=float)
    if v.ndim != 1 or not v.size or not (np.isfinite(v).all() and (v >= 0).all()):
        raise ValueError(f"v_rms must be one or more finite values ≥ 0, got {v}")
    return float(np.sqrt(np.mean(v**2)))


def bootstrap_interval(
    values: Sequence[float] | np.ndarray,
    level: float = CONFIDENCE,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (the members of a set):
    `n_resamples` resamples of the members with replacement, drawn by
    `numpy.random.default_rng(seed)` (the same seed gives the same interval), and the
    (1 ∓ level)/2 quantiles of their means. One member gives [x, x]."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 1 or not x.size or not np.isfinite(x).all():
        raise ValueError(f"values must be one or more finite numbers, got {x}")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(int(n_resamples), x.size))].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


def summarize(
    runs: Sequence[Mapping[str, Any]], seed: int = 0, intervals: Sequence[str] = ("score",)
) -> dict[str, Any]:
    """Mean of each metric over the non-diverged runs, its spread as "KEY.std" (population
    std, numpy's default), "n_runs" and "n_diverged".

    A key with no numeric value among those runs gets None for both; a key with an `inf`
    value (an unsettled run) gets mean and std `inf`. For each key of `intervals` with
    finite values, "KEY.ci_low" and "KEY.ci_high": the 95 % bootstrap interval of the
    mean (`bootstrap_interval` with `seed`). With "v_rms": "v_rms.pooled", the set's
    budget (`pooled_v_rms`). With "settling_s": "settling_s.median" and
    "settling_s.settled", the fraction of the runs whose settling time is finite.
    """
    runs = list(runs)
    ok = [r for r in runs if not r.get("diverged", False)]
    keys: dict[str, None] = {}
    for r in runs:
        keys.update(dict.fromkeys(k for k in r if k not in STATUS_KEYS))
    out: dict[str, Any] = {"n_runs": len(runs), "n_diverged": len(runs) - len(ok)}
    extra: dict[str, Any] = {}
    for key in keys:
        values = np.array([r[key] for r in ok if r.get(key) is not None], dtype=float)
        if values.size == 0:
            mean = std = None
        elif not np.isfinite(values).all():
            if np.isnan(values).any():
                raise ValueError(f"metric {key!r} has NaN values")
            mean = std = math.inf
        else:
            mean, std = float(values.mean()), float(values.std())
        out[key] = mean
        out[f"{key}.std"] = std
        finite = values.size > 0 and bool(np.isfinite(values).all())
        if key in intervals:
            low, high = bootstrap_interval(values, seed=seed) if finite else (None, None)
            extra[f"{key}.ci_low"], extra[f"{key}.ci_high"] = low, high
        if key == "v_rms":
            extra["v_rms.pooled"] = pooled_v_rms(values) if finite else None
        if key == "settling_s":
            extra["settling_s.median"] = float(np.median(values)) if values.size else None
            settled = float(np.mean(np.isfinite(values))) if values.size else None
            extra["settling_s.settled"] = settled
    out.update(extra)
    return out
