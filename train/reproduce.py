"""Reproduce the paper's simulation (§3.4) and experiment (§4): figures and a table.

    python -m train.reproduce [--out results/reproduce] [--json table.json] [--quick]

Two cases, each run uncontrolled and controlled, on the paper circle of eq. (21)
(`PaperCircle()`: 5 revolutions, 1 ms start/stop ramp, 0.3 s rest), float64, with the
"ideal" modal velocity (MODEL.md §6):

- simulation: three links, r_ctrl = 3, λ = 3.39e−3, EMC ratios of eq. (14) from our own
  uncontrolled run (`make_controller("emc", ..., preset="paper-simulation")`);
- experiment: link 1 only, r_ctrl = 2, g_q = 118.7, g_v = 24.3, mode-2 ratio 0.259
  (`preset="paper-experiment"`).

It writes Figs. 5, 6, 8–12 of the paper as PNG files, and a table (Markdown on stdout
and in DIR/table.md; `--json` the same rows as JSON) that puts our numbers beside the
paper's, each row with a "why" naming the assumption of MODEL.md §10 (or §6) that
explains a difference. A small sweep of the start ramp t_ramp shows how strongly the EMC
ratios depend on it (MODEL.md §10.6). Nothing here is tuned to match the paper.

Metric definitions (flexjax.metrics): motion end = `trajectory.motion_time`; reference =
the uncontrolled run of the same case; f_1, f_2 from the model constants; controlled
links (0, 1, 2) for the simulation and (0,) for the experiment, whose per-link numbers
(`.link1`) are reported because its headline aggregates include the uncontrolled links.
The deflection metrics read w(3L/4), the paper's probe (`ModelConstants.probe_shapes`
passed as `shapes=`), not the tip w(L) that MODEL.md §7 and the benchmark read. The
modal responses in the figures are Y_j(3L/4) q̂_ij, the modal filter's estimate as
deflection at the three-quarter point (mm).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

import flexjax as fj
from flexjax.control import modal_coordinates, no_control
from flexjax.control.lqr import lqr_gains
from flexjax.control.poles import modal_state_matrix, mode_damping
from flexjax.metrics import (
    amplitude_spectrum,
    probe_deflection,
    reference_from_uncontrolled,
    rollout_metrics,
)
from flexjax.presets import (
    EXPERIMENT_GAINS,
    PAPER_RATIOS,
    SIMULATION_WEIGHTING,
    make_controller,
    paper_simulation_emc,
)
from flexjax.rollout import rollout

from .files import finite_value

__all__ = [
    "DEFAULT_OUT",
    "PAPER",
    "CaseResult",
    "build_parser",
    "build_rows",
    "main",
    "markdown_table",
    "run_case",
    "sweep_ratios",
    "write_figures",
]

DEFAULT_OUT = "results/reproduce"
RAMPS_S = (1e-3, 10e-3, 50e-3)  # the t_ramp sweep (MODEL.md §10.6)
QUICK_RAMPS_S = (1e-3, 10e-3)
REST_S = 0.3

# Numbers printed in the paper (§3.4 eq. (22) and §4; f and ζ from its modal test, as
# MODEL.md §3 quotes them). The ratios and gains are the library's constants, which the
# test checks against the printed values.
PAPER: dict[str, float] = {
    "f1_hz": 92.5,
    "f2_hz": 241.3,
    "zeta1": 0.041,
    "zeta2": 0.013,
    "g_q": EXPERIMENT_GAINS["g_q"],
    "g_v": EXPERIMENT_GAINS["g_v"],
    "mode2_ratio": EXPERIMENT_GAINS["mode2_ratio"],
    "reduction_mode1_pct": 57.78,
    "reduction_mode2_pct": 44.96,
    "settling_s": 0.08,  # an upper bound: "within 0.08 s after motion stops"
}

# One jitted rollout, reused by every run of this script (one compilation per controller).
_rollout = jax.jit(rollout, static_argnames=("controller", "record", "unroll"))


@dataclass(frozen=True)
class Run:
    """The recorded samples of one rollout (N_c rows) and its metrics."""

    q: np.ndarray  # (N, 3, r)
    q_dot: np.ndarray  # (N, 3, r)
    v_sensor: np.ndarray  # (N, 3, m)
    v_act: np.ndarray  # (N, 3, m)
    w_patch: np.ndarray  # (N, 3, m)
    q_hat: np.ndarray  # (N, 3, r_ctrl)
    metrics: dict[str, Any]


@dataclass(frozen=True)
class CaseResult:
    """One case of the paper, uncontrolled and controlled."""

    name: str  # "simulation" or "experiment"
    t: np.ndarray  # (N,) s
    motion_end_s: float
    probe_shapes: np.ndarray  # (3, r) Y_j(3L/4)
    omega: np.ndarray  # (3, r) rad/s
    zeta: np.ndarray  # (3, r)
    uncontrolled: Run
    controlled: Run
    description: dict[str, Any]  # make_controller's
    g_q: np.ndarray  # (3, r_ctrl)
    g_v: np.ndarray  # (3, r_ctrl)
    closed_loop_zeta: np.ndarray  # (2,) modes 1, 2 of link 1
    controlled_links: tuple[int, ...]


def _trajectory(n_rev: int, t_ramp: float) -> fj.PaperCircle:
    return fj.PaperCircle(n_rev=n_rev, t_ramp=t_ramp, rest=REST_S)


def _drive(
    params: fj.PlantParams, constants: fj.ModelConstants, trajectory
) -> tuple[fj.SampledMotion, fj.Drive]:
    scenario = fj.sample_motion(trajectory, params.geometry, params.dt, params.substeps)
    return scenario, fj.rigid_drive(scenario, constants)


def run_case(name: str, n_rev: int = 5, t_ramp: float = 1e-3) -> CaseResult:
    """Run the "simulation" or "experiment" case uncontrolled and with EMC."""
    if name not in ("simulation", "experiment"):
        raise ValueError(f"unknown case {name!r}")
    preset = f"paper-{name}"
    params = fj.preset(preset)
    r_ctrl = params.modal.r_ctrl
    controlled_links = (0, 1, 2) if name == "simulation" else (0,)
    constants = fj.model_constants(params)
    trajectory = _trajectory(n_rev, t_ramp)
    scenario, drive = _drive(params, constants, trajectory)
    setup = make_controller("emc", constants, drive, r_ctrl=r_ctrl, velocity="ideal", preset=preset)
    gains = setup.params
    w_s = np.asarray(gains.filter)  # (3, r_ctrl, m)
    probe = np.asarray(constants.probe_shapes)  # Y_j(3L/4): the deflection the metrics read
    omega = np.asarray(constants.omega)
    t = np.asarray(scenario.t_samples)[:-1]  # the recorded samples (the last is the end)
    freqs = omega[:, :2] / (2 * math.pi)
    motion_end = trajectory.motion_time

    def record(result) -> dict[str, np.ndarray]:
        rec = jax.device_get(result.recorded)
        arrays = {
            k: np.asarray(getattr(rec, k)) for k in ("q", "q_dot", "v_sensor", "v_act", "w_patch")
        }
        arrays["q_hat"] = np.asarray(modal_coordinates(w_s, arrays["v_sensor"]))
        return arrays

    unc = record(_rollout(constants, drive, no_control))
    ctl = record(_rollout(constants, drive, setup.controller, gains, setup.state))
    reference = reference_from_uncontrolled(
        t, unc["q"], unc["q_hat"], shapes=probe, motion_end_s=motion_end, frequencies_hz=freqs
    )

    def metrics(a: dict[str, np.ndarray]) -> dict[str, Any]:
        return rollout_metrics(
            t,
            a["q"],
            a["q_dot"],
            a["v_act"],
            a["w_patch"],
            a["q_hat"],
            omega=omega,
            shapes=probe,  # the paper's figures read 3L/4, not the tip of MODEL.md §7
            motion_end_s=motion_end,
            reference=reference,
            controlled_links=controlled_links,
        )

    closed = modal_state_matrix(constants, gains, 0)
    return CaseResult(
        name=name,
        t=t,
        motion_end_s=motion_end,
        probe_shapes=probe,
        omega=omega,
        zeta=np.asarray(constants.zeta),
        uncontrolled=Run(**unc, metrics=metrics(unc)),
        controlled=Run(**ctl, metrics=metrics(ctl)),
        description=setup.description,
        g_q=np.asarray(gains.g_q),
        g_v=np.asarray(gains.g_v),
        closed_loop_zeta=np.array([mode_damping(closed, float(omega[0, j])) for j in (0, 1)]),
        controlled_links=controlled_links,
    )


def sweep_ratios(
    ramps_s: Sequence[float], n_rev: int, known: dict[float, np.ndarray] | None = None
) -> dict[float, np.ndarray]:
    """EMC ratios (3, 3) of the simulation case for each start ramp t_ramp (s); ramps in
    `known` are not rerun."""
    params = fj.preset("paper-simulation")
    constants = fj.model_constants(params)
    out: dict[float, np.ndarray] = {}
    for ramp in ramps_s:
        if known is not None and ramp in known:
            out[ramp] = np.asarray(known[ramp])
            continue
        _, drive = _drive(params, constants, _trajectory(n_rev, ramp))
        _, ratios = paper_simulation_emc(constants, drive, r_ctrl=params.modal.r_ctrl)
        out[ramp] = np.asarray(ratios)
    return out


# --------------------------------------------------------------------------- table


def _row(
    section: str,
    key: str,
    quantity: str,
    paper: float | None,
    ours: float | None,
    why: str,
    agrees: str | None = None,
    bound: bool = False,
) -> dict[str, Any]:
    """A table row. With a paper value that ours matches (within 2 %, or ≤ it for a
    `bound`), `why` is replaced by `agrees` (or "agrees")."""
    ours = None if ours is None else float(ours)
    match = (
        paper is not None
        and ours is not None
        and (ours <= paper if bound else math.isclose(ours, paper, rel_tol=0.02))
    )
    return {
        "section": section,
        "key": key,
        "quantity": quantity,
        "paper": paper,
        "paper_is_bound": bound,
        "ours": ours,
        "why": (agrees or "agrees") if match else why,
    }


def build_rows(
    sim: CaseResult, exp: CaseResult, sweep: dict[float, np.ndarray]
) -> list[dict[str, Any]]:
    """The rows of the comparison table (see the module docstring)."""
    rows: list[dict[str, Any]] = []
    add = rows.append
    f = sim.omega[0, :2] / (2 * math.pi)
    construction = "equal by construction: the 'measured' model takes them from the paper's modal test (MODEL.md §3)"
    for key, quantity, value in (
        ("f1_hz", "natural frequency f_1 (Hz)", f[0]),
        ("f2_hz", "natural frequency f_2 (Hz)", f[1]),
        ("zeta1", "damping ratio ζ_1", sim.zeta[0, 0]),
        ("zeta2", "damping ratio ζ_2", sim.zeta[0, 1]),
    ):
        add(_row("model", f"model.{key}", quantity, PAPER[key], value, construction, construction))

    # Simulation (§3.4): EMC ratios of eq. (22), gains, metrics.
    ratios = np.asarray(sim.description["emc_ratios"])
    ratio_why = (
        "§10.6: ours come from our own uncontrolled run (t_ramp = 1 ms; the paper's start "
        "is unknown), not tuned; they depend strongly on the start ramp (sweep below)"
    )
    for i in range(3):
        for j in (1, 2):
            add(
                _row(
                    "simulation",
                    f"sim.emc_ratio.link{i + 1}.mode{j + 1}",
                    f"EMC ratio c_{i + 1}{j + 1}, eq. (22)",
                    PAPER_RATIOS[i][j],
                    ratios[i, j],
                    ratio_why,
                )
            )
    g_q1, _ = (float(x) for x in lqr_gains(sim.omega[0, 0], SIMULATION_WEIGHTING))
    not_given = "not given by the paper"
    add(
        _row(
            "simulation",
            "sim.weighting",
            "weighting λ of (12)",
            None,
            SIMULATION_WEIGHTING,
            f"{not_given} (§10.5): the λ whose LQR g_v equals the experiment's 24.3 (§6)",
        )
    )
    add(
        _row(
            "simulation",
            "sim.g_q.mode1",
            "LQR g_q of mode 1 (1/s²)",
            None,
            sim.g_q[0, 0],
            f"{not_given}; exact LQR of (12) (§6, §10.1); (13)'s scaled k_p = g_q/ω_1 = "
            f"{g_q1 / sim.omega[0, 0]:.4g}",
        )
    )
    add(
        _row(
            "simulation",
            "sim.g_v.mode1",
            "LQR g_v of mode 1 (1/s)",
            None,
            sim.g_v[0, 0],
            f"{not_given}; exact LQR of (12) for λ (§6); equal to (13)'s k_d",
        )
    )
    _case_rows(add, sim, "sim", "simulation", "EMC")

    # Experiment (§4): link 1 only.
    exp_gains = "applied literally as the g_q, g_v of (10); the paper's k_p is the scaled-state gain of (13) (MODEL.md §6, §10.1)"
    add(
        _row(
            "experiment",
            "exp.g_q",
            "mode-1 gain k_p^11 → our g_q (1/s²)",
            PAPER["g_q"],
            exp.g_q[0, 0],
            exp_gains,
            exp_gains,
        )
    )
    add(
        _row(
            "experiment",
            "exp.g_v",
            "mode-1 gain k_d^11 → our g_v (1/s)",
            PAPER["g_v"],
            exp.g_v[0, 0],
            exp_gains,
            exp_gains,
        )
    )
    add(
        _row(
            "experiment",
            "exp.mode2_ratio",
            "mode-2 ratio k^12 / k^11",
            PAPER["mode2_ratio"],
            exp.g_q[0, 1] / exp.g_q[0, 0],
            "the paper's value, used as given (§6)",
            "the paper's value, used as given (§6)",
        )
    )
    _case_rows(add, exp, "exp", "experiment", "controlled")

    # Start-ramp sweep (§10.6).
    for ramp, c in sweep.items():
        ms = f"{ramp * 1e3:g}"
        for i in range(3):
            for j in (1, 2):
                add(
                    _row(
                        "t_ramp sweep",
                        f"sweep.t_ramp_{ms}ms.emc_ratio.link{i + 1}.mode{j + 1}",
                        f"EMC ratio c_{i + 1}{j + 1} at t_ramp = {ms} ms",
                        PAPER_RATIOS[i][j],
                        c[i, j],
                        "§10.6: the ratios depend strongly on the start ramp; the paper's start is unknown",
                    )
                )
    return rows


def _case_rows(add, case: CaseResult, prefix: str, section: str, label: str) -> None:
    """Closed-loop damping and metrics rows of one case."""
    unc, ctl = case.uncontrolled.metrics, case.controlled.metrics
    experiment = prefix == "exp"
    links = "link 1" if experiment else "mean of links"
    suffix = ".link1" if experiment else ""
    zeta = case.zeta[0, :2]
    added = case.closed_loop_zeta - zeta
    poles_why = (
        f"not in the paper; closed-loop poles (flexjax.control.poles), open loop {zeta[0]:.3g} / "
        f"{zeta[1]:.3g}"
    )
    for j in (0, 1):
        add(
            _row(
                section,
                f"{prefix}.closed_loop_zeta{j + 1}.link1",
                f"closed-loop ζ of mode {j + 1}, link 1",
                None,
                case.closed_loop_zeta[j],
                poles_why,
            )
        )
    if experiment:
        no_number = "not reported by the paper (it shows Figs. 8–10)"
        controlled_note = no_number
    else:
        ratios = np.asarray(case.description["emc_ratios"])[0]
        no_number = "not reported by the paper (it shows Figs. 5–6)"
        controlled_note = (
            "the paper shows Fig. 5 only ('suppressed rapidly'); ours is weak because after the "
            "1 ms ramp modes 2–3 dominate w(3L/4) and get only c = "
            f"{ratios[1]:.2g} / {ratios[2]:.2g} of the mode-1 gains (§10.6)"
        )
    short = (
        f"§6: the literal gains of (10) raise ζ_1 by {added[0]:.3g} and ζ_2 by only "
        f"{added[1]:.3g} (MODEL.md's prototype: 33 % / 13 %, 0.11 s); §10.5: our start ramp "
        "and damping are chosen, not measured, and the rig's LUSM drive is not modelled"
    )
    for key, quantity in (
        ("reduction_mode1_pct", "spectral reduction of q̂_11 at f_1 (%)"),
        ("reduction_mode2_pct", "spectral reduction of q̂_12 at f_2 (%)"),
    ):
        add(
            _row(
                section,
                f"{prefix}.{key}{suffix}",
                quantity if experiment else quantity.replace("q̂_1", "q̂_i") + ", mean of links",
                PAPER[key] if experiment else None,
                ctl[key + suffix],
                short if experiment else controlled_note,
            )
        )
    settling_q = f"residual settling time, {links if experiment else 'max over links'} (s)"
    settling_why = (
        short + "; ours is the last exceedance of 5 % of the uncontrolled residual peak of "
        "w(3L/4) (§7), the paper's is read from Figs. 8–10"
    )
    for tag, m in (("uncontrolled", unc), (label, ctl)):
        paper = PAPER["settling_s"] if (experiment and tag == label) else None
        why = (
            no_number if tag == "uncontrolled" else settling_why if experiment else controlled_note
        )
        add(
            _row(
                section,
                f"{prefix}.settling_s{suffix}.{tag}",
                f"{settling_q}, {tag}",
                paper,
                m["settling_s" + suffix],
                why,
                bound=paper is not None,
            )
        )
    for key, quantity in (
        ("rms_motion_mm", f"RMS w(3L/4) during motion, {links} (mm)"),
        ("rms_residual_mm", f"RMS w(3L/4) after the stop, {links} (mm)"),
    ):
        for tag, m in (("uncontrolled", unc), (label, ctl)):
            add(
                _row(
                    section,
                    f"{prefix}.{key}{suffix}.{tag}",
                    f"{quantity}, {tag}",
                    None,
                    m[key + suffix],
                    no_number if tag == "uncontrolled" else controlled_note,
                )
            )
    patches = "link 1's patches" if experiment else "all patches"
    for key, quantity in (
        ("v_peak", f"peak actuator voltage, {patches} (V)"),
        ("v_rms", f"RMS actuator voltage, {patches} (V)"),
    ):
        add(
            _row(
                section,
                f"{prefix}.{key}{suffix}.{label}",
                quantity,
                None,
                ctl[key + suffix],
                "not reported by the paper",
            )
        )


def _fmt(value: float | None, bound: bool = False) -> str:
    if value is None:
        return "—"
    text = "inf" if math.isinf(value) else f"{value:.4g}"
    return f"≤ {text}" if bound else text


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows as a Markdown table, then a compact view of the t_ramp sweep."""
    lines = ["| key | quantity | paper | ours | why |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| `{r['key']}` | {r['quantity']} | {_fmt(r['paper'], r['paper_is_bound'])} | "
            f"{_fmt(r['ours'])} | {r['why']} |"
        )
    sweep: dict[str, dict[str, float]] = {}
    for r in rows:
        if r["key"].startswith("sweep."):
            ramp, _, link, mode = r["key"].split(".")[1:]
            sweep.setdefault(ramp, {})[f"c_{link[-1]}{mode[-1]}"] = r["ours"]
    if sweep:
        cols = [f"c_{i}{j}" for i in (1, 2, 3) for j in (2, 3)]
        lines += ["", "EMC ratios vs start ramp (MODEL.md §10.6):", ""]
        lines.append("| t_ramp | " + " | ".join(cols) + " |")
        lines.append("|---" * (len(cols) + 1) + "|")
        paper = [PAPER_RATIOS[int(c[2]) - 1][int(c[3]) - 1] for c in cols]
        lines.append("| paper, eq. (22) | " + " | ".join(_fmt(p) for p in paper) + " |")
        for ramp, values in sweep.items():
            label = ramp.removeprefix("t_ramp_").replace("ms", " ms")
            lines.append(f"| {label} | " + " | ".join(_fmt(values[c]) for c in cols) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures


def write_figures(sim: CaseResult, exp: CaseResult, out: Path) -> list[Path]:
    """Figs. 5, 6, 8–12 of the paper as PNG files in `out`; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    styles = {"uncontrolled": dict(color="0.6", lw=1.3), "controlled": dict(color="C3", lw=0.6)}

    def finish(fig, name: str) -> None:
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    def stop_line(ax, case: CaseResult) -> None:
        ax.axvline(case.motion_end_s, color="k", ls=":", lw=0.8)

    # Fig. 5: w(3L/4) of the three links, simulation case.
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, ax in enumerate(axes):
        for tag, run in (("uncontrolled", sim.uncontrolled), ("EMC", sim.controlled)):
            w = probe_deflection(run.q, sim.probe_shapes)[:, i] * 1e3
            ax.plot(
                sim.t,
                w,
                label=tag,
                **styles["uncontrolled" if tag == "uncontrolled" else "controlled"],
            )
        stop_line(ax, sim)
        ax.set_ylabel(f"link {i + 1}: w(3L/4) (mm)")
    axes[0].legend(loc="upper right")
    axes[0].set_title("Fig. 5: deflection at 3L/4, simulation case (dotted: motion stops)")
    axes[-1].set_xlabel("t (s)")
    finish(fig, "fig05_deflection_three_links.png")

    # Fig. 6: first three modal responses of link 1 (filter estimates), simulation case.
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for j, ax in enumerate(axes):
        for tag, run in (("uncontrolled", sim.uncontrolled), ("EMC", sim.controlled)):
            x = run.q_hat[:, 0, j] * sim.probe_shapes[0, j] * 1e3
            ax.plot(
                sim.t,
                x,
                label=tag,
                **styles["uncontrolled" if tag == "uncontrolled" else "controlled"],
            )
        stop_line(ax, sim)
        ax.set_ylabel(f"Y_{j + 1}(3L/4) q̂_1{j + 1} (mm)")
    axes[0].legend(loc="upper right")
    axes[0].set_title("Fig. 6: modal responses of link 1 at 3L/4, simulation case")
    axes[-1].set_xlabel("t (s)")
    finish(fig, "fig06_modes_link1.png")

    # Figs. 8–10: sensor voltages of link 1, experiment case.
    for k, (number, where) in enumerate(((8, "quarter"), (9, "mid"), (10, "three-quarter"))):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for tag, run in (("uncontrolled", exp.uncontrolled), ("controlled", exp.controlled)):
            ax.plot(exp.t, run.v_sensor[:, 0, k], label=tag, **styles[tag])
        stop_line(ax, exp)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("sensor voltage V_s (V)")
        ax.set_title(f"Fig. {number}: sensor at the {where} point of link 1, experiment case")
        ax.legend(loc="upper right")
        finish(fig, f"fig{number:02d}_sensor_{where.replace('-', '_')}_link1.png")

    # Figs. 11–12: spectra of q̂_11 and q̂_12, experiment case.
    dt = float(exp.t[1] - exp.t[0])
    for j, number in ((0, 11), (1, 12)):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for tag, run in (("uncontrolled", exp.uncontrolled), ("controlled", exp.controlled)):
            freqs, amp = amplitude_spectrum(run.q_hat[:, 0, j] * exp.probe_shapes[0, j] * 1e3, dt)
            band = freqs <= 400
            ax.plot(freqs[band], amp[band], label=tag, **styles[tag])
        for mark in (92, 244):
            ax.axvline(mark, color="k", ls=":", lw=0.8)
            ax.text(
                mark, 1.0, f" {mark} Hz", transform=ax.get_xaxis_transform(), va="top", fontsize=8
            )
        reduction = exp.controlled.metrics[f"reduction_mode{j + 1}_pct.link1"]
        ax.set_xlim(0, 400)
        ax.set_xlabel("f (Hz)")
        ax.set_ylabel(f"amplitude of Y_{j + 1}(3L/4) q̂_1{j + 1} (mm)")
        ax.set_title(
            f"Fig. {number}: spectrum of mode {j + 1} of link 1, experiment case "
            f"(reduction {reduction:.1f} %, paper {PAPER[f'reduction_mode{j + 1}_pct']} %)"
        )
        ax.legend(loc="upper right")
        finish(fig, f"fig{number}_spectrum_mode{j + 1}_link1.png")
    return paths


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of `python -m train.reproduce`."""
    p = argparse.ArgumentParser(
        prog="python -m train.reproduce", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--json", default=None, help="also write the table's rows as JSON to this file")
    p.add_argument(
        "--quick", action="store_true", help="reduced run for CI: 1 revolution, t_ramp ∈ {1, 10} ms"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run both cases and the sweep; write figures, table.md and (with --json) JSON."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    # A script may set JAX's configuration; the library never does (MODEL.md §9).
    jax.config.update("jax_enable_x64", True)
    n_rev = 1 if args.quick else 5
    ramps = QUICK_RAMPS_S if args.quick else RAMPS_S
    t_ramp = ramps[0]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    sim = run_case("simulation", n_rev, t_ramp)
    exp = run_case("experiment", n_rev, t_ramp)
    sweep = sweep_ratios(ramps, n_rev, known={t_ramp: np.asarray(sim.description["emc_ratios"])})
    for case in (sim, exp):
        for run in (case.uncontrolled, case.controlled):
            if run.metrics["diverged"]:
                print(
                    f"error: the {case.name} case diverged at {run.metrics['diverged_at_s']} s",
                    file=sys.stderr,
                )
                return 1
    figures = write_figures(sim, exp, out)
    rows = build_rows(sim, exp, sweep)
    table = markdown_table(rows)
    elapsed = time.perf_counter() - start
    header = (
        f"# Reproduction of the paper ({'quick' if args.quick else 'full'} run: "
        f"{n_rev} revolution(s), t_ramp = {t_ramp * 1e3:g} ms, rest {REST_S} s, float64, "
        f"ideal modal velocity)\n"
    )
    (out / "table.md").write_text(header + "\n" + table + "\n")
    print(header)
    print(table)
    if args.json:
        payload = {
            "config": {
                "quick": args.quick,
                "n_rev": n_rev,
                "t_ramp_s": t_ramp,
                "rest_s": REST_S,
                "sweep_t_ramp_s": list(ramps),
                "velocity": "ideal",
                "dtype": "float64",
            },
            "rows": [{k: finite_value(v) for k, v in r.items()} for r in rows],
            "figures": [str(p) for p in figures],
            "runtime_s": elapsed,
        }
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")
    print(f"\nfigures and table.md in {out}/ ({len(figures)} figures); runtime {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
