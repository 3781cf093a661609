"""The prescribed rigid motion as plant forcing over each plant step (MODEL.md §4).

Under KED the rigid-motion force −ρ̈ sin(α − β) g0_j − β̈ g1_j does not depend on the
elastic state, so its effect over each step — the exact response of each mode, from rest,
to the force over [t_n, t_n + h] — is integrated here once, by Gauss–Legendre quadrature,
outside the scan. The small centrifugal-softening term β̇² q does depend on the state; the
plant treats it explicitly from β̇² at mid-step, which is stored here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants
from flexjax.kinematics import JointMotion, check_reachable, joint_motion
from flexjax.params import Geometry
from flexjax.plant import impulse_response

__all__ = ["Drive", "Scenario", "make_scenario", "rigid_drive", "QUADRATURE_POINTS"]

QUADRATURE_POINTS = 3


@pytree_dataclass
class Drive:
    """Per plant step n: forcing increments of q and q̇ (per unit modal mass) and β̇²."""

    dq: Array  # (N, 3, r)
    dv: Array  # (N, 3, r)
    beta_d_sq: Array  # (N, 3) β̇² at mid-step
    since_stop: Array  # (N,) step start minus the end of the motion, s (< 0 while moving)

    @classmethod
    def at_rest(cls, n_steps: int, constants: ModelConstants) -> Drive:
        """No rigid motion for `n_steps` plant steps: a platform that has already stopped
        (every sample counts as residual)."""
        z = jnp.zeros((n_steps, *constants.omega.shape), constants.omega.dtype)
        since = jnp.arange(n_steps, dtype=constants.omega.dtype) * constants.dt
        return cls(dq=z, dv=z, beta_d_sq=jnp.zeros((n_steps, 3), z.dtype), since_stop=since)


@pytree_dataclass
class Scenario:
    """The joint motion of one trajectory, sampled for the plant.

    `nodes` holds the motion at the quadrature nodes of every plant step, (N, K, 3);
    `mid` at mid-step, (N, 3); `samples` at the control samples t_n = n T_c, n = 0 … N_c,
    (N_c + 1, 3) (the last one is the end of the run).
    """

    nodes: JointMotion
    mid: JointMotion
    samples: JointMotion
    t_samples: Array  # (N_c + 1,)
    since_stop: Array  # (N,) plant step start minus the trajectory's motion_time, s


def _gauss(dtype) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)
    return (x + 1) / 2, w / 2  # on [0, 1]


def make_scenario(
    trajectory,
    geometry: Geometry,
    dt: float,
    substeps: int,
    duration: float | None = None,
    check: bool = True,
    dtype=None,
) -> Scenario:
    """Sample `trajectory` for a plant of step `dt` and `substeps` steps per control period.

    The run lasts `duration` (default `trajectory.duration`), rounded to whole control
    periods. With `check` (the default; needs concrete inputs, i.e. outside `jit`) an
    unreachable pose raises `UnreachableError` naming its time and pose.
    """
    duration = trajectory.duration if duration is None else duration
    period = dt * substeps
    n_samples = int(round(duration / period))
    if n_samples < 1:
        raise ValueError(f"duration={duration!r} s is shorter than one control period {period!r} s")
    dtype = dtype or jnp.result_type(float)
    n_steps = n_samples * substeps
    step_start = jnp.arange(n_steps, dtype=dtype) * dt  # (N,)
    x01, _ = _gauss(dtype)
    node_times = step_start[:, None] + dt * jnp.asarray(x01, dtype)  # (N, K)
    mid_times = step_start + dt / 2
    t_samples = jnp.arange(n_samples + 1, dtype=dtype) * period
    # One call (one compilation) for all three time grids.
    all_times = jnp.concatenate([node_times.reshape(-1), mid_times, t_samples])
    motion = joint_motion(trajectory, geometry, all_times)
    n_nodes = node_times.size
    nodes = jax.tree.map(lambda x: x[:n_nodes].reshape(*node_times.shape, 3), motion)
    mid = jax.tree.map(lambda x: x[n_nodes : n_nodes + n_steps], motion)
    samples = jax.tree.map(lambda x: x[n_nodes + n_steps :], motion)
    if check:
        check_reachable(t_samples, samples)
        check_reachable(node_times, nodes)
    since_stop = step_start - trajectory.motion_time
    return Scenario(
        nodes=nodes, mid=mid, samples=samples, t_samples=t_samples, since_stop=since_stop
    )


@jax.jit
def rigid_drive(scenario: Scenario, constants: ModelConstants) -> Drive:
    """Forcing increments of `scenario` for the plant `constants` (pure JAX; vmap it over
    a batch of constants or scenarios)."""
    dt = constants.dt
    dtype = constants.omega.dtype
    x01, w01 = _gauss(dtype)
    nodes = scenario.nodes
    alpha = constants.guide_angle  # (3,)
    # Generalised force per unit modal mass, at each node: (N, K, 3, r).
    slider_term = nodes.rho_dd * jnp.sin(alpha - nodes.beta)  # (N, K, 3)
    force = (
        -(slider_term[..., None] * constants.g0 + nodes.beta_dd[..., None] * constants.g1)
        / constants.modal_mass
    )
    # ∫₀ʰ Φ(h − s) [0, f(s)] ds by quadrature: weights h w_k φ(h − s_k), (K, 3, r).
    lag = dt * (1 - jnp.asarray(x01, dtype))
    response_q, response_v = impulse_response(constants.omega, constants.zeta, lag[:, None, None])
    weight = dt * jnp.asarray(w01, dtype)[:, None, None]
    dq = jnp.einsum("nklr,klr->nlr", force, weight * response_q)
    dv = jnp.einsum("nklr,klr->nlr", force, weight * response_v)
    return Drive(
        dq=dq, dv=dv, beta_d_sq=scenario.mid.beta_d**2, since_stop=scenario.since_stop.astype(dtype)
    )
