"""Exact LQR gains of independent modal space control (MODEL.md §6).

For ẍ + ω² x = u and the cost ∫ (ω² x² + ẋ² + λ u²) dt, the Riccati solution gives
u = −g_q x − g_v ẋ with g_q = ω (√(ω² + 1/λ) − ω) and g_v = √(2 g_q + 1/λ). The paper's
(13) prints k_p = g_q/ω (its scaled state ω x) and k_d = g_v.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["lqr_gains"]


def lqr_gains(omega: Array, weighting: float | Array) -> tuple[Array, Array]:
    """(g_q, g_v) per mode for natural frequencies `omega` (rad/s) and control weighting λ."""
    weighting = jnp.asarray(weighting)
    if not isinstance(weighting, jax.core.Tracer) and not bool(
        jnp.all(jnp.isfinite(weighting) & (weighting > 0))
    ):
        raise ValueError(f"weighting λ must be finite and > 0, got {weighting!r}")
    g_q = omega * (jnp.sqrt(omega**2 + 1 / weighting) - omega)
    g_v = jnp.sqrt(2 * g_q + 1 / weighting)
    return g_q, g_v
