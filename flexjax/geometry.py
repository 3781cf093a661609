"""3-PRR inverse kinematics (MODEL.md §1).

Functions here are pure JAX on one pose; batch them with `jax.vmap`. They never
return NaN: an unreachable pose is reported by `reach_margin` < 0, and
`flexjax.kinematics.check_reachable` turns that into an error naming the time and pose.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from flexjax.params import Geometry

__all__ = ["HOME_POSE", "platform_joints", "inverse_kinematics", "forward_link_ends"]

HOME_POSE = (0.0, 0.0, math.pi / 6)


def _layout(geometry: Geometry, dtype) -> tuple[Array, Array, Array]:
    origins = jnp.asarray(geometry.guide_origins, dtype=dtype)  # (3, 2)
    alpha = jnp.asarray(geometry.guide_angles, dtype=dtype)  # (3,)
    directions = jnp.stack([jnp.cos(alpha), jnp.sin(alpha)], axis=-1)  # (3, 2)
    angles = jnp.asarray([0.0, 2 * math.pi / 3, 4 * math.pi / 3], dtype=dtype)
    local = geometry.platform_radius * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
    return origins, directions, local


def platform_joints(pose: Array, geometry: Geometry) -> Array:
    """C_i = P + R(φ) c_i for pose (x, y, φ), shape (3, 2)."""
    pose = jnp.asarray(pose)
    _, _, local = _layout(geometry, pose.dtype)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    rotation = jnp.array([[c, -s], [s, c]])
    return pose[:2] + local @ rotation.T


def inverse_kinematics(pose: Array, geometry: Geometry) -> tuple[Array, Array, Array]:
    """Slider positions ρ (3,), link angles β (3,) and the reach margin (3,).

    ρ_i = b − √(b² − c) with b = (C_i − A_i)·u_i, c = |C_i − A_i|² − L² (the root nearer
    A_i). The margin is min(b² − c, ρ_i, stroke − ρ_i) scaled to metres: it is negative
    exactly when pose i has no real root or its slider leaves [0, stroke].
    """
    pose = jnp.asarray(pose)
    origins, directions, _ = _layout(geometry, pose.dtype)
    joints = platform_joints(pose, geometry)  # (3, 2)
    rel = joints - origins  # (3, 2)
    b = jnp.sum(rel * directions, axis=-1)
    c = jnp.sum(rel * rel, axis=-1) - geometry.link_length**2
    disc = b * b - c
    # Clamping keeps the value finite where the pose is unreachable (reported by the
    # margin); a double-where keeps the derivative finite there too.
    safe = jnp.where(disc > 0, disc, 1.0)
    root = jnp.where(disc > 0, jnp.sqrt(safe), 0.0)
    rho = b - root
    sliders = origins + rho[:, None] * directions
    link = joints - sliders
    beta = jnp.arctan2(link[:, 1], link[:, 0])
    margin = jnp.minimum(
        jnp.sign(disc) * jnp.sqrt(jnp.abs(disc)), jnp.minimum(rho, geometry.stroke - rho)
    )
    return rho, beta, margin


def forward_link_ends(rho: Array, beta: Array, geometry: Geometry) -> Array:
    """Free ends B_i + L (cos β_i, sin β_i) of the rigid links, shape (3, 2).

    Used to close the loop in tests: at a solved pose they coincide with C_i.
    """
    rho = jnp.asarray(rho)
    origins, directions, _ = _layout(geometry, rho.dtype)
    sliders = origins + rho[:, None] * directions
    return sliders + geometry.link_length * jnp.stack([jnp.cos(beta), jnp.sin(beta)], axis=-1)
