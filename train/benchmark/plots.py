"""The benchmark's figures at each family's default knob: the metrics' bars, the paper
circle's time response and the modal estimates' spectra; written atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from flexjax.metrics import amplitude_spectrum, probe_deflection

from ..files import atomic_write
from .report import HIGHER_IS_BETTER, TABLE_KEYS

# --------------------------------------------------------------------------- output


def _save_figure(fig: Any, path: Path) -> None:
    """`fig` to `path` at 110 dpi, atomically; the format is the path's suffix."""
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format=path.suffix[1:]))


def _plots(out: Path, suite: Any, evaluation: Any, table: dict, shown: list[str]) -> list[Path]:

    paths = []
    keys = [k for k in TABLE_KEYS if k not in ("peak_residual_mm", "vib_energy")]
    names = list(table)
    fig = Figure(figsize=(13, 9))
    axes = fig.subplots(3, 3)
    for ax, key in zip(axes.flat, keys, strict=False):
        means = [table[n].get(key) for n in names]
        stds = [table[n].get(f"{key}.std") for n in names]
        x = np.arange(len(names))
        ax.bar(
            x,
            [np.nan if m is None else m for m in means],
            yerr=[0 if s is None or not np.isfinite(s) else s for s in stds],
            color=[f"C{i % 10}" for i in range(len(names))],
            capsize=2,
        )
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
        ax.set_title(key, fontsize=9)
        if key in HIGHER_IS_BETTER:
            # A controller that adds vibration can score −1000s of per cent (against a tiny
            # uncontrolled peak): keep the axis readable and print what falls outside it.
            ax.set_ylim(-100, 100)
            for xi, m in zip(x, means, strict=True):
                if m is not None and m < -100:
                    ax.annotate(f"{m:.0f}", (xi, -95), ha="center", fontsize=6, rotation=90)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle("Benchmark: mean ± std over the nominal scenario sets")
    fig.tight_layout()
    paths.append(out / "metrics.png")
    _save_figure(fig, paths[-1])

    circle = suite.set("paper_circle")
    t = np.arange(circle.n_samples) * suite.params.control_period
    stop = float(circle.motion_end_s[0])
    probe = np.asarray(suite.nominal.probe_shapes)
    fig = Figure(figsize=(10, 8))
    (ax_w, ax_z, ax_v) = fig.subplots(3, 1)
    zoom = (t >= stop - 0.01) & (t <= stop + 0.15)  # the residual vibration after the stop
    for i, name in enumerate(shown):
        rec = evaluation.records[name]["paper_circle"]
        w = 1e3 * probe_deflection(rec.q[0], probe)[:, 0]
        ax_w.plot(t, w, lw=0.7, color=f"C{i}", label=name)
        ax_z.plot(t[zoom], w[zoom], lw=0.9, color=f"C{i}", label=name)
        ax_v.plot(t[zoom], rec.v_act[0, zoom, 0, 0], lw=0.9, color=f"C{i}", label=name)
    for ax in (ax_w, ax_z):
        ax.axvline(stop, color="k", ls=":", lw=0.8)
        ax.set_ylabel("link 1 w(3L/4) (mm)")
    ax_v.set_ylabel("link 1 patch 1 (V)")
    ax_v.set_xlabel("t (s)")
    ax_w.legend(fontsize=8, ncol=4)
    ax_w.set_title("Paper circle: link 1 deflection (whole run), after the stop, and voltage")
    fig.tight_layout()
    paths.append(out / "time_response.png")
    _save_figure(fig, paths[-1])

    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for i, name in enumerate(shown):
        q_hat = suite.modal_estimate("paper_circle", evaluation.records[name]["paper_circle"])[0]
        for j, ax in enumerate(axes):
            if j >= q_hat.shape[-1]:
                break
            f, a = amplitude_spectrum(q_hat[:, 0, j], suite.params.control_period)
            ax.semilogy(f, a, lw=0.8, color=f"C{i}", label=name)
    omega = np.asarray(suite.nominal.omega)[0] / (2 * np.pi)
    for j, ax in enumerate(axes):
        ax.set_xlim(0.5 * omega[j], 1.5 * omega[j])
        ax.set_title(f"link 1, q̂_{j + 1} amplitude spectrum (f_{j + 1} = {omega[j]:.1f} Hz)")
        ax.set_xlabel("f (Hz)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "spectra.png")
    _save_figure(fig, paths[-1])
    return paths
