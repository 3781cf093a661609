"""The benchmark's comparison across budgets: the bound, the families' fronts, the
outputs `fronts.csv` and `fronts.png`, and the report's section on them.

`run(...)` solves (or reads) every set's bound (`train.floor`), sweeps each family
(`train.families`, `train.fronts.sweep`) with the harness against the evaluation's own
uncontrolled runs, checks that no run of any candidate scores below its member's floor
(MODEL.md §7: a strong physics check, so a violation raises), and returns what the
report and the files need.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from ..harness import evaluate
from . import floor, fronts, learned, registry

__all__ = ["Comparison", "check_above_floor", "run", "report_section", "write_outputs"]

FLOOR_TOLERANCE = 1e-9  # relative to loss_vib of no control: round-off of the two sums


@dataclasses.dataclass
class Comparison:
    sweeps: list[fronts.Sweep]
    bounds: dict[str, floor.SetBound]
    qs_share: dict[str, float]  # set → mean qs_share of its members
    tuning: dict[str, Any]
    checked_runs: int  # runs checked against their member's floor
    learned: dict[str, list[dict[str, list]]] = dataclasses.field(default_factory=dict)
    # learned family → per seed: set → member metrics


def check_above_floor(
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    bounds: Mapping[str, floor.SetBound],
    label: str,
) -> int:
    """Raise ValueError if a non-diverged run scores below its member's certified floor at
    its own budget (MODEL.md §7: no controller, causal or not, lies below the bound).
    Returns the number of runs checked."""
    checked = 0
    for set_name, members in runs.items():
        if set_name not in bounds:
            continue
        bound = bounds[set_name]
        for b, m in enumerate(members):
            if m["diverged"]:
                continue
            least = bound.members[b].floor_at(m["v_rms"])
            if m["loss_vib"] < least - FLOOR_TOLERANCE * bound.loss_vib_none[b]:
                raise ValueError(
                    f"{label} on {set_name} member {b}: loss_vib {m['loss_vib']:.6g} at "
                    f"v_rms {m['v_rms']:.4g} V lies below the bound's floor {least:.6g}: "
                    "the bound or the harness is wrong"
                )
            checked += 1
    return checked


def run(
    suite: Any,
    evaluation: Any,
    extra: Mapping[str, Sequence[Any]],
    cache: Path | None,
    inputs: registry.FamilyInputs,
    tuning: dict[str, Any],
    quick: bool = False,
    log: Callable[[str], None] = print,
) -> Comparison:
    """The bound of every set, every registered family (`registry.FAMILIES`) swept over
    its knob's grid (`quick`: its quick grid) and one point per learned family of `extra`
    (name → its seeds' harness candidates, e.g. the RL agents: the point averages the
    seeds, `train.benchmark.learned`), all scored against `evaluation`'s uncontrolled
    runs; every run is checked above its member's floor."""
    none = evaluation.runs["none"]
    losses = {name: np.asarray([m["loss_vib"] for m in runs]) for name, runs in none.items()}
    log("the bound of every set ...")
    bounds = floor.suite_bounds(suite, losses, cache, log)
    checked = 0
    for name, per_set in evaluation.runs.items():
        checked += check_above_floor(per_set, bounds, name)

    built = [(f, make) for f in registry.FAMILIES if (make := f.build(inputs)) is not None]
    total = sum(len(f.knobs(quick)) for f, _ in built)
    total += sum(len(seeds) for seeds in extra.values())
    bar = tqdm(total=total, desc="fronts", unit="candidate", file=sys.stderr, leave=False)
    shown = log
    log = lambda text: bar.write(text, file=sys.stderr)  # noqa: E731  (lines above the bar)

    def score(candidate: Any, label: str) -> dict[str, list]:
        nonlocal checked
        runs = evaluate(suite, {label: candidate}, reference=evaluation).runs[label]
        checked += check_above_floor(runs, bounds, label)
        bar.update()
        return runs

    shown(f"sweeping the families ({total} candidates at most) ...")
    sweeps = []
    for f, make in built:
        sweeps.append(fronts.sweep(
            f.name, f.knob, f.knobs(quick),
            lambda knob, f=f, make=make: score(make(knob), f"{f.name}@{knob:g}"), bounds,
            stop_at_divergence=f.stop_at_divergence, log=log,
        ))  # fmt: skip
    learned_runs = {}
    for name, seeds in extra.items():
        # Every seed is scored; the family's point averages each member over the seeds,
        # so that no seed is picked after the fact (train.benchmark.learned).
        learned_runs[name] = [score(c, f"{name}_seed{k}") for k, c in enumerate(seeds)]
        effort = suite.config.weights.effort
        average = learned.seed_average(learned_runs[name])
        sweeps.append(fronts.sweep(name, "effort", [effort], lambda _e, a=average: a, bounds,
                                   stop_at_divergence=False, log=log))  # fmt: skip
    bar.close()
    qs = {
        name: float(np.mean([m["qs_share"] for m in runs if m.get("qs_share") is not None]))
        for name, runs in none.items()
    }
    return Comparison(sweeps, bounds, qs, tuning, checked, learned_runs)


def _csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fronts.CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else (repr(v) if isinstance(v, float) else v)
                         for k, v in row.items()})  # fmt: skip
    return buffer.getvalue()


def write_outputs(
    out: Path,
    comparison: Comparison,
    set_names: Sequence[str],
    write_text: Callable[[Path, str], None],
    save_figure: Callable[[Any, Path], None] | None,
) -> list[Path]:
    """`fronts.csv` and (with `save_figure`) `fronts.png`: score against pooled v_rms, one
    panel per set, every family's envelope a line (its other points faint), the region
    below the bound's floor shaded. Returns the paths written."""
    write_text(out / "fronts.csv", _csv(fronts.csv_rows(comparison.sweeps)))
    paths = [out / "fronts.csv"]
    if save_figure is None:
        return paths

    n = len(set_names)
    fig = Figure(figsize=(4.2 * n, 4.0))
    axes = fig.subplots(1, n, squeeze=False)
    for ax, set_name in zip(axes[0], set_names, strict=True):
        set_floor = comparison.bounds[set_name].floor
        budgets = np.logspace(-3, math.log10(max(20.0, float(set_floor.budget.max()))), 300)
        ax.fill_between(budgets, 0, set_floor.floor_at(budgets), color="0.85",
                        label="below the bound (unreachable)")  # fmt: skip
        ax.plot(set_floor.budget, set_floor.score, "k:", lw=1, label="bound (sweep points)")
        for i, s in enumerate(comparison.sweeps):
            points = [p for p in s.on(set_name) if not p.diverged]
            if not points:
                continue
            env = fronts.envelope(points)
            style = "o-" if len(env) > 1 else "o"
            ax.plot([p.budget for p in env], [p.score for p in env], style, ms=3,
                    color=f"C{i % 10}", label=s.family)  # fmt: skip
            ax.plot([p.budget for p in points], [p.score for p in points], ".",
                    color=f"C{i % 10}", alpha=0.3)  # fmt: skip
            for p in env:  # off the axis (worse than no control): an arrow at the top
                if p.score > 1.1:
                    ax.annotate(f"{p.score:.2g}", (p.budget, 1.08), color=f"C{i % 10}",
                                ha="center", va="top", fontsize=7)  # fmt: skip
                    ax.plot([p.budget], [1.09], "^", color=f"C{i % 10}", ms=5)
        ax.set_xscale("log")
        ax.set_xlim(1e-3, budgets[-1])
        ax.set_ylim(0, 1.1)
        ax.set_title(f"{set_name} (qs_share {comparison.qs_share.get(set_name, float('nan')):.2f})")
        ax.set_xlabel("pooled v_rms (V)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("mean score (loss_vib / no control)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    save_figure(fig, out / "fronts.png")
    return [*paths, out / "fronts.png"]


def _cell(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "—"
    text = f"{cell['score']:.3g}"
    if cell["bound_fraction"] is not None:
        text += f" / {cell['bound_fraction']:.2f}"
        if cell["bound_fraction"] > 1:
            text += "‡"  # between two sparse envelope points: no run lies there
    if not cell["inside"]:
        text += f" (at {cell['budget']:.2g} V, its end)"
    return text


def learned_section(comparison: Comparison, set_names: Sequence[str]) -> list[str]:
    """Lines on each learned family: its seeds' mean score with the two-level interval
    (seeds, then members), and the paired difference against paper EMC's envelope at each
    seed's budget, per set."""
    if not comparison.learned:
        return []
    lines = ["### Learned controllers (two-level statistics: seeds, then members)", "",
             "| family | set | seeds | mean score [95 %] | pooled v_rms (V) | "
             "minus paper EMC at the same budget [95 %] |", "|---|---|---|---|---|---|"]  # fmt: skip
    emc = next((s for s in comparison.sweeps if s.family == "paper_emc"), None)
    for name, runs_by_seed in comparison.learned.items():
        for set_name in set_names:
            per_seed = [runs[set_name] for runs in runs_by_seed]
            if any(m["diverged"] for members in per_seed for m in members):
                lines.append(f"| {name} | {set_name} | {len(per_seed)} | diverged | — | — |")
                continue
            scores = np.asarray([[m["score"] for m in members] for members in per_seed])
            mean, low, high = learned.two_level_interval(scores)
            budget = float(np.sqrt(np.mean([m["v_rms"] ** 2 for ms in per_seed for m in ms])))
            diff = "—"
            if emc is not None:
                envelope = fronts.envelope(emc.on(set_name))
                d = learned.two_level_difference(
                    per_seed, lambda b, e=envelope: fronts.interpolate(e, b)
                )
                if d is not None:
                    verdict = "below" if d[2] < 0 else "above" if d[1] > 0 else "neither"
                    diff = f"{d[0]:+.3g} [{d[1]:+.3g}, {d[2]:+.3g}]: {verdict}"
                else:
                    diff = "outside paper EMC's budget range"
            lines.append(f"| {name} | {set_name} | {len(per_seed)} | {mean:.3g} "
                         f"[{low:.3g}, {high:.3g}] | {budget:.3g} | {diff} |")  # fmt: skip
    return [*lines, ""]


def _best(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "— (no run within it)"
    return (f"{cell['score']:.3g} / {cell['bound_fraction']:.2f} {cell['family']} "
            f"({cell['budget']:.2g} V)")  # fmt: skip


def preview_section(comparison: Comparison, set_names: Sequence[str]) -> list[str]:
    """The headline by declared preview (MODEL.md §7): per set and budget, the causal
    family with the highest bound_fraction among those with P ≤ 0 and P ≤ 10 (and the
    privileged ones, whole plan), and the target: bound_fraction ≥ 0.9 for some causal
    P ≤ 10 family at every budget of `fronts.TARGET_BUDGETS` (0.03 … 5 V)."""
    budgets = fronts.REPORT_BUDGETS
    previews = registry.DECLARED_PREVIEW
    privileged = {k: 0 for k, v in previews.items() if v is None}
    lines = ["### Headline by declared preview P", "",
             "Per budget b, the best family (highest bound_fraction; score / bound_fraction "
             "family (the run's pooled v_rms)) among the causal families that read at most P "
             "samples ahead (a family with P = 0 counts for P = 10 too), and among the "
             "privileged ones (the whole plan). Conservative, with no interpolation: each "
             "family's best envelope point that spends at most b, its bound_fraction against "
             "the floor at b.", "",
             "| set | preview | " + " | ".join(f"{b:g} V" for b in budgets) + " |",
             "|---|---|" + "---|" * len(budgets)]  # fmt: skip
    targets = []
    for set_name in set_names:
        set_floor = comparison.bounds[set_name].floor
        for label, table, limit in (("P = 0", previews, 0), ("P = 10", previews, 10),
                                    ("privileged", privileged, 0)):  # fmt: skip
            cells = fronts.best_within_preview(comparison.sweeps, set_name, set_floor,
                                               table, limit, budgets)  # fmt: skip
            lines.append(f"| {set_name} | {label} | " + " | ".join(_best(c) for c in cells) + " |")
        grid = fronts.best_within_preview(comparison.sweeps, set_name, set_floor, previews, 10)
        read = fronts.best_within_preview(comparison.sweeps, set_name, set_floor, previews, 10,
                                          interpolated=True)  # fmt: skip
        met_read = sum(c is not None and c["bound_fraction"] >= fronts.TARGET_FRACTION
                       for c in read)  # fmt: skip
        spanned = [(b, c) for b, c in zip(fronts.TARGET_BUDGETS, grid, strict=True) if c]
        met = [b for b, c in spanned if c["bound_fraction"] >= fronts.TARGET_FRACTION]
        missing = [b for b, c in zip(fronts.TARGET_BUDGETS, grid, strict=True) if c is None]
        short = [f"{b:.2g} V ({c['bound_fraction']:.2f})" for b, c in spanned
                 if c["bound_fraction"] < fronts.TARGET_FRACTION]  # fmt: skip
        text = f"- {set_name}: met at {len(met)} of {len(fronts.TARGET_BUDGETS)} budgets"
        if spanned:
            worst_b, worst = min(spanned, key=lambda bc: bc[1]["bound_fraction"])
            text += (f"; least bound_fraction {worst['bound_fraction']:.2f} at {worst_b:.2g} V "
                     f"({worst['family']})")  # fmt: skip
        if short:
            text += "; missed at " + ", ".join(short)
        if missing:
            text += "; no P ≤ 10 run within " + ", ".join(f"{b:.2g}" for b in missing) + " V"
        text += (f"; read on the interpolated envelopes instead: met at {met_read} of "
                 f"{len(fronts.TARGET_BUDGETS)}, bound_fraction "
                 + ", ".join("—" if c is None else f"{c['bound_fraction']:.2f}" for c in read))  # fmt: skip
        targets.append(text + ".")
    lines += ["", f"Target: bound_fraction ≥ {fronts.TARGET_FRACTION} for some causal family "
              "with P ≤ 10 at every budget of "
              + ", ".join(f"{b:.2g}" for b in fronts.TARGET_BUDGETS) + " V:", "", *targets, ""]  # fmt: skip
    return lines


def report_section(comparison: Comparison, set_names: Sequence[str]) -> str:
    """The report's fronts section: per set, every family's score / bound_fraction at
    `fronts.REPORT_BUDGETS`, the lowest family there, the paired comparisons against paper
    EMC's envelope, where each λ sweep stopped, and the quasi-static shares."""
    budgets = fronts.REPORT_BUDGETS
    lines = ["## Fronts across voltage budgets", "",
             "Mean score (loss_vib / no control; 0 perfect, 1 no control) / the set's "
             "bound_fraction, read on each family's Pareto envelope at the pooled v_rms of "
             "the column (linear in log budget between its points; beyond its range, at "
             "its end, as marked). The bound's row is its certified floor. ‡: the interpolation "
             "between two of the family's points crosses the floor (no run lies there: every "
             "run is checked above its floor); the headline by preview below does not "
             "interpolate.", ""]  # fmt: skip
    for set_name in set_names:
        set_floor = comparison.bounds[set_name].floor
        table = fronts.budget_table(comparison.sweeps, set_name, set_floor, budgets)
        lines += [f"### {set_name}", "",
                  f"qs_share of no control: {comparison.qs_share.get(set_name, float('nan')):.3f}", "",
                  "| family | " + " | ".join(f"{b:g} V" for b in budgets) + " |",
                  "|---|" + "---|" * len(budgets)]  # fmt: skip
        for row in table:
            lines.append(
                f"| {row['family']} | " + " | ".join(_cell(c) for c in row["cells"]) + " |"
            )
        best = [fronts.lowest(table, i) for i in range(len(budgets))]
        lines += ["", "Lowest family: " + "; ".join(
            f"{b:g} V: {name or '— (no family spans it)'}" for b, name in zip(budgets, best, strict=True)
        ) + "."]  # fmt: skip
        for ref_name, ref_label in (("paper_emc", "paper EMC"), ("lqg_p10", "LQG (P = 10)")):
            reference = [s for s in comparison.sweeps if s.family == ref_name]
            if not reference:
                continue
            ref_points = reference[0].on(set_name)
            for s in comparison.sweeps:
                if s.family == ref_name:
                    continue
                verdict = fronts.below(s.on(set_name), ref_points)
                gaps = [d["difference"][0] for d in verdict["points"]]
                gap = (f"; score minus {ref_label}'s from {min(gaps):+.3g} to {max(gaps):+.3g}"
                       if gaps else "")  # fmt: skip
                lines.append(
                    f"- {s.family} against {ref_label}'s envelope (paired, 95 %): "
                    f"{verdict['compared']} envelope points inside its budget range, "
                    f"{verdict['below']} below, {verdict['above']} above{gap}."
                )
        lines.append("")
    lines += preview_section(comparison, set_names)
    lines += learned_section(comparison, set_names)
    lines += ["Where the sweeps stopped (λ from 10 down, half a decade apart; LQG's effort "
              "e from 1e−2 down, a quarter decade apart; a decade with --quick):", ""]  # fmt: skip
    reported = {f.name for f in registry.FAMILIES if f.stop_reported}
    for s in comparison.sweeps:
        if s.family not in reported:
            continue
        knob = "λ" if s.knob_name == "lambda" else "e"
        stop = ("no member diverged down to the grid's end" if s.first_diverged is None
                else f"first diverged at {knob} = {s.first_diverged:.3g}")  # fmt: skip
        lines.append(f"- {s.family}: last stable {knob} = {s.last_stable:.3g}; {stop}.")
    lines += ["", f"No run of any candidate scored below its member's floor "
              f"({comparison.checked_runs} runs checked)."]  # fmt: skip
    return "\n".join(lines) + "\n"
