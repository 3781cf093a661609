"""Amplitude spectra of sampled signals (NumPy): what the metrics' mode reductions read
(MODEL.md §7, `flexjax.metrics`).

A periodic Hann window on the mean-removed signal, amplitude-corrected so that a tone of
amplitude A on a whole number of periods peaks at exactly A (`amplitude_spectrum`); the
peak of a mode is the largest amplitude within ±`SPECTRAL_BAND` (10 %) of its frequency
(`peak_amplitude`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SPECTRAL_BAND", "amplitude_spectrum", "peak_amplitude"]

SPECTRAL_BAND = 0.10  # relative half-width of the band searched around f_j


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
