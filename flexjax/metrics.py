"""Metrics of rollouts (MODEL.md §7): plain NumPy, on concrete arrays after a rollout.

Everything is SI inside; the `*_mm` keys are the only millimetre values. Definitions
that MODEL.md leaves open, chosen here:

- Phases: motion is t < `motion_end_s` (the stop, e.g. `trajectory.motion_time`),
  residual is t ≥ `motion_end_s`, on the trace's uniform control grid.
- Deflection is w(3L/4) per link, `probe_deflection`. RMS values are over the samples of
  the phase; `peak_residual_mm` is max |w| over the residual samples.
- `settling_s` is measured from the stop: t_last − `motion_end_s`, where t_last is the
  last residual sample with |w| > 5 % of the uncontrolled residual peak of the same link;
  0.0 if no residual sample exceeds, `inf` if the last sample of the run exceeds.
- Spectra: periodic Hann window on the mean-removed signal, amplitude-corrected so that
  a tone of amplitude A on a whole number of periods peaks at exactly A
  (`amplitude_spectrum`). A reduction is 100 (1 − A_controlled / A_uncontrolled), A the
  peak within ±10 % of f_j of q̂_ij over the whole run; None without q̂ (or without
  mode j in q̂ or in the reference).
- `v_act` row n is held from t_n to t_{n+1} (the last row repeats and holds for no
  time): ∫V² dt = Σ_{n<N−1} V_n² (t_{n+1} − t_n) exactly, and `v_rms` is the square
  root of its time mean. `vib_energy` integrates with the trapezoid rule.
- Aggregation: rms_* mean over links; peak_residual and settling max over links;
  reductions mean over the controlled links; v_peak, v_rms over all 9 patches;
  control_energy, vib_energy summed. Per-link values carry `.link1` … `.link3`.
- A diverged run (`find_divergence`) has every metric None, `diverged` True and
  `diverged_at_s` its time. No metric is ever NaN: inputs that would give one raise.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DIVERGENCE_DEFLECTION_M",
    "METRIC_KEYS",
    "SETTLING_FRACTION",
    "SPECTRAL_BAND",
    "Reference",
    "amplitude_spectrum",
    "batch_metrics",
    "find_divergence",
    "link_key",
    "metric_keys",
    "peak_amplitude",
    "probe_deflection",
    "reference_from_trace",
    "reference_from_uncontrolled",
    "rollout_metrics",
    "summarize",
    "trace_metrics",
]

# 5 mm at a patch centre: ~35× the largest uncontrolled patch deflection of the paper
# circle (0.14 mm), far outside the linear small-deflection model (MODEL.md §7).
DIVERGENCE_DEFLECTION_M = 5e-3
SETTLING_FRACTION = 0.05  # of the uncontrolled residual peak (MODEL.md §7)
SPECTRAL_BAND = 0.10  # relative half-width of the band searched around f_j

N_LINKS = 3
N_REDUCED_MODES = 2  # reduction_mode1_pct, reduction_mode2_pct

METRIC_KEYS = (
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
_REDUCTION_KEYS = ("reduction_mode1_pct", "reduction_mode2_pct")


def find_divergence(t: np.ndarray, w_patch: np.ndarray, *states: np.ndarray) -> float | None:
    """Time of the first sample whose state is non-finite or whose patch deflection
    exceeds `DIVERGENCE_DEFLECTION_M`, or None. Arrays have the sample axis first."""
    w = np.asarray(w_patch)
    n = w.shape[0]
    bad = ~np.isfinite(w.reshape(n, -1)).all(axis=1) | (
        np.abs(np.nan_to_num(w, nan=np.inf)).reshape(n, -1).max(axis=1) > DIVERGENCE_DEFLECTION_M
    )
    for s in states:
        bad |= ~np.isfinite(np.asarray(s).reshape(n, -1)).all(axis=1)
    hits = np.flatnonzero(bad)
    return float(np.asarray(t)[hits[0]]) if hits.size else None


def link_key(key: str, link: int) -> str:
    """Per-link key of `key` for the 0-based `link`: "KEY.link1" … "KEY.link3"."""
    return f"{key}.link{link + 1}"


def metric_keys(controlled_links: Iterable[int] = (0, 1, 2)) -> tuple[str, ...]:
    """All metric keys of `rollout_metrics`: headline keys, then per-link keys."""
    controlled = _check_links(controlled_links)
    keys = list(METRIC_KEYS)
    for key in METRIC_KEYS:
        links = controlled if key in _REDUCTION_KEYS else range(N_LINKS)
        keys += [link_key(key, i) for i in links]
    return tuple(keys)


def probe_deflection(q: np.ndarray, probe_shapes: np.ndarray) -> np.ndarray:
    """Deflection w(3L/4) (m) per link: Σ_j Y_j(3L/4) q_j, (..., 3, r) → (..., 3).
    `probe_shapes` (3, r) broadcasts against `q`."""
    return np.sum(np.asarray(q) * np.asarray(probe_shapes), axis=-1)


def amplitude_spectrum(
    x: np.ndarray, dt: float, *, axis: int = 0, n_fft: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum of `x` sampled every `dt` s along `axis`.

    The mean along `axis` is removed, a periodic Hann window w_n = ½ − ½ cos(2πn/N)
    applied, and |X_k| scaled by 2/Σw (1/Σw at 0 Hz and Nyquist): a tone A sin(2πft + φ)
    on a whole number of periods (not at 0 Hz or near Nyquist) peaks at exactly A.
    `n_fft` ≥ N zero-pads. Returns (freqs in Hz (K,), amplitude with `axis` of length K,
    in the units of `x`).
    """
    x = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    n = x.shape[0]
    n_fft = n if n_fft is None else int(n_fft)
    if n < 2 or n_fft < n:
        raise ValueError(f"need N ≥ 2 samples and n_fft ≥ N, got N={n}, n_fft={n_fft}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / n)
    window = window.reshape((n,) + (1,) * (x.ndim - 1))
    spectrum = np.abs(np.fft.rfft((x - x.mean(axis=0)) * window, n=n_fft, axis=0))
    scale = np.full(spectrum.shape[0], 2.0)
    scale[0] = 1.0
    if n_fft % 2 == 0:
        scale[-1] = 1.0
    amplitude = spectrum * (scale / window.sum()).reshape((-1,) + (1,) * (x.ndim - 1))
    return np.fft.rfftfreq(n_fft, dt), np.moveaxis(amplitude, 0, axis)


def peak_amplitude(
    freqs: np.ndarray,
    amp: np.ndarray,
    f0: float | np.ndarray,
    band: float = SPECTRAL_BAND,
    *,
    axis: int = 0,
) -> np.ndarray | float:
    """Largest `amp` over the frequencies within `band`·f0 of `f0` (Hz), along `axis`.

    `f0` is a scalar or broadcasts against `amp` without `axis`. Raises ValueError when
    the band holds no frequency bin (the run is too short for `f0`).
    """
    amp = np.moveaxis(np.asarray(amp, dtype=float), axis, 0)
    f0 = np.asarray(f0, dtype=float)
    f = np.asarray(freqs, dtype=float)
    inside = np.abs(f.reshape((-1,) + (1,) * max(f0.ndim, amp.ndim - 1)) - f0) <= band * f0
    if not inside.any(axis=0).all():
        raise ValueError(
            f"no frequency bin within ±{band:.0%} of f0={f0.tolist()} Hz "
            f"(bins {f[0]} … {f[-1]} Hz, spacing {f[1] - f[0]} Hz): the run is too short"
        )
    peak = np.where(inside, amp, -np.inf).max(axis=0)
    return float(peak) if peak.ndim == 0 else peak


@dataclass(frozen=True)
class Reference:
    """What the relative metrics need from the uncontrolled run of the same scenario."""

    residual_peak_m: np.ndarray  # (3,) max |w(3L/4)| after the stop, m
    frequencies_hz: np.ndarray  # (3, 2) f_1, f_2 of each link, Hz
    mode_peaks: np.ndarray | None = None  # (3, k ≤ 2) spectral peaks of q̂_i1, q̂_i2; None without q̂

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


def reference_from_uncontrolled(
    t: np.ndarray,
    q: np.ndarray,
    q_hat: np.ndarray | None,
    *,
    probe_shapes: np.ndarray,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float],
) -> Reference:
    """`Reference` from the uncontrolled run: t (N,), q (N, 3, r), q̂ (N, 3, r_ctrl) or
    None, `frequencies_hz` (2,) or (3, 2) the f_1, f_2 searched (±10 %) in q̂'s spectra."""
    t, dt = _time_grid(t)
    q = np.asarray(q, dtype=float)
    if not np.isfinite(q).all():
        raise ValueError("the uncontrolled run has non-finite q")
    w = probe_deflection(q, probe_shapes)
    residual = t >= motion_end_s
    if not residual.any():
        raise ValueError(f"no sample at or after motion_end_s={motion_end_s!r} s")
    freqs = _frequencies(frequencies_hz)
    peaks = None
    if q_hat is not None:
        peaks = _mode_peaks(np.asarray(q_hat, dtype=float), dt, freqs)
    return Reference(
        residual_peak_m=np.abs(w[residual]).max(axis=0), frequencies_hz=freqs, mode_peaks=peaks
    )


def reference_from_trace(
    trace: Mapping[str, Any],
    *,
    probe_shapes: np.ndarray,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float],
) -> Reference:
    """`reference_from_uncontrolled` of a trace dict (flexjax.trace layout)."""
    return reference_from_uncontrolled(
        trace["t"],
        trace["q"],
        trace.get("q_hat"),
        probe_shapes=probe_shapes,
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
    probe_shapes: np.ndarray,
    motion_end_s: float,
    reference: Reference,
    frequencies_hz: np.ndarray | Sequence[float] | None = None,
    controlled_links: Iterable[int] = (0, 1, 2),
) -> dict[str, Any]:
    """Metrics of one run (module docstring): t (N,), q and q̇ (N, 3, r), v_act and
    w_patch (N, 3, m), q̂ (N, 3, r_ctrl) or None, omega (3, r) rad/s, probe_shapes (3, r).

    `frequencies_hz` defaults to the reference's, and must equal them if given.
    `controlled_links` are 0-based. Returns {"diverged", "diverged_at_s", every key of
    `metric_keys(controlled_links)`} with float values (None if diverged).
    """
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
    states = [q, q_dot, v_act]
    if q_hat is not None:
        q_hat = np.asarray(q_hat, dtype=float)
        if q_hat.ndim != 3 or q_hat.shape[:2] != (n, N_LINKS):
            raise ValueError(f"q_hat must have shape (N={n}, 3, r_ctrl), got {q_hat.shape}")
        states.append(q_hat)
    keys = metric_keys(controlled)
    diverged_at = find_divergence(t, w_patch, *states)
    if diverged_at is not None:
        return {"diverged": True, "diverged_at_s": diverged_at, **dict.fromkeys(keys)}

    motion = t < motion_end_s
    residual = ~motion
    if not motion.any() or not residual.any():
        raise ValueError(
            f"motion_end_s={motion_end_s!r} s leaves no motion or no residual sample "
            f"in t = [{t[0]}, {t[-1]}] s"
        )
    w = probe_deflection(q, probe_shapes)  # (N, 3)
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
    hold = np.diff(t)  # v_act row n holds over [t_n, t_{n+1}); the last row holds for no time
    v2 = np.einsum("n,nlm->lm", hold, v_act[:-1] ** 2)  # (3, m) ∫V² dt per patch
    duration = t[-1] - t[0]
    per_link["v_peak"] = np.abs(v_act).max(axis=(0, 2))
    per_link["v_rms"] = np.sqrt(v2.mean(axis=1) / duration)
    per_link["control_energy"] = v2.sum(axis=1)
    omega = np.asarray(omega, dtype=float)
    power = (omega**2 * q**2 + q_dot**2).sum(axis=-1)  # (N, 3)
    per_link["vib_energy"] = np.trapezoid(power, t, axis=0)

    out: dict[str, Any] = {"diverged": False, "diverged_at_s": None}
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
    for key in METRIC_KEYS:
        links = controlled if key in _REDUCTION_KEYS else range(N_LINKS)
        for i in links:
            value = per_link[key][i]
            out[link_key(key, i)] = None if value is None else float(value)
    bad = [k for k, v in out.items() if isinstance(v, float) and math.isnan(v)]
    if bad:
        raise ValueError(f"metrics {bad} are NaN; check the inputs and the reference")
    assert tuple(k for k in out if k not in ("diverged", "diverged_at_s")) == keys
    return out


def trace_metrics(
    trace: Mapping[str, Any],
    reference: Reference,
    motion_end_s: float,
    frequencies_hz: np.ndarray | Sequence[float] | None,
    controlled_links: Iterable[int],
    probe_shapes: np.ndarray,
    omega: np.ndarray,
) -> dict[str, Any]:
    """`rollout_metrics` of a trace dict (flexjax.trace layout; `q_hat` optional)."""
    return rollout_metrics(
        trace["t"],
        trace["q"],
        trace["q_dot"],
        trace["v_act"],
        trace["w_patch"],
        trace.get("q_hat"),
        omega=omega,
        probe_shapes=probe_shapes,
        motion_end_s=motion_end_s,
        reference=reference,
        frequencies_hz=frequencies_hz,
        controlled_links=controlled_links,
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
    probe_shapes: np.ndarray,
    motion_end_s: float | Sequence[float],
    reference: Reference | Sequence[Reference],
    frequencies_hz: np.ndarray | Sequence[float] | None = None,
    controlled_links: Iterable[int] = (0, 1, 2),
) -> list[dict[str, Any]]:
    """`rollout_metrics` of B runs: q, q̇, v_act, w_patch, q̂ carry a leading batch axis.

    Shared or per run (leading axis B): t ((N,) or (B, N)), omega and probe_shapes
    ((3, r) or (B, 3, r)), motion_end_s (float or B floats), reference (one or B).
    """
    q = np.asarray(q)
    b = q.shape[0]
    t, omega, probe_shapes = np.asarray(t), np.asarray(omega), np.asarray(probe_shapes)
    ends = np.broadcast_to(np.asarray(motion_end_s, dtype=float), (b,))
    refs = [reference] * b if isinstance(reference, Reference) else list(reference)
    if len(refs) != b:
        raise ValueError(f"got {len(refs)} references for a batch of {b}")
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
            probe_shapes=pick(probe_shapes, 2, k),
            motion_end_s=float(ends[k]),
            reference=refs[k],
            frequencies_hz=frequencies_hz,
            controlled_links=controlled,
        )
        for k in range(b)
    ]


def summarize(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean of each metric over the non-diverged runs, its spread as "KEY.std" (population
    std, numpy's default), "n_runs" and "n_diverged".

    A key with no numeric value among those runs gets None for both; a key with an `inf`
    value (an unsettled run) gets mean and std `inf`.
    """
    runs = list(runs)
    ok = [r for r in runs if not r.get("diverged", False)]
    keys: dict[str, None] = {}
    for r in runs:
        keys.update(dict.fromkeys(k for k in r if k not in ("diverged", "diverged_at_s")))
    out: dict[str, Any] = {"n_runs": len(runs), "n_diverged": len(runs) - len(ok)}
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
    return out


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
