"""Divergence (MODEL.md §7): the one definition of when a rollout has diverged.

A sample has diverged when its state is non-finite ("non-finite state", code 1) or,
its state finite, when a patch-centre deflection |w| exceeds `DIVERGENCE_DEFLECTION_M`
= 5 mm ("patch deflection above 5 mm", code 2); a run has diverged at its first such
sample. A whole run is also diverged when it is a saturated limit cycle ("saturated
limit cycle"): some patch holds |V_a| ≥ V_sat (1 − `SATURATION_TOLERANCE`) on more than
`LIMIT_CYCLE_FRACTION` = 10 % of the residual samples (any one patch suffices: a single
actuator pinned at the rail is the symptom; the time is that of the sample at which its
count first exceeds 10 % of the residual samples). V_sat is the amplifier limit: a
candidate clipped to a lower comparison limit is not a limit cycle when it sits there.

`DIVERGENCE_REASONS` are the reasons' texts, the same wherever a divergence is reported
(metrics' `diverged_reason`, the environments' `termination_reason`); code k > 0 is
`DIVERGENCE_REASONS[k − 1]` (`DIVERGENCE_CODES`: the sample codes; a limit cycle is a
property of a whole run and has no sample code).

Two readers of the one rule:

- `sample_divergence` (JAX, one sample): the environments' step. The state checked for
  finiteness is what the caller passes (q, q̇); a non-finite w reads as |w| = inf.
- `find_divergence` / `divergence` (NumPy, the samples of a record, sample axis first):
  metrics and traces. The record's w, its states and (in `divergence`) its voltages are
  all checked for finiteness; a non-finite value among them is a non-finite state.
"""

from __future__ import annotations

import functools
import operator

import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "DEFLECTION",
    "DIVERGENCE_CODES",
    "DIVERGENCE_DEFLECTION_M",
    "DIVERGENCE_REASONS",
    "LIMIT_CYCLE",
    "LIMIT_CYCLE_FRACTION",
    "NON_FINITE",
    "SATURATION_TOLERANCE",
    "STATUS_KEYS",
    "divergence",
    "find_divergence",
    "find_limit_cycle",
    "sample_divergence",
]

# 5 mm at a patch centre: ~35× the largest uncontrolled patch deflection of the paper
# circle (0.14 mm), far outside the linear small-deflection model (MODEL.md §7).
DIVERGENCE_DEFLECTION_M = 5e-3
LIMIT_CYCLE_FRACTION = 0.10  # of the residual samples, at the rail on one patch
SATURATION_TOLERANCE = 1e-12  # |V_a| ≥ V_sat (1 − tolerance) counts as at the rail

NON_FINITE = "non-finite state"
DEFLECTION = f"patch deflection above {DIVERGENCE_DEFLECTION_M * 1e3:g} mm"
LIMIT_CYCLE = "saturated limit cycle"
DIVERGENCE_REASONS = (NON_FINITE, DEFLECTION, LIMIT_CYCLE)
DIVERGENCE_CODES = {0: "", 1: NON_FINITE, 2: DEFLECTION}  # of `sample_divergence`

# The keys of a run's divergence status in a metrics dict (`flexjax.metrics`).
STATUS_KEYS = ("diverged", "diverged_at_s", "diverged_reason")


def sample_divergence(w_patch: Array, *states: Array) -> tuple[Array, Array]:
    """The divergence of one sample (module docstring), in JAX.

    Args:
        w_patch: the patch-centre deflections (m), any shape ((L, m) in an env).
        states: the arrays of the sample's state (q, q̇), any shapes.

    Returns (w_max, code): the largest |w| (m; inf where w is non-finite) and the int32
    code of `DIVERGENCE_CODES` (1 where a state is non-finite, else 2 where w_max >
    `DIVERGENCE_DEFLECTION_M`, else 0).
    """
    finite = functools.reduce(operator.and_, [jnp.all(jnp.isfinite(s)) for s in states])
    w_max = jnp.max(jnp.abs(jnp.where(jnp.isfinite(w_patch), w_patch, jnp.inf)))
    code = jnp.where(~finite, 1, jnp.where(w_max > DIVERGENCE_DEFLECTION_M, 2, 0))
    return w_max, code.astype(jnp.int32)


def find_divergence(t: np.ndarray, w_patch: np.ndarray, *states: np.ndarray) -> float | None:
    """Time of the first sample whose w or state is non-finite or whose patch deflection
    exceeds `DIVERGENCE_DEFLECTION_M`, or None. Arrays have the sample axis first."""
    found = _first_diverged(t, w_patch, states)
    return None if found is None else found[0]


def _first_diverged(t: np.ndarray, w_patch: np.ndarray, states) -> tuple[float, str] | None:
    """(time, reason) of the first diverged sample of a record, or None."""
    w = np.asarray(w_patch)
    n = w.shape[0]
    finite = np.isfinite(w.reshape(n, -1)).all(axis=1)
    for s in states:
        finite &= np.isfinite(np.asarray(s).reshape(n, -1)).all(axis=1)
    large = np.abs(np.nan_to_num(w, nan=0.0)).reshape(n, -1).max(axis=1) > DIVERGENCE_DEFLECTION_M
    hits = np.flatnonzero(~finite | large)
    if not hits.size:
        return None
    first = hits[0]
    reason = NON_FINITE if not finite[first] else DEFLECTION
    return float(np.asarray(t)[first]), reason


def find_limit_cycle(
    t: np.ndarray, v_act: np.ndarray, v_saturation: float, motion_end_s: float
) -> float | None:
    """Time at which the run becomes a saturated limit cycle, or None: the residual
    sample (t ≥ `motion_end_s`) at which the count of residual samples with |V_a| ≥
    V_sat (1 − `SATURATION_TOLERANCE`) on one patch first exceeds `LIMIT_CYCLE_FRACTION`
    of the residual samples (the earliest over the patches). `v_act` (N, 3, m) or any
    (N, ...) array, `v_saturation` the amplifier limit (V)."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(v_act, dtype=float)
    if not (np.isfinite(v_saturation) and v_saturation > 0):
        raise ValueError(f"v_saturation must be finite and > 0, got {v_saturation!r}")
    residual = t >= motion_end_s
    n_residual = int(residual.sum())
    if not n_residual:
        return None
    with np.errstate(invalid="ignore"):
        pinned = np.abs(v[residual].reshape(n_residual, -1)) >= v_saturation * (
            1 - SATURATION_TOLERANCE
        )
    count = np.cumsum(pinned, axis=0)  # (n_residual, patches)
    over = count > LIMIT_CYCLE_FRACTION * n_residual
    if not over.any():
        return None
    first = int(np.flatnonzero(over.any(axis=1))[0])
    return float(t[residual][first])


def divergence(
    t: np.ndarray,
    w_patch: np.ndarray,
    *states: np.ndarray,
    v_act: np.ndarray | None = None,
    v_saturation: float | None = None,
    motion_end_s: float | None = None,
) -> tuple[float, str] | None:
    """(time, reason) of a diverged run, or None (module docstring): the first
    non-finite or over-5-mm sample (`find_divergence`), and, with `v_act`,
    `v_saturation` and `motion_end_s`, a saturated limit cycle (`find_limit_cycle`); the
    earlier of the two (the first on a tie). `states` (and `v_act`) are checked for
    non-finite values. The reason is one of `DIVERGENCE_REASONS`."""
    if v_act is not None:
        states = (*states, v_act)
    found = _first_diverged(t, w_patch, states)
    if v_saturation is not None:
        if v_act is None or motion_end_s is None:
            raise ValueError("the limit-cycle check needs v_act and motion_end_s")
        at = find_limit_cycle(t, v_act, v_saturation, motion_end_s)
        if at is not None and (found is None or at < found[0]):
            found = (at, LIMIT_CYCLE)
    return found
