"""The one evaluator: `evaluate(suite, candidates)` runs every candidate on every member set
(no control first: the references) and `set_metrics` turns each set's records into
MODEL.md §7's metrics by the same code for every candidate."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from flexjax.control import no_control
from flexjax.metrics import (
    PeriodCosts,
    quasi_static_share,
    reference_from_uncontrolled,
    rollout_metrics,
    summarize,
)

from .runners import Candidate, Classical, Policy, run_classical, run_policy
from .suite import (
    NOMINAL_SETS,
    Records,
    Suite,
    _deflection_and_estimate,
    _quasi_static_q,
    _residual_periods,
)


def set_metrics(
    suite: Suite, name: str, records: Records, reference: Records | None = None
) -> list[dict[str, Any]]:
    """MODEL.md §7 metrics of each member of set `name` (`flexjax.metrics.rollout_metrics`:
    tip deflection, losses, score, voltages, the limit-cycle check); `reference` is the
    uncontrolled records of the same set, with the same plants and noise draws (None:
    `records` are the uncontrolled run, whose runs then also carry `qs_share`)."""
    s = suite.set(name)
    uncontrolled = reference is None
    reference = records if reference is None else reference
    period = suite.params.control_period
    t = np.arange(s.n_samples) * period
    tip = np.asarray(suite.nominal.tip_shapes)
    omega = np.asarray(s.constants.omega)
    residual = _residual_periods(suite, s)
    v_saturation = float(suite.params.v_saturation)
    w_patch, q_hat = _deflection_and_estimate(s, suite.modal_filter, records.q)
    _, q_hat_ref = _deflection_and_estimate(s, suite.modal_filter, reference.q)
    q_qs = _quasi_static_q(suite, s) if uncontrolled else None
    out = []
    for b in range(s.size):
        freqs = omega[b, :, :2] / (2 * math.pi)
        end = float(s.motion_end_s[b])
        ref_costs = PeriodCosts(reference.cost_vib[b], reference.cost_voltage[b], residual[b])
        ref = reference_from_uncontrolled(
            t, reference.q[b], q_hat_ref[b], shapes=tip, motion_end_s=end,
            frequencies_hz=freqs, costs=ref_costs,
        )  # fmt: skip
        costs = PeriodCosts(records.cost_vib[b], records.cost_voltage[b], residual[b])
        m = rollout_metrics(
            t, records.q[b], records.q_dot[b], records.v_act[b], w_patch[b], q_hat[b],
            omega=omega[b], shapes=tip, motion_end_s=end, reference=ref, costs=costs,
            v_saturation=v_saturation, hold_last=True,
        )  # fmt: skip
        if uncontrolled:
            share = quasi_static_share(t, records.q[b], q_qs[b], tip, end)
            m.update(dict.fromkeys(share) if m["diverged"] else share)
        out.append(m)
    return out


@dataclasses.dataclass
class Evaluation:
    """Per candidate and set: the per-member metrics, and the members' ids."""

    runs: dict[str, dict[str, list[dict[str, Any]]]]  # candidate → set → members
    member_ids: dict[str, list[str]]  # set → ids
    records: dict[str, dict[str, Records]]  # candidate → set → records (kept when asked)

    def summary(self, candidate: str, sets: Sequence[str] = NOMINAL_SETS) -> dict[str, Any]:
        """`flexjax.metrics.summarize` over the members of `sets`: mean and KEY.std of
        every key, the score's 95 % bootstrap interval (seed 0), the pooled v_rms."""
        runs = [
            m for name in sets if name in self.runs[candidate] for m in self.runs[candidate][name]
        ]
        return summarize(runs)


def evaluate(
    suite: Suite,
    candidates: Mapping[str, Candidate],
    mesh: jax.sharding.Mesh | None = None,
    keep_records: bool = False,
    log: Callable[[str], None] | None = None,
    reference: Evaluation | None = None,
) -> Evaluation:
    """Every candidate on every set of the suite. The relative metrics need "none": it
    runs first (added when missing), unless `reference`, an earlier evaluation of the
    same suite, supplies its records."""
    candidates = dict(candidates)
    uncontrolled: dict[str, Records] = {}
    if reference is not None and "none" not in candidates:
        uncontrolled = dict(reference.records["none"])
    elif "none" not in candidates:
        candidates = {"none": Classical(no_control), **candidates}
    else:
        candidates = {"none": candidates.pop("none"), **candidates}
    runs: dict[str, dict[str, list]] = {name: {} for name in candidates}
    records: dict[str, dict[str, Records]] = {name: {} for name in candidates}
    for s in suite.sets:
        for name, candidate in candidates.items():
            if log is not None:
                log(f"  {name} on {s.name} ({s.size} members)")
            if isinstance(candidate, Classical):
                rec = run_classical(suite, s.name, candidate, mesh=mesh)
            elif isinstance(candidate, Policy):
                rec = run_policy(suite, s.name, candidate)
            else:
                raise TypeError(f"candidate {name!r} is neither Classical nor Policy")
            if name == "none":
                uncontrolled[s.name] = rec
            reference_records = None if name == "none" else uncontrolled[s.name]
            runs[name][s.name] = set_metrics(suite, s.name, rec, reference_records)
            if keep_records or name == "none":
                records[name][s.name] = rec
    return Evaluation(
        runs=runs, member_ids={s.name: s.member_ids() for s in suite.sets}, records=records
    )
