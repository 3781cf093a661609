"""Trace files: one simulation run as one `.npz` (MODEL.md §8), written atomically."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from flexjax.constants import ModelConstants
from flexjax.divergence import find_divergence
from flexjax.drive import SampledMotion
from flexjax.plant import patch_deflection, sensor_voltages
from flexjax.rollout import RolloutResult, TraceStep

__all__ = ["TRACE_ARRAYS", "build_trace", "save_trace", "load_trace"]

TRACE_ARRAYS = (
    "t", "pose", "rho", "rho_dd", "beta", "beta_d", "beta_dd",
    "q", "q_dot", "v_sensor", "v_act", "w_patch",
)  # fmt: skip


def build_trace(
    motion: SampledMotion,
    constants: ModelConstants,
    result: RolloutResult,
    meta: dict[str, Any],
    q_hat: np.ndarray | None = None,
) -> dict[str, Any]:
    """Arrays of MODEL.md §8 on the control grid t_n = n T_c, n = 0 … N_c (N = N_c + 1
    rows: the last is the end of the run, where `v_act` repeats its previous row).

    `result.recorded` must be the `TraceStep` of `record_trace`. Divergence (MODEL.md §7)
    is detected here and written into `meta` as `diverged` and `diverged_at_s`.
    """
    rec: TraceStep = result.recorded
    final = result.state
    to_np = lambda x: np.asarray(jax.device_get(x))  # noqa: E731

    def append(rows, last):
        return np.concatenate([to_np(rows), to_np(last)[None]], axis=0)

    samples = motion.samples
    trace = {
        "t": to_np(motion.t_samples),
        "pose": to_np(samples.pose),
        "rho": to_np(samples.rho),
        "rho_dd": to_np(samples.rho_dd),
        "beta": to_np(samples.beta),
        "beta_d": to_np(samples.beta_d),
        "beta_dd": to_np(samples.beta_dd),
        "q": append(rec.q, final.q),
        "q_dot": append(rec.q_dot, final.q_dot),
        "v_sensor": append(rec.v_sensor, sensor_voltages(constants, final.q)),
        "v_act": append(rec.v_act, rec.v_act[-1]),
        "w_patch": append(rec.w_patch, patch_deflection(constants, final.q)),
    }
    if q_hat is not None:
        trace["q_hat"] = np.asarray(q_hat)
    diverged_at = find_divergence(trace["t"], trace["w_patch"], trace["q"], trace["q_dot"])
    meta = dict(meta, diverged=diverged_at is not None, diverged_at_s=diverged_at)
    trace["meta"] = json.dumps(meta, sort_keys=True, default=str)
    return trace


def save_trace(path: str | os.PathLike, trace: dict[str, Any]) -> Path:
    """Write `trace` to `path` (.npz) atomically: a temporary file in the same folder,
    then a rename, so a reader never sees a partial file."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"trace path must end in .npz, got {str(path)!r}")
    missing = [k for k in (*TRACE_ARRAYS, "meta") if k not in trace]
    if missing:
        raise ValueError(f"trace lacks arrays {missing}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=".npz", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, **{k: np.asarray(v) for k, v in trace.items()})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_trace(path: str | os.PathLike) -> dict[str, Any]:
    """Arrays of a trace file, with `meta` parsed from JSON into a dict."""
    with np.load(path, allow_pickle=False) as data:
        trace = {k: data[k] for k in data.files}
    trace["meta"] = json.loads(str(trace["meta"]))
    return trace
