"""Joint motion of a trajectory: ρ, β and their time derivatives (MODEL.md §1–2).

Derivatives are exact: `jax.jvp` of the inverse kinematics composed with p(t), nested
once for the second derivative. Nothing here uses finite differences.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.geometry import inverse_kinematics
from flexjax.params import Geometry

__all__ = ["JointMotion", "joint_motion", "UnreachableError", "check_reachable"]


class UnreachableError(ValueError):
    """A trajectory leaves the workspace: no IK root, or a slider outside its stroke."""


@pytree_dataclass
class JointMotion:
    """Slider positions and link angles with two time derivatives, each (..., 3)."""

    pose: Array  # (..., 3) x_p, y_p, φ_p
    rho: Array
    rho_d: Array
    rho_dd: Array
    beta: Array
    beta_d: Array
    beta_dd: Array
    margin: Array  # (..., 3) reach margin; < 0 where unreachable


def _joint_motion_scalar(trajectory, geometry: Geometry, t: Array) -> JointMotion:
    def joints(time):
        rho, beta, _ = inverse_kinematics(trajectory.pose(time), geometry)
        return rho, beta

    def first(time):
        return jax.jvp(joints, (time,), (jnp.ones_like(time),))

    (rho, beta), (rho_d, beta_d) = first(t)
    _, (_, (rho_dd, beta_dd)) = jax.jvp(first, (t,), (jnp.ones_like(t),))
    pose = trajectory.pose(t)
    _, _, margin = inverse_kinematics(pose, geometry)
    return JointMotion(pose, rho, rho_d, rho_dd, beta, beta_d, beta_dd, margin)


@functools.partial(jax.jit, static_argnames="geometry")
def joint_motion(trajectory, geometry: Geometry, t: Array) -> JointMotion:
    """Joint motion at times `t` of any shape; fields get a trailing axis of 3."""
    flat = jax.vmap(lambda time: _joint_motion_scalar(trajectory, geometry, time))(t.reshape(-1))
    return jax.tree.map(lambda x: x.reshape(*t.shape, *x.shape[1:]), flat)


def check_reachable(times: Array, motion: JointMotion) -> None:
    """Raise `UnreachableError` naming the first time and pose that leave the workspace.

    Needs concrete arrays (call it outside `jit`).
    """
    margin = np.asarray(motion.margin)
    bad = np.any(~(margin >= 0), axis=-1)  # NaN counts as bad
    if not bad.any():
        return
    flat = np.flatnonzero(bad.reshape(-1))[0]
    index = np.unravel_index(flat, bad.shape)
    t = float(np.asarray(times)[index])
    pose = np.asarray(motion.pose)[index]
    rho = np.asarray(motion.rho)[index]
    raise UnreachableError(
        f"pose unreachable at t={t:.6g} s: x_p={pose[0]:.6g} m, y_p={pose[1]:.6g} m, "
        f"phi_p={pose[2]:.6g} rad (slider positions rho={np.array2string(rho, precision=5)} m, "
        f"reach margin {np.array2string(margin[index], precision=3)})"
    )
