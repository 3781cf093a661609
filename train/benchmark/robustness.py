"""The benchmark's robustness study (MODEL.md §7: "A noise sweep and a one-sample delay
test robustness"): the score of a few candidates against the sensor noise σ, with and
without a one-sample delay in front of their voltages.

Choices made here:
- One budget: the caller chooses the candidates (e.g. each family's front-runner at one
  of `train.fronts.REPORT_BUDGETS`); this module never picks or moves a knob. Each cell
  reports the candidate's own pooled v_rms at that σ, since noise changes the voltage too.
- The members do not depend on σ (`make_suite` never reads `sensor_noise`, and each
  member's noise draw comes from its own key), so one suite is built and only its
  config's σ is replaced: every σ sees the same members and, for σ > 0, the same
  standard-normal draws scaled by σ.
- The delayed variant `NAME_delay1` applies at sample n the voltage computed from the
  measurement of sample n − 1, zero at sample 0: `flexjax.control.delayed` for a
  `Classical`, `DelayedAct` (the previous action held on the host) for a `Policy`.
- A cell with a diverged member is reported as diverged, never averaged over the rest
  (`train.fronts.points_of`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from flexjax.control import delayed, delayed_init

from ..harness import Classical, HarnessConfig, Policy, Suite, evaluate, make_suite
from .fronts import FrontPoint, points_of

__all__ = ["SIGMAS", "DelayedAct", "Robustness", "plot", "report_section", "run", "to_rows",
           "with_delays"]  # fmt: skip

SIGMAS = (0.0, 0.005, 0.02, 0.05)  # V: noise-free, MODEL.md §7's default, 4× and 10× it
DELAY_SUFFIX = "_delay1"


class DelayedAct:
    """A policy's `act` one sample late: each call returns the action of the previous
    call (zeros on the first call after `reset`), so that the policy sees every
    observation but its action reaches the plant one period later."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.held: np.ndarray | None = None

    def reset(self) -> None:
        self.held = None
        if self.policy.reset is not None:
            self.policy.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        action = np.asarray(self.policy.act(obs))
        out = np.zeros_like(action) if self.held is None else self.held
        self.held = action.copy()  # the policy may reuse its output buffer
        return out


def with_delays(suite: Suite, candidates: Mapping[str, Classical | Policy]) -> dict[str, Any]:
    """`candidates` and, after each (but "none", whose delayed variant is itself), its
    one-sample-delayed variant NAME_delay1."""
    dtype = jnp.result_type(float)
    out: dict[str, Any] = {}
    for name, c in candidates.items():
        out[name] = c
        if name == "none":
            continue
        if isinstance(c, Classical):
            state = delayed_init(c.state, 1, suite.nominal.n_patches, dtype)
            out[name + DELAY_SUFFIX] = dataclasses.replace(
                c, controller=delayed(c.controller), state=state
            )
        elif isinstance(c, Policy):
            wrapper = DelayedAct(c)
            out[name + DELAY_SUFFIX] = dataclasses.replace(c, act=wrapper.act, reset=wrapper.reset)
        else:
            raise TypeError(f"candidate {name!r} is neither Classical nor Policy")
    return out


@dataclasses.dataclass
class Robustness:
    """Per σ (V) the `FrontPoint` of every candidate on every set (knob = σ), and the
    evaluation's member metrics (σ → candidate → set → members)."""

    sigmas: tuple[float, ...]
    names: list[str]  # candidates and their delayed variants, in report order
    set_names: list[str]
    privileged: set[str]
    points: dict[tuple[float, str, str], FrontPoint]  # (σ, candidate, set) → point
    runs: dict[float, dict[str, dict[str, list[dict[str, Any]]]]]


def run(
    config: HarnessConfig,
    candidates: Mapping[str, Classical | Policy],
    sigmas: Sequence[float] = SIGMAS,
    log: Callable[[str], None] | None = None,
    suite: Suite | None = None,
) -> Robustness:
    """Evaluate `candidates` (already chosen at one budget by the caller) and their
    one-sample-delayed variants on the members of `config` at each σ of `sigmas`, every
    score against no control at the same σ. `suite`: `make_suite(config)` if already built
    (its σ is ignored)."""
    suite = make_suite(config) if suite is None else suite
    everyone = with_delays(suite, candidates)
    points, runs = {}, {}
    for sigma in sigmas:
        sigma = float(sigma)
        noisy = dataclasses.replace(
            suite, config=dataclasses.replace(suite.config, sensor_noise=sigma)
        )
        if log is not None:
            log(f"robustness: sensor noise σ = {sigma * 1e3:g} mV")
        evaluation = evaluate(noisy, everyone, log=log)
        runs[sigma] = {name: evaluation.runs[name] for name in everyone}
        for name in everyone:
            for p in points_of(name, sigma, evaluation.runs[name]):
                points[sigma, name, p.set_name] = p
    return Robustness(
        sigmas=tuple(float(s) for s in sigmas),
        names=list(everyone),
        set_names=[s.name for s in suite.sets],
        privileged={n for n, c in everyone.items() if c.privileged},
        points=points,
        runs=runs,
    )


def to_rows(result: Robustness, seed: int = 0) -> list[dict[str, Any]]:
    """One JSON-ready row per (σ, candidate, set): the mean score with its 95 % bootstrap
    interval, the pooled v_rms and peak voltage (None where a member diverged, with the
    reason of the first), the numbers of members and of diverged members."""
    rows = []
    for sigma in result.sigmas:
        for name in result.names:
            for set_name in result.set_names:
                p = result.points[sigma, name, set_name]
                members = result.runs[sigma][name][set_name]
                base = name.removesuffix(DELAY_SUFFIX)
                row = {"sigma_v": sigma, "candidate": name, "base": base,
                       "delay_samples": int(name != base), "privileged": name in result.privileged,
                       "set": set_name, "n_members": len(members),
                       "n_diverged": sum(bool(m["diverged"]) for m in members),
                       "diverged": p.diverged, "score": None, "score_ci_low": None,
                       "score_ci_high": None, "v_rms": None, "v_peak": None}  # fmt: skip
                if not p.diverged:
                    low, high = p.interval(seed)
                    row.update(score=p.score, score_ci_low=low, score_ci_high=high,
                               v_rms=p.budget, v_peak=p.v_peak)  # fmt: skip
                rows.append(row)
    return rows


def _cell(row: Mapping[str, Any]) -> str:
    if row["diverged"]:
        return f"diverged ({row['diverged']}; {row['n_diverged']}/{row['n_members']} members)"
    return (f"{row['score']:.4g} [{row['score_ci_low']:.4g}, {row['score_ci_high']:.4g}] "
            f"at {row['v_rms']:.3g} V")  # fmt: skip


def report_section(result: Robustness) -> str:
    """Markdown: per set a table, one row per candidate (its delayed variant below it),
    one column per σ, each cell "score [95 % interval] at pooled v_rms V" or "diverged
    (first member, time, reason)". † marks privileged candidates."""
    rows = {(r["sigma_v"], r["candidate"], r["set"]): r for r in to_rows(result)}
    lines = ["## Robustness: sensor noise and a one-sample delay", "",
             "Mean score (loss_vib / no control at the same σ and noise draw; 0 perfect, "
             "1 no control) with its 95 % bootstrap interval over the members, at the "
             "candidate's own pooled v_rms. The candidates were chosen at one budget; "
             f"`*{DELAY_SUFFIX}` applies each voltage one control sample late (zero at "
             "sample 0).", ""]  # fmt: skip
    for set_name in result.set_names:
        lines += [f"### {set_name}", "",
                  "| candidate | " + " | ".join(f"σ = {s * 1e3:g} mV" for s in result.sigmas) + " |",
                  "|---|" + "---|" * len(result.sigmas)]  # fmt: skip
        for name in result.names:
            mark = "†" if name in result.privileged else ""
            cells = [_cell(rows[s, name, set_name]) for s in result.sigmas]
            lines.append(f"| {name}{mark} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(result: Robustness, path: Path, save_figure: Callable[[Any, Path], None]) -> Path:
    """`path` (the caller's robustness.png): one panel per set, mean score (with its
    interval) against σ in mV on a linear axis from 0, one line per candidate, its
    delayed variant dashed in the same colour; a diverged cell leaves a gap and an ×
    at the top of the panel. Written by `save_figure(fig, path)`; returns `path`."""

    rows = {(r["sigma_v"], r["candidate"], r["set"]): r for r in to_rows(result)}
    bases = list(dict.fromkeys(n.removesuffix(DELAY_SUFFIX) for n in result.names))
    x = 1e3 * np.asarray(result.sigmas)
    n = len(result.set_names)
    fig = Figure(figsize=(4.2 * n, 3.8))
    axes = fig.subplots(1, n, squeeze=False)
    for ax, set_name in zip(axes[0], result.set_names, strict=True):
        for name in result.names:
            base = name.removesuffix(DELAY_SUFFIX)
            color = f"C{bases.index(base) % 10}"
            cells = [rows[s, name, set_name] for s in result.sigmas]
            y = np.array([math.nan if c["score"] is None else c["score"] for c in cells])
            low = np.array([math.nan if c["score"] is None else c["score_ci_low"] for c in cells])
            high = np.array([math.nan if c["score"] is None else c["score_ci_high"] for c in cells])
            ax.errorbar(x, y, yerr=[y - low, high - y], fmt="o-" if name == base else "s--",
                        ms=3, lw=1, capsize=2, color=color, label=name)  # fmt: skip
            bad = np.isnan(y)
            if bad.any():  # (an empty unclipped line breaks tight_layout's extents)
                # y in axes coordinates: the top of the panel, whatever the scores' range.
                ax.plot(x[bad], np.full(bad.sum(), 0.97), "x", color=color, clip_on=False,
                        transform=ax.get_xaxis_transform())  # fmt: skip
        span = max(float(x.max()), 1.0)
        ax.set_xlim(-0.03 * span, 1.05 * span)
        ax.set_title(set_name)
        ax.set_xlabel("sensor noise σ (mV)")
        ax.set_ylabel("score (0 perfect, 1 no control)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Robustness: score against sensor noise; dashed: one-sample delay (× diverged)")
    fig.tight_layout()
    save_figure(fig, path)
    return path
