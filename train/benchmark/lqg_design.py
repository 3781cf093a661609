"""The design choice of the LQG baseline's Kalman filter, made on validation members.

`flexjax.control.lqg`'s filter needs the process noise σ_f, the standard deviation of the
unmodelled modal force per unit modal mass (the β̇² term, and on a perturbed plant the
mismatch of its frequencies and mode shapes with the nominal model). It is a design knob,
not a property of the benchmark: it is chosen here on members of the sampler's
"validation" split (random smooth, point-to-point and perturbed plants of their own
draws; never a test member), at the benchmark's conditions (5 mV, 1 ms), P = 0, as the
σ_f whose mean score over the sets and the efforts `EFFORTS` is least (a diverged set
counts as no control, 1); within a relative `TIE` of the least, the largest σ_f (the
most feedback: the filter that trusts the sensors most). `train.families.LQG_FORCE_NOISE` records the choice;
`python -m train.lqg_design` reruns the selection and prints its table.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ..harness import HarnessConfig, evaluate, make_suite, profiles
from . import families

CANDIDATES = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # σ_f, modal force per unit modal mass
TIE = 1e-3  # mean scores within this relative distance of the least are a tie
EFFORTS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7)  # e, 1/V² per period and patch


def select_force_noise(
    quick: bool = False,
    candidates: Sequence[float] = CANDIDATES,
    efforts: Sequence[float] = EFFORTS,
    log: Callable[[str], None] = print,
) -> tuple[float, dict[float, dict[float, dict[str, float]]]]:
    """(σ_f with the least mean score (ties: the largest), σ_f → effort → set → score (nan: diverged)) on the
    validation members (module docstring); `quick`: the test set's quick sizes."""

    config = HarnessConfig(split="validation", **profiles.suite_sizes(quick))
    suite = make_suite(config)
    reference = evaluate(suite, {})
    table: dict[float, dict[float, dict[str, float]]] = {}
    means = {}
    for force_noise in candidates:
        family = families.lqg_family(suite, 0, force_noise)
        table[force_noise] = {}
        for effort in efforts:
            label = f"lqg@{force_noise:g},{effort:g}"
            runs = evaluate(suite, {label: family(effort)}, reference=reference).runs[label]
            table[force_noise][effort] = {
                name: (float("nan") if any(m["diverged"] for m in members)
                       else float(np.mean([m["score"] for m in members])))
                for name, members in runs.items()
            }  # fmt: skip
            log(f"σ_f {force_noise:g}, e {effort:g}: " + ", ".join(
                f"{k} {v:.4f}" for k, v in table[force_noise][effort].items()))  # fmt: skip
        scores = [np.nan_to_num(v, nan=1.0) for row in table[force_noise].values()
                  for v in row.values()]  # fmt: skip
        means[force_noise] = float(np.mean(scores))
    least = min(means.values())
    best = max(k for k, v in means.items() if v <= least * (1 + TIE))
    log("mean score: " + ", ".join(f"σ_f {k:g} {v:.4f}" for k, v in means.items())
        + f"; chosen σ_f = {best:g}")  # fmt: skip
    return best, table
