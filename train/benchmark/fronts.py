"""Fronts of controller families across voltage budgets (MODEL.md §7 "The comparison").

A family is swept over its effort knob (λ for EMC and IMSC, the objective's effort weight
for tuned controllers); each knob value is one harness candidate, scored on every member
of every set. A `FrontPoint` is one knob on one set: the members' scores and v_rms (what
the paired comparisons need), its pooled budget (`flexjax.metrics.pooled_v_rms`), its
mean score with a bootstrap interval and, given the set's bound (`train.floor`), its
bound_fraction. `envelope` keeps a family's Pareto points (each scores lower than every
cheaper one); a point with a diverged member is dropped whole, never averaged over the
rest (MODEL.md §7).

Choices MODEL.md leaves open, made here:
- A λ sweep runs from the largest λ (least voltage) down and stops at the first λ at
  which a member of any set diverges; that λ is reported (`Sweep.first_diverged`).
- Comparing two envelopes at a budget interpolates the reference's members' scores
  linearly in log budget between its two envelope points around that budget
  (`interpolate`); outside the reference's range there is no comparison.
- "Below" (`below`) means the 95 % interval of the paired differences (point minus
  reference at the point's budget, member by member) lies under 0.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from flexjax.metrics import bootstrap_interval, bound_fraction, pooled_v_rms

from .floor import bound_fractions

__all__ = [
    "CSV_COLUMNS",
    "REPORT_BUDGETS",
    "TARGET_BUDGETS",
    "TARGET_FRACTION",
    "best_within_preview",
    "FrontPoint",
    "Sweep",
    "at_budget",
    "below",
    "budget_table",
    "csv_rows",
    "envelope",
    "interpolate",
    "lowest",
    "paired_difference",
    "points_of",
    "sweep",
]


@dataclasses.dataclass(frozen=True)
class FrontPoint:
    """One knob value of one family on one set (per-member tuples in member order)."""

    family: str
    knob: float
    set_name: str
    scores: tuple[float, ...] | None  # None: a member diverged
    v_rms: tuple[float, ...] | None  # V
    v_peak: float | None  # the largest over the members, V
    bound_fractions: tuple[float, ...] | None = None  # per member, at its own budget
    set_bound_fraction: float | None = None  # the set's, at the pooled budget
    diverged: str | None = None  # "member b at t s: reason" of the first diverged member

    @property
    def budget(self) -> float:
        """The pooled v_rms of the members (V)."""
        return pooled_v_rms(self.v_rms)

    @property
    def score(self) -> float:
        return float(np.mean(self.scores))

    def interval(self, seed: int = 0) -> tuple[float, float]:
        """The 95 % bootstrap interval of the mean score over the members."""
        if len(self.scores) < 2:
            return self.score, self.score
        return bootstrap_interval(self.scores, seed=seed)


def points_of(
    family: str,
    knob: float,
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    bounds: Mapping[str, Any] | None = None,
) -> list[FrontPoint]:
    """The `FrontPoint` of each set from the harness's runs (set → member metrics).
    `bounds` (set → `train.floor` result: (SetFloor, fronts, loss_vib_none)) adds the
    bound fractions."""

    out = []
    for set_name, members in runs.items():
        bad = [(b, m) for b, m in enumerate(members) if m["diverged"]]
        if bad:
            b, m = bad[0]
            reason = m.get("diverged_reason") or "diverged"
            out.append(FrontPoint(family, knob, set_name, None, None, None,
                                  diverged=f"member {b} at {m['diverged_at_s']:.4g} s: {reason}"))  # fmt: skip
            continue
        scores = tuple(float(m["score"]) for m in members)
        v_rms = tuple(float(m["v_rms"]) for m in members)
        point = FrontPoint(family, knob, set_name, scores, v_rms,
                           max(float(m["v_peak"]) for m in members))  # fmt: skip
        if bounds is not None and set_name in bounds:
            bound = bounds[set_name]
            fractions = bound_fractions(scores, v_rms, bound.members, bound.loss_vib_none)
            budget = point.budget
            at = bound_fraction(point.score, bound.floor.floor_at(budget), budget)
            point = dataclasses.replace(point, bound_fractions=tuple(fractions.tolist()),
                                        set_bound_fraction=at)  # fmt: skip
        out.append(point)
    return out


@dataclasses.dataclass
class Sweep:
    """A family's points on every set, and where a λ-type sweep stopped."""

    family: str
    knob_name: str
    points: list[FrontPoint]
    first_diverged: float | None = None  # the knob at which the sweep stopped
    last_stable: float | None = None  # the last knob with no diverged member

    def on(self, set_name: str) -> list[FrontPoint]:
        return [p for p in self.points if p.set_name == set_name]


def sweep(
    family: str,
    knob_name: str,
    knobs: Sequence[float],
    evaluate: Callable[[float], Mapping[str, Sequence[Mapping[str, Any]]]],
    bounds: Mapping[str, Any] | None = None,
    stop_at_divergence: bool = True,
    log: Callable[[str], None] = lambda _: None,
) -> Sweep:
    """Score `family` at each knob in order (`evaluate(knob)` → set → member metrics);
    with `stop_at_divergence`, stop after the first knob at which any member diverges."""
    result = Sweep(family, knob_name, [])
    for knob in knobs:
        points = points_of(family, float(knob), evaluate(float(knob)), bounds)
        result.points += points
        diverged = [p for p in points if p.diverged]
        shown = ", ".join(
            f"{p.set_name} {p.score:.3g} at {p.budget:.3g} V" for p in points if not p.diverged
        )
        log(f"  {family} {knob_name}={knob:.3g}: {shown}"
            + (f"; diverged on {diverged[0].set_name} ({diverged[0].diverged})" if diverged else ""))  # fmt: skip
        if diverged and stop_at_divergence:
            result.first_diverged = float(knob)
            break
        result.last_stable = float(knob)
    return result


def envelope(points: Sequence[FrontPoint]) -> list[FrontPoint]:
    """The Pareto envelope of one family on one set: the points with no diverged member,
    by increasing budget, each scoring lower than every cheaper one."""
    kept: list[FrontPoint] = []
    for p in sorted((p for p in points if not p.diverged), key=lambda p: p.budget):
        if not kept or p.score < kept[-1].score:
            kept.append(p)
    return kept


def interpolate(front: Sequence[FrontPoint], budget: float) -> np.ndarray | None:
    """The members' scores of an envelope at `budget` (V): linear in log budget between
    the two envelope points around it, member by member; None outside the envelope's
    range (a comparison there would extrapolate)."""
    pts = sorted(front, key=lambda p: p.budget)
    if not pts or budget <= 0 or pts[0].budget <= 0:
        return None
    first, last = pts[0].budget, pts[-1].budget
    if budget < first * (1 - 1e-12) or budget > last * (1 + 1e-12):
        return None
    for lo, hi in zip(pts, pts[1:], strict=False):
        if budget <= hi.budget:
            w = math.log(max(budget, lo.budget) / lo.budget) / math.log(hi.budget / lo.budget)
            return (1 - w) * np.asarray(lo.scores) + w * np.asarray(hi.scores)
    return np.asarray(pts[-1].scores)


def at_budget(front: Sequence[FrontPoint], budget: float) -> tuple[float, float] | None:
    """(mean score, pooled budget) of an envelope at `budget`, or at the end of its range
    when `budget` lies beyond it (the budget then says where); None for an empty front."""
    pts = sorted(front, key=lambda p: p.budget)
    if not pts:
        return None
    b = min(max(budget, pts[0].budget), pts[-1].budget)
    scores = interpolate(pts, b)
    return float(np.mean(scores)), float(b)


def paired_difference(
    point: FrontPoint, reference: Sequence[FrontPoint], seed: int = 0
) -> tuple[float, float, float] | None:
    """`point`'s members' scores minus the `reference` envelope's at the point's budget:
    (mean, low, high) of the paired differences with their 95 % bootstrap interval
    (negative: `point` is below, i.e. better), or None outside the reference's range."""
    ref = interpolate(envelope(reference), point.budget)
    if ref is None:
        return None
    diff = np.asarray(point.scores) - ref
    if diff.size < 2:
        return float(diff.mean()), float(diff.mean()), float(diff.mean())
    low, high = bootstrap_interval(diff, seed=seed)
    return float(diff.mean()), low, high


def below(front: Sequence[FrontPoint], reference: Sequence[FrontPoint], seed: int = 0) -> dict:
    """How `front`'s envelope compares with `reference`'s, point by paired point: the
    numbers of its points inside the reference's budget range, of those significantly
    below (interval under 0) and above (over 0), and the differences."""
    diffs = []
    for p in envelope(front):
        d = paired_difference(p, reference, seed)
        if d is not None:
            diffs.append({"budget": p.budget, "knob": p.knob, "difference": d})
    return {
        "compared": len(diffs),
        "below": sum(d["difference"][2] < 0 for d in diffs),
        "above": sum(d["difference"][1] > 0 for d in diffs),
        "points": diffs,
    }


# ---------------------------------------------------------------------------------------
# outputs

REPORT_BUDGETS = (0.03, 0.3, 3.0)  # V, the budgets at which the report reads every front
# The budget grid of the preview headline's target: 0.03 … 5 V, 10 points, log-spaced.
TARGET_BUDGETS = tuple(float(x) for x in np.logspace(np.log10(0.03), np.log10(5.0), 10))
TARGET_FRACTION = 0.9
CSV_COLUMNS = ("controller", "knob_name", "knob", "set", "v_rms", "v_peak", "score",
               "score_ci_low", "score_ci_high", "bound_fraction", "on_envelope", "diverged")  # fmt: skip


def csv_rows(sweeps: Sequence[Sweep], seed: int = 0) -> list[dict[str, Any]]:
    """One row per point of every sweep (`CSV_COLUMNS`; v_rms is the set's pooled
    budget, bound_fraction the set's at it)."""
    rows = []
    for s in sweeps:
        kept = {id(p) for name in {p.set_name for p in s.points} for p in envelope(s.on(name))}
        for p in s.points:
            row = dict.fromkeys(CSV_COLUMNS)
            row.update(controller=s.family, knob_name=s.knob_name, knob=p.knob, set=p.set_name,
                       on_envelope=id(p) in kept, diverged=p.diverged)  # fmt: skip
            if not p.diverged:
                low, high = p.interval(seed)
                row.update(v_rms=p.budget, v_peak=p.v_peak, score=p.score, score_ci_low=low,
                           score_ci_high=high, bound_fraction=p.set_bound_fraction)  # fmt: skip
            rows.append(row)
    return rows


def budget_table(
    sweeps: Sequence[Sweep],
    set_name: str,
    floor: Any | None,
    budgets: Sequence[float] = REPORT_BUDGETS,
) -> list[dict[str, Any]]:
    """Each family's envelope on `set_name` read at `budgets` (or its range's end): one
    row per family with, per budget, (score, pooled budget read, bound_fraction against
    the set floor there); and the floor's own score at each budget."""
    rows = []
    for s in sweeps:
        front = envelope(s.on(set_name))
        cells = []
        for b in budgets:
            read = at_budget(front, b)
            if read is None:
                cells.append(None)
                continue
            score, at = read
            fraction = None
            if floor is not None:
                fraction = bound_fraction(score, floor.floor_at(at), at)
            inside = bool(front) and front[0].budget * (1 - 1e-9) <= b <= front[-1].budget * (
                1 + 1e-9
            )
            cells.append({"score": score, "budget": at, "bound_fraction": fraction,
                          "inside": inside})  # fmt: skip
        rows.append({"family": s.family, "cells": cells})
    if floor is not None:
        rows.append({"family": "bound (floor)", "cells": [
            {"score": floor.floor_at(b), "budget": b, "bound_fraction": 1.0, "inside": True}
            for b in budgets]})  # fmt: skip
    return rows


def lowest(table: Sequence[Mapping[str, Any]], index: int) -> str | None:
    """The family with the lowest score at budget `index` among those whose envelope
    spans that budget (the floor excluded)."""
    best = None
    for row in table:
        cell = row["cells"][index]
        if row["family"] == "bound (floor)" or cell is None or not cell["inside"]:
            continue
        if best is None or cell["score"] < best[1]:
            best = (row["family"], cell["score"])
    return None if best is None else best[0]


def best_within_preview(
    sweeps: Sequence[Sweep],
    set_name: str,
    floor: Any,
    previews: Mapping[str, int | None],
    max_preview: int,
    budgets: Sequence[float] = TARGET_BUDGETS,
    interpolated: bool = False,
) -> list[dict[str, Any] | None]:
    """Per budget b, the family with the highest bound_fraction among the causal ones
    whose declared preview (`previews[family]`; None: unlimited, privileged; a family
    not listed is left out) is ≤ `max_preview`: {"family", "score", "budget",
    "bound_fraction"}, or None where no such family has a point within b.

    By default conservative, with no interpolation: a family's score at b is that of its
    best envelope point that spends at most b (pooled v_rms ≤ b; a run that exists), and
    its bound_fraction is taken against the floor at b itself, (1 − score)/(1 − floor(b)).
    `interpolated`: the envelope read at b (linear in log budget, `interpolate`) where
    its range spans b — closer to a run at b on a dense knob grid, but between sparse
    points it can cross the floor, which no run can."""
    out: list[dict[str, Any] | None] = []
    for b in budgets:
        best = None
        for s in sweeps:
            preview = previews.get(s.family, -1)
            if preview is None or preview < 0 or preview > max_preview:
                continue
            front = envelope(s.on(set_name))
            if interpolated:
                if not front or not front[0].budget <= b <= front[-1].budget:
                    continue
                score, at = float(np.mean(interpolate(front, b))), b
            else:
                within = [p for p in front if p.budget <= b * (1 + 1e-9)]
                if not within:
                    continue
                point = within[-1]  # the envelope's scores fall with the budget
                score, at = float(np.mean(point.scores)), point.budget
            fraction = bound_fraction(score, floor.floor_at(b), b)
            if best is None or fraction > best["bound_fraction"]:
                best = {"family": s.family, "score": score, "budget": at,
                        "bound_fraction": fraction}  # fmt: skip
        out.append(best)
    return out
