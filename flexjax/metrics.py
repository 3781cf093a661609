"""Metrics of rollouts (MODEL.md §7): plain NumPy, on concrete arrays after a rollout.

Everything is SI inside; the `*_mm` keys are the only millimetre values. Definitions
that MODEL.md leaves open, chosen here:

- Phases: motion is t < `motion_end_s` (the stop, e.g. `trajectory.motion_time`),
  residual is t ≥ `motion_end_s`, on the trace's uniform control grid.
- Where deflection is read: w = Σ_j Y_j(x) q_j at the point whose mode shapes Y_j(x)
  (3, r) the caller passes as `shapes` (`probe_deflection`). For MODEL.md §7 that is the
  tip x = L (`ModelConstants.tip_shapes`: the harness, the benchmark); the paper's
  figures read 3L/4 (`ModelConstants.probe_shapes`: `train.reproduce` only). The
  reference (uncontrolled residual peak) must read the same point as the run.
  (`probe_shapes=` is the old name of the `shapes=` keyword, still accepted.)
- RMS values are over the samples of the phase; `peak_residual_mm` is max |w| over the
  residual samples.
- `settling_s` is measured from the stop: t_last − `motion_end_s`, where t_last is the
  last residual sample with |w| > 5 % of the uncontrolled residual peak of the same link;
  0.0 if no residual sample exceeds, `inf` if the last sample of the run exceeds.
- Losses (`PeriodCosts`, `loss_metrics`): the kernel's cost of each control period n,
  [t_n, t_{n+1}), summed on the plant grid by `flexjax.loop.control_step`. `loss_vib`
  is the sum of the vibration costs (the kernel run with `weights.vibration_only()`);
  `loss_motion` / `loss_residual` split it by period: a period counts as residual when
  it starts at or after the stop (by default t_n ≥ `motion_end_s`; the harness passes
  the kernel's own phase, since_stop ≥ 0 at the period's first plant step). When the
  stop falls on a control sample, as on every benchmark member (1 ms periods; stops at
  0.2 s and 1.001 s), the split is exact. Otherwise the period that straddles the stop
  counts as motion, so `loss_motion` holds up to one period of residual cost (the
  kernel's phase weights themselves are per plant step and unaffected). `loss` is
  `loss_vib` plus the voltage terms (`flexjax.objective.voltage_rate` × T_c per period),
  i.e. the full objective.
- `score` = loss_vib / loss_vib of no control on the same member, plant and noise draw
  (`Reference.loss_vib`): 0 perfect, 1 no control (exactly 1.0 for the uncontrolled run
  itself, whose sums are the same sums).
- `qs_share` (`quasi_static_share`, a property of the member, reported on its
  uncontrolled run): sqrt(Σ w_qs²) / sqrt(Σ w²) over the motion samples and the three
  links (per link on `.linkN`), w_qs = Σ_j Y_j q_qs,j with q_qs = f / ω²
  (`flexjax.drive.quasi_static`).
- Spectra (`flexjax.spectra`): amplitude-corrected Hann spectra. A reduction is
  100 (1 − A_controlled / A_uncontrolled), A the peak within ±10 % of f_j of q̂_ij over
  the whole run; None without q̂ (or without mode j in q̂ or in the reference).
- `v_act` row n is held from t_n to t_{n+1} (in a trace the last row repeats and holds
  for no time): ∫V² dt = Σ_{n<N−1} V_n² (t_{n+1} − t_n) exactly, and `v_rms` is the
  square root of its time mean. Records of whole control periods (the harness's,
  `hold_last=True`) hold the last row for a period too: v_rms = sqrt(Σ_n V_n² / N) per
  patch, over all N periods, the budget of `flexjax.bound`. `vib_energy` integrates with the trapezoid rule.
- Aggregation per run: rms_* mean over links; peak_residual and settling max over
  links; reductions mean over the controlled links; v_peak, v_rms over all 9 patches;
  control_energy, vib_energy summed. Per-link values carry `.link1` … `.link3` (not the
  losses and the score: the kernel's cost is one number per period).
- Over members (`summarize`), the pooled budget and `bound_fraction`'s formula:
  `flexjax.statistics`.
- Divergence (`flexjax.divergence`, the one definition): a run is diverged (every metric
  None, `diverged` True, `diverged_at_s` its time) at its first non-finite or
  over-5-mm sample, or, given `v_saturation`, when it is a saturated limit cycle; the
  earlier of the two is reported, with `diverged_reason` (one of `DIVERGENCE_REASONS`)
  when `v_saturation` is given. No metric is ever NaN: inputs that would give one raise.

The names of `flexjax.divergence`, `flexjax.spectra` and `flexjax.statistics` that this
module exported before they moved there are still importable from here (`__all__`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexjax.divergence import (
    DIVERGENCE_DEFLECTION_M,
    DIVERGENCE_REASONS,
    LIMIT_CYCLE_FRACTION,
    SATURATION_TOLERANCE,
    STATUS_KEYS,
    divergence,
    find_divergence,
    find_limit_cycle,
)
from flexjax.spectra import SPECTRAL_BAND, amplitude_spectrum, peak_amplitude
from flexjax.statistics import (
    BOOTSTRAP_RESAMPLES,
    CONFIDENCE,
    bootstrap_interval,
    bound_fraction,
    pooled_v_rms,
    summarize,
)

__all__ = [
    "BOOTSTRAP_RESAMPLES",
    "CONFIDENCE",
    "DIVERGENCE_DEFLECTION_M",
    "DIVERGENCE_REASONS",
    "LIMIT_CYCLE_FRACTION",
    "LOSS_KEYS",
    "METRIC_KEYS",
    "NO_CONTROL_KEYS",
    "SATURATION_TOLERANCE",
    "SETTLING_FRACTION",
    "SPECTRAL_BAND",
    "TABLE_KEYS",
    "PeriodCosts",
    "Reference",
    "amplitude_spectrum",
    "batch_metrics",
    "bootstrap_interval",
    "bound_fraction",
    "divergence",
    "find_divergence",
    "find_limit_cycle",
    "link_key",
    "loss_metrics",
    "metric_keys",
    "peak_amplitude",
    "pooled_v_rms",
    "probe_deflection",
    "quasi_static_share",
    "reference_from_trace",
    "reference_from_uncontrolled",
    "rollout_metrics",
    "summarize",
    "trace_metrics",
]

SETTLING_FRACTION = 0.05  # of the uncontrolled residual peak (MODEL.md §7)

N_LINKS = 3
N_REDUCED_MODES = 2  # reduction_mode1_pct, reduction_mode2_pct

LOSS_KEYS = ("loss", "loss_vib", "loss_motion", "loss_residual")
_PER_LINK_KEYS = (
    "rms_motion_mm",
    "rms_residual_mm",
    "peak_residual_mm",
    "settling_s",
    "reduction_mode1_pct",
    "reduction_mode2_pct",
    "v_peak",
    "v_rms",
    "control_energy",
    "vib_energy",
)  # each is also reported per link as KEY.link1 … KEY.link3 (reductions: controlled links)
# The headline keys after "loss": a table's columns are TABLE_KEYS = ("loss", *METRIC_KEYS)
# (as train.benchmark and train.tune build them). The new keys come last, so that tables
# and plots that show the first few keep their columns.
METRIC_KEYS = (*_PER_LINK_KEYS, "loss_vib", "loss_motion", "loss_residual", "score")
TABLE_KEYS = ("loss", *METRIC_KEYS)
# Keys of a member's uncontrolled run only (train.harness adds them to "none"'s runs).
NO_CONTROL_KEYS = ("qs_share",)
_REDUCTION_KEYS = ("reduction_mode1_pct", "reduction_mode2_pct")


def link_key(key: str, link: int) -> str:
    """Per-link key of `key` for the 0-based `link`: "KEY.link1" … "KEY.link3"."""
    return f"{key}.link{link + 1}"


def metric_keys(controlled_links: Iterable[int] = (0, 1, 2)) -> tuple[str, ...]:
    """All metric keys of `rollout_metrics`: "loss", the headline keys (`METRIC_KEYS`),
    then the per-link keys."""
    controlled = _check_links(controlled_links)
    keys = ["loss", *METRIC_KEYS]
    for key in _PER_LINK_KEYS:
        links = controlled if key in _REDUCTION_KEYS else range(N_LINKS)
        keys += [link_key(key, i) for i in links]
    return tuple(keys)


def probe_deflection(q: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """Deflection (m) per link at the point whose mode shapes Y_j(x) are `shapes` (3, r):
    Σ_j Y_j(x) q_j, (..., 3, r) → (..., 3). `shapes` broadcasts against `q`: pass
    `ModelConstants.tip_shapes` for w(L), `probe_shapes` for w(3L/4)."""
    return np.sum(np.asarray(q) * np.asarray(shapes), axis=-1)


@dataclass(frozen=True)
class PeriodCosts:
    """The kernel's cost of each control period n, [t_n, t_{n+1}): what the losses are
    sums of (module docstring).

    `vibration` (N,): Σ over the period's plant steps of the vibration term · dt, i.e.
    `flexjax.loop.Sample.cost` of a kernel run with `weights.vibration_only()`.
    `voltage` (N,) or None: the period's voltage terms, `flexjax.objective.voltage_rate`
    of its held voltages × T_c (None: `loss` is not available). `residual` (N,) bool or
    None: whether each period counts after the stop (None: t_n ≥ `motion_end_s`).
    """

    vibration: np.ndarray
    voltage: np.ndarray | None = None
    residual: np.ndarray | None = None

    def __post_init__(self) -> None:
        vib = np.asarray(self.vibration, dtype=float)
        if vib.ndim != 1:
            raise ValueError(f"vibration costs must have shape (N,), got {vib.shape}")
        object.__setattr__(self, "vibration", vib)
        if self.voltage is not None:
            volt = np.asarray(self.voltage, dtype=float)
            if volt.shape != vib.shape:
                raise ValueError(f"voltage costs {volt.shape} must match vibration's {vib.shape}")
            object.__setattr__(self, "voltage", volt)
        if self.residual is not None:
            res = np.asarray(self.residual)
            if res.shape != vib.shape or res.dtype != bool:
                raise ValueError(f"residual must be a bool array of shape {vib.shape}")
            object.__setattr__(self, "residual", res)


def loss_metrics(costs: PeriodCosts, t: np.ndarray, motion_end_s: float) -> dict[str, float | None]:
    """The losses "loss", "loss_vib", "loss_motion", "loss_residual" of the period costs
    `costs` on the control grid `t` (N,) (module docstring); "loss" is None without
    voltage costs."""
    t = np.asarray(t, dtype=float)
    vib = costs.vibration
    if vib.shape != t.shape:
        raise ValueError(f"{vib.shape[0]} period costs for {t.shape[0]} samples")
    residual = t >= motion_end_s if costs.residual is None else costs.residual
    loss_vib = float(np.sum(vib))
    loss = None if costs.voltage is None else loss_vib + float(np.sum(costs.voltage))
    return {
        "loss": loss,
        "loss_vib": loss_vib,
        "loss_motion": float(np.sum(vib[~residual])),
        "loss_residual": float(np.sum(vib[residual])),
    }


def quasi_static_share(
    t: np.ndarray, q: np.ndarray, q_qs: np.ndarray, shapes: np.ndarray, motion_end_s: float
) -> dict[str, float]:
    """`qs_share` of an uncontrolled run (MODEL.md §7): RMS of the quasi-static deflection
    over RMS of the deflection during the motion (t < `motion_end_s`), both read with
    `shapes` (3, r) (the tip, for MODEL.md §7). q (N, 3, r) the run's modal coordinates,
    q_qs (N, 3, r) = f / ω² at the same samples (`flexjax.drive.quasi_static`).

    Returns {"qs_share": over the three links together (the ratio of the RMS over links
    and samples, so each link weighs by its deflection), "qs_share.link1" … ".link3"}.
    """
    t = np.asarray(t, dtype=float)
    w = probe_deflection(np.asarray(q, dtype=float), shapes)
    w_qs = probe_deflection(np.asarray(q_qs, dtype=float), shapes)
    if w.shape != w_qs.shape or w.shape != (t.size, N_LINKS):
        raise ValueError(f"q {np.shape(q)} and q_qs {np.shape(q_qs)} must be (N={t.size}, 3, r)")
    motion = t < motion_end_s
    dynamic = np.sum(w[motion] ** 2, axis=0)
    static = np.sum(w_qs[motion] ** 2, axis=0)
    if not (motion.any() and np.isfinite(dynamic).all() and (dynamic > 0).all()):
        raise ValueError("qs_share needs motion samples with a finite, non-zero deflection")
    out = {"qs_share": float(np.sqrt(static.sum() / dynamic.sum()))}
    for i in range(N_LINKS):
        out[link_key("qs_share", i)] = float(np.sqrt(static[i] / dynamic[i]))
    return out


@dataclass(frozen=True)
class Reference:
    """What the relative metrics need from the uncontrolled run of the same scenario."""

    residual_peak_m: np.ndarray  # (3,) max |w| after the stop at the point read, m
    frequencies_hz: np.ndarray  # (3, 2) f_1, f_2 of each link, Hz
    mode_peaks: np.ndarray | None = None  # (3, k ≤ 2) spectral peaks of q̂_i1, q̂_i2; None without q̂
    loss_vib: float | None = None  # no control's loss_vib, the score's denominator; None: no score

    def __post_init__(self) -> None:
        peak = np.asarray(self.residual_peak_m, dtype=float)
        if peak.shape != (N_LINKS,) or not (np.isfinite(peak).all() and (peak > 0).all()):
            raise ValueError(f"residual_peak_m must be 3 finite positive values, got {peak}")
        object.__setattr__(self, "residual_peak_m", peak)
        object.__setattr__(self, "frequencies_hz", _frequencies(self.frequencies_hz))
        if self.mode_peaks is not None:
            a = np.asarray(self.mode_peaks, dtype=float)
            if a.ndim != 2 or a.shape[0] != N_LINKS or not 1 <= a.shape[1] <= N_REDUCED_MODES:
                raise ValueError(f"mode_peaks must have shape (3, 1 or 2), got {a.shape}")
            if not (np.isfinite(a).all() and (a > 0).all()):
                raise ValueError(f"mode_peaks must be finite and positive, got {a}")
            object.__setattr__(self, "mode_peaks", a)
        if self.loss_vib is not None:
            value = float(self.loss_vib)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"loss_vib of no control must be finite and > 0, got {value}")
            object.__setattr__(self, "loss_vib", value)


def reference_from_uncontrolled(
    t: np.ndarray,
    q: np.ndarray,
    q_hat: np.ndarray | None,
    *,
    shapes: np.ndarray | None = None,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float],
    costs: PeriodCosts | None = None,
    probe_shapes: np.ndarray | None = None,
) -> Reference:
    """`Reference` from the uncontrolled run: t (N,), q (N, 3, r), q̂ (N, 3, r_ctrl) or
    None, `shapes` (3, r) the mode shapes at the point read (the run's metrics must read
    the same), `frequencies_hz` (2,) or (3, 2) the f_1, f_2 searched (±10 %) in q̂'s
    spectra, `costs` the run's period costs (for `loss_vib`, the score's denominator)."""
    shapes = _shapes(shapes, probe_shapes)
    t, dt = _time_grid(t)
    q = np.asarray(q, dtype=float)
    if not np.isfinite(q).all():
        raise ValueError("the uncontrolled run has non-finite q")
    w = probe_deflection(q, shapes)
    residual = t >= motion_end_s
    if not residual.any():
        raise ValueError(f"no sample at or after motion_end_s={motion_end_s!r} s")
    freqs = _frequencies(frequencies_hz)
    peaks = None
    if q_hat is not None:
        peaks = _mode_peaks(np.asarray(q_hat, dtype=float), dt, freqs)
    loss_vib = None if costs is None else loss_metrics(costs, t, motion_end_s)["loss_vib"]
    return Reference(
        residual_peak_m=np.abs(w[residual]).max(axis=0),
        frequencies_hz=freqs,
        mode_peaks=peaks,
        loss_vib=loss_vib,
    )


def reference_from_trace(
    trace: Mapping[str, Any],
    *,
    shapes: np.ndarray | None = None,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float],
    probe_shapes: np.ndarray | None = None,
) -> Reference:
    """`reference_from_uncontrolled` of a trace dict (flexjax.trace layout; no costs)."""
    return reference_from_uncontrolled(
        trace["t"],
        trace["q"],
        trace.get("q_hat"),
        shapes=_shapes(shapes, probe_shapes),
        motion_end_s=motion_end_s,
        frequencies_hz=frequencies_hz,
    )


def rollout_metrics(
    t: np.ndarray,
    q: np.ndarray,
    q_dot: np.ndarray,
    v_act: np.ndarray,
    w_patch: np.ndarray,
    q_hat: np.ndarray | None,
    *,
    omega: np.ndarray,
    shapes: np.ndarray | None = None,
    motion_end_s: float,
    reference: Reference,
    frequencies_hz: np.ndarray | Sequence[float] | None = None,
    controlled_links: Iterable[int] = (0, 1, 2),
    costs: PeriodCosts | None = None,
    v_saturation: float | None = None,
    probe_shapes: np.ndarray | None = None,
    hold_last: bool = False,
) -> dict[str, Any]:
    """Metrics of one run (module docstring): t (N,), q and q̇ (N, 3, r), v_act and
    w_patch (N, 3, m), q̂ (N, 3, r_ctrl) or None, omega (3, r) rad/s, `shapes` (3, r) the
    mode shapes at the point the deflection metrics read (`ModelConstants.tip_shapes`
    for MODEL.md §7; the reference must read the same point).

    `frequencies_hz` defaults to the reference's, and must equal them if given.
    `controlled_links` are 0-based. `costs` (the run's period costs) give the losses, and
    with `reference.loss_vib` the score (None without). `v_saturation` (V, the amplifier
    limit) turns on the saturated-limit-cycle check and adds "diverged_reason".
    `hold_last`: the last row of `v_act` holds for one sample interval like every other
    (records of whole control periods, as the harness's: v_rms is then the RMS over all N
    rows, the budget `flexjax.bound` uses); False: it holds for no time (a trace).

    Returns {"diverged", "diverged_at_s", ["diverged_reason",] every key of
    `metric_keys(controlled_links)`} with float values (None if diverged).
    """
    shapes = _shapes(shapes, probe_shapes)
    controlled = _check_links(controlled_links)
    freqs = reference.frequencies_hz
    if frequencies_hz is not None and not np.allclose(_frequencies(frequencies_hz), freqs):
        raise ValueError(
            f"frequencies_hz {np.asarray(frequencies_hz).tolist()} differ from the "
            f"reference's {freqs.tolist()}: the reductions would compare different peaks"
        )
    t, dt = _time_grid(t)
    n = t.size
    q, q_dot, v_act, w_patch = (np.asarray(a, dtype=float) for a in (q, q_dot, v_act, w_patch))
    for name, a in (("q", q), ("q_dot", q_dot), ("v_act", v_act), ("w_patch", w_patch)):
        if a.ndim != 3 or a.shape[:2] != (n, N_LINKS):
            raise ValueError(f"{name} must have shape (N={n}, 3, ·), got {a.shape}")
    states = [q, q_dot]
    if q_hat is not None:
        q_hat = np.asarray(q_hat, dtype=float)
        if q_hat.ndim != 3 or q_hat.shape[:2] != (n, N_LINKS):
            raise ValueError(f"q_hat must have shape (N={n}, 3, r_ctrl), got {q_hat.shape}")
        states.append(q_hat)
    keys = metric_keys(controlled)
    found = divergence(
        t, w_patch, *states, v_act=v_act, v_saturation=v_saturation, motion_end_s=motion_end_s
    )
    status: dict[str, Any] = {
        "diverged": found is not None,
        "diverged_at_s": None if found is None else found[0],
    }
    if v_saturation is not None:
        status["diverged_reason"] = None if found is None else found[1]
    if found is not None:
        return {**status, **dict.fromkeys(keys)}

    motion = t < motion_end_s
    residual = ~motion
    if not motion.any() or not residual.any():
        raise ValueError(
            f"motion_end_s={motion_end_s!r} s leaves no motion or no residual sample "
            f"in t = [{t[0]}, {t[-1]}] s"
        )
    w = probe_deflection(q, shapes)  # (N, 3)
    per_link: dict[str, np.ndarray | list[float | None]] = {
        "rms_motion_mm": 1e3 * np.sqrt(np.mean(w[motion] ** 2, axis=0)),
        "rms_residual_mm": 1e3 * np.sqrt(np.mean(w[residual] ** 2, axis=0)),
        "peak_residual_mm": 1e3 * np.abs(w[residual]).max(axis=0),
        "settling_s": _settling(
            t[residual], w[residual], SETTLING_FRACTION * reference.residual_peak_m, motion_end_s
        ),
    }
    peaks = None if q_hat is None else _mode_peaks(q_hat, dt, freqs)
    for j, key in enumerate(_REDUCTION_KEYS):
        available = (
            peaks is not None
            and reference.mode_peaks is not None
            and j < min(peaks.shape[1], reference.mode_peaks.shape[1])
        )
        per_link[key] = [
            100.0 * (1.0 - peaks[i, j] / reference.mode_peaks[i, j]) if available else None
            for i in range(N_LINKS)
        ]
    if hold_last:  # every row is a whole period's held voltage (the kernel's records)
        hold = np.full(n, dt)
        duration = n * dt
    else:  # v_act row n holds over [t_n, t_{n+1}); the last row holds for no time
        hold = np.append(np.diff(t), 0.0)
        duration = t[-1] - t[0]
    v2 = np.einsum("n,nlm->lm", hold, v_act**2)  # (3, m) ∫V² dt per patch
    per_link["v_peak"] = np.abs(v_act).max(axis=(0, 2))
    per_link["v_rms"] = np.sqrt(v2.mean(axis=1) / duration)
    per_link["control_energy"] = v2.sum(axis=1)
    omega = np.asarray(omega, dtype=float)
    power = (omega**2 * q**2 + q_dot**2).sum(axis=-1)  # (N, 3)
    per_link["vib_energy"] = np.trapezoid(power, t, axis=0)

    losses = dict.fromkeys(LOSS_KEYS) if costs is None else loss_metrics(costs, t, motion_end_s)
    score = None
    if losses["loss_vib"] is not None and reference.loss_vib is not None:
        score = losses["loss_vib"] / reference.loss_vib
    out: dict[str, Any] = {**status, "loss": losses["loss"]}
    out["rms_motion_mm"] = _mean(per_link["rms_motion_mm"])
    out["rms_residual_mm"] = _mean(per_link["rms_residual_mm"])
    out["peak_residual_mm"] = float(np.max(per_link["peak_residual_mm"]))
    out["settling_s"] = float(np.max(per_link["settling_s"]))
    for key in _REDUCTION_KEYS:
        out[key] = _mean([per_link[key][i] for i in controlled])
    out["v_peak"] = float(np.max(per_link["v_peak"]))
    out["v_rms"] = float(np.sqrt(v2.mean() / duration))
    out["control_energy"] = float(v2.sum())
    out["vib_energy"] = float(np.sum(per_link["vib_energy"]))
    for key in ("loss_vib", "loss_motion", "loss_residual"):
        out[key] = losses[key]
    out["score"] = score
    for key in _PER_LINK_KEYS:
        links = controlled if key in _REDUCTION_KEYS else range(N_LINKS)
        for i in links:
            value = per_link[key][i]
            out[link_key(key, i)] = None if value is None else float(value)
    bad = [k for k, v in out.items() if isinstance(v, float) and math.isnan(v)]
    if bad:
        raise ValueError(f"metrics {bad} are NaN; check the inputs and the reference")
    assert tuple(k for k in out if k not in STATUS_KEYS) == keys
    return out


def trace_metrics(
    trace: Mapping[str, Any],
    reference: Reference,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float] | None,
    controlled_links: Iterable[int],
    shapes: np.ndarray,
    omega: np.ndarray,
    v_saturation: float | None = None,
) -> dict[str, Any]:
    """`rollout_metrics` of a trace dict (flexjax.trace layout; `q_hat` optional; a trace
    holds no period costs, so no losses)."""
    return rollout_metrics(
        trace["t"],
        trace["q"],
        trace["q_dot"],
        trace["v_act"],
        trace["w_patch"],
        trace.get("q_hat"),
        omega=omega,
        shapes=shapes,
        motion_end_s=motion_end_s,
        reference=reference,
        frequencies_hz=frequencies_hz,
        controlled_links=controlled_links,
        v_saturation=v_saturation,
    )


def batch_metrics(
    t: np.ndarray,
    q: np.ndarray,
    q_dot: np.ndarray,
    v_act: np.ndarray,
    w_patch: np.ndarray,
    q_hat: np.ndarray | None,
    *,
    omega: np.ndarray,
    shapes: np.ndarray | None = None,
    motion_end_s: float | Sequence[float],
    reference: Reference | Sequence[Reference],
    frequencies_hz: np.ndarray | Sequence[float] | None = None,
    controlled_links: Iterable[int] = (0, 1, 2),
    costs: Sequence[PeriodCosts] | None = None,
    v_saturation: float | None = None,
    probe_shapes: np.ndarray | None = None,
    hold_last: bool = False,
) -> list[dict[str, Any]]:
    """`rollout_metrics` of B runs: q, q̇, v_act, w_patch, q̂ carry a leading batch axis.

    Shared or per run (leading axis B): t ((N,) or (B, N)), omega and shapes ((3, r) or
    (B, 3, r)), motion_end_s (float or B floats), reference (one or B); `costs` one
    `PeriodCosts` per run or None.
    """
    shapes = _shapes(shapes, probe_shapes)
    q = np.asarray(q)
    b = q.shape[0]
    t, omega = np.asarray(t), np.asarray(omega)
    ends = np.broadcast_to(np.asarray(motion_end_s, dtype=float), (b,))
    refs = [reference] * b if isinstance(reference, Reference) else list(reference)
    if len(refs) != b:
        raise ValueError(f"got {len(refs)} references for a batch of {b}")
    if costs is not None and len(costs) != b:
        raise ValueError(f"got {len(costs)} period costs for a batch of {b}")
    controlled = _check_links(controlled_links)

    def pick(a: np.ndarray, shared_ndim: int, k: int) -> np.ndarray:
        return a[k] if a.ndim > shared_ndim else a

    return [
        rollout_metrics(
            pick(t, 1, k),
            q[k],
            np.asarray(q_dot)[k],
            np.asarray(v_act)[k],
            np.asarray(w_patch)[k],
            None if q_hat is None else np.asarray(q_hat)[k],
            omega=pick(omega, 2, k),
            shapes=pick(shapes, 2, k),
            motion_end_s=float(ends[k]),
            reference=refs[k],
            frequencies_hz=frequencies_hz,
            controlled_links=controlled,
            costs=None if costs is None else costs[k],
            v_saturation=v_saturation,
            hold_last=hold_last,
        )
        for k in range(b)
    ]


def _shapes(shapes: np.ndarray | None, probe_shapes: np.ndarray | None) -> np.ndarray:
    """The `shapes` argument (or its old name `probe_shapes`), exactly one of them."""
    if (shapes is None) == (probe_shapes is None):
        raise TypeError(
            "pass the mode shapes of the point read as shapes= (tip_shapes for MODEL.md §7, "
            "probe_shapes for 3L/4); probe_shapes= is its old name, not a second argument"
        )
    return np.asarray(shapes if shapes is not None else probe_shapes, dtype=float)


def _check_links(links: Iterable[int]) -> tuple[int, ...]:
    links = tuple(int(i) for i in links)
    if not links or len(set(links)) != len(links) or not set(links) <= set(range(N_LINKS)):
        raise ValueError(f"controlled_links must be distinct links among 0, 1, 2; got {links}")
    return tuple(sorted(links))


def _time_grid(t: np.ndarray) -> tuple[np.ndarray, float]:
    """`t` as float and its step; raises unless uniform and increasing."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t must have shape (N ≥ 2,), got {t.shape}")
    step = np.diff(t)
    dt = float((t[-1] - t[0]) / (t.size - 1))
    if not dt > 0 or not np.allclose(step, dt, rtol=1e-6, atol=0):
        raise ValueError("t must be a uniform increasing grid")
    return t, dt


def _frequencies(frequencies_hz: np.ndarray | Sequence[float]) -> np.ndarray:
    f = np.asarray(frequencies_hz, dtype=float)
    try:
        f = np.broadcast_to(f, (N_LINKS, N_REDUCED_MODES)).copy()
    except ValueError:
        raise ValueError(f"frequencies_hz must be (2,) or (3, 2), got {f.shape}") from None
    if not (np.isfinite(f).all() and (f > 0).all()):
        raise ValueError(f"frequencies_hz must be finite and positive, got {f}")
    return f


def _mode_peaks(q_hat: np.ndarray, dt: float, freqs: np.ndarray) -> np.ndarray:
    """(3, k) spectral peaks of q̂_i1 … q̂_ik, k = min(2, r_ctrl), within ±10 % of f_ij."""
    k = min(q_hat.shape[-1], N_REDUCED_MODES)
    f, amp = amplitude_spectrum(q_hat[..., :k], dt, axis=0)
    return np.asarray(peak_amplitude(f, amp, freqs[:, :k]))


def _settling(
    t: np.ndarray, w: np.ndarray, threshold: np.ndarray, motion_end_s: float
) -> np.ndarray:
    """Per link: t_last − motion_end_s of the last sample with |w| > threshold; 0.0 if
    none; inf if the last sample exceeds. t (n,), w (n, 3), threshold (3,)."""
    above = np.abs(w) > threshold
    out = np.zeros(w.shape[1])
    for i in range(w.shape[1]):
        hits = np.flatnonzero(above[:, i])
        if hits.size and hits[-1] == t.size - 1:
            out[i] = math.inf
        elif hits.size:
            out[i] = t[hits[-1]] - motion_end_s
    return out


def _mean(values: Sequence[float | None] | np.ndarray) -> float | None:
    """Mean as float; None if any value is None."""
    if any(v is None for v in values):
        return None
    return float(np.mean(np.asarray(values, dtype=float)))
