"""The prescribed rigid motion as plant forcing (MODEL.md §4, §6 "Feedforward and preview").

Under KED the rigid-motion force per unit modal mass,

    f_j(t) = (−ρ̈ sin(α − β) g0_j − β̈ g1_j) / m_j,

does not depend on the elastic state, so its effect over each plant step — the exact
response of each mode, from rest, to f over [t_n, t_n + h] — is integrated once, by
Gauss–Legendre quadrature, outside the scan. This module is the one place where that
happens:

- `sample_motion`: a trajectory's joint motion at the quadrature nodes of every plant
  step, at mid-step and at the control samples;
- `node_forcing`: the plant-free ingredients at the nodes (ρ̈ sin(α − β), β̈) and β̇²;
- `drive_of`: those ingredients integrated for one plant (`rigid_drive` does both);
- `quasi_static`: the static response f_j / ω_j² that feedback cannot reach;
- `commanded` and `preview`: the commanded accelerations a controller may read ahead.

The small centrifugal-softening term β̇² q does depend on the state; the plant treats it
explicitly from β̇² at mid-step, which is carried here.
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

__all__ = [
    "QUADRATURE_POINTS",
    "Commanded",
    "Drive",
    "ForcingWeights",
    "NodeForcing",
    "SampledMotion",
    "commanded",
    "drive_of",
    "forcing_weights",
    "node_forcing",
    "preview",
    "quasi_static",
    "rigid_drive",
    "rigid_force",
    "sample_motion",
]

QUADRATURE_POINTS = 3  # K: Gauss–Legendre nodes per plant step (MODEL.md §4: 3.3e−5 error)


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
class SampledMotion:
    """The joint motion of one trajectory on the plant's time grids.

    `nodes` at the quadrature nodes of every plant step, (N, K, 3); `mid` at mid-step,
    (N, 3); `samples` at the control samples t_n = n T_c, n = 0 … N_c, (N_c + 1, 3) (the
    last one is the end of the run).
    """

    nodes: JointMotion
    mid: JointMotion
    samples: JointMotion
    t_samples: Array  # (N_c + 1,)
    since_stop: Array  # (N,) plant step start minus the trajectory's motion_time, s
    since_stop_samples: Array  # (N_c + 1,) control sample minus motion_time, s


@pytree_dataclass
class NodeForcing:
    """The plant-free ingredients of the rigid forcing of every plant step."""

    slider: Array  # (N, K, 3) ρ̈ sin(α − β) at the quadrature nodes, m/s²
    beta_dd: Array  # (N, K, 3) β̈ at the nodes, rad/s²
    beta_d_sq: Array  # (N, 3) β̇² at mid-step, rad²/s²
    since_stop: Array  # (N,)


@pytree_dataclass
class ForcingWeights:
    """Quadrature weights h w_k φ(h − s_k) of the response over one plant step to the
    force at node k: the q and q̇ rows of the transition's impulse column."""

    q: Array  # (K, 3, r)
    v: Array  # (K, 3, r)


@pytree_dataclass
class Commanded:
    """The commanded joint accelerations at the control samples (what a controller with
    preview may read, MODEL.md §6)."""

    rho_dd: Array  # (N_c + 1, 3) slider accelerations, m/s²
    beta_d: Array  # (N_c + 1, 3) link angular rates, rad/s
    beta_dd: Array  # (N_c + 1, 3) link angular accelerations, rad/s²


def _gauss() -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1] (float64)."""
    x, w = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)
    return (x + 1) / 2, w / 2


def sample_motion(
    trajectory,
    geometry: Geometry,
    dt: float,
    substeps: int,
    duration: float | None = None,
    check: bool = True,
    dtype=None,
) -> SampledMotion:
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
    x01, _ = _gauss()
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
    stop = trajectory.motion_time
    return SampledMotion(
        nodes=nodes,
        mid=mid,
        samples=samples,
        t_samples=t_samples,
        since_stop=step_start - stop,
        since_stop_samples=t_samples - stop,
    )


def node_forcing(motion: SampledMotion, guide_angle: Array) -> NodeForcing:
    """The plant-free forcing ingredients of `motion` (guide angles α (3,))."""
    nodes = motion.nodes
    return NodeForcing(
        slider=nodes.rho_dd * jnp.sin(guide_angle - nodes.beta),
        beta_dd=nodes.beta_dd,
        beta_d_sq=motion.mid.beta_d**2,
        since_stop=motion.since_stop,
    )


def rigid_force(constants: ModelConstants, slider: Array, beta_dd: Array) -> Array:
    """f_j = (−ρ̈ sin(α − β) g0_j − β̈ g1_j) / m_j, (..., 3, r), from `slider` =
    ρ̈ sin(α − β) and β̈ (..., 3)."""
    g0 = constants.g0 / constants.modal_mass
    g1 = constants.g1 / constants.modal_mass
    return -(slider[..., None] * g0 + beta_dd[..., None] * g1)


def forcing_weights(constants: ModelConstants) -> ForcingWeights:
    """The quadrature weights of the rigid forcing over one plant step of `constants`."""
    dtype = constants.omega.dtype
    x01, w01 = _gauss()
    lag = constants.dt * (1 - jnp.asarray(x01, dtype))
    response_q, response_v = impulse_response(constants.omega, constants.zeta, lag[:, None, None])
    weight = constants.dt * jnp.asarray(w01, dtype)[:, None, None]
    return ForcingWeights(q=weight * response_q, v=weight * response_v)


def drive_of(
    forcing: NodeForcing, constants: ModelConstants, weights: ForcingWeights | None = None
) -> Drive:
    """The increments of `forcing` (any leading axes over the plant steps) for the plant
    `constants`: dq = Σ_k weights.q[k] f(node k), dv likewise. `weights` defaults to
    `forcing_weights(constants)` (pass them when they are precomputed)."""
    weights = forcing_weights(constants) if weights is None else weights
    force = rigid_force(constants, forcing.slider, forcing.beta_dd)  # (..., K, 3, r)
    dq = jnp.sum(force * weights.q, axis=-3)
    dv = jnp.sum(force * weights.v, axis=-3)
    return Drive(dq=dq, dv=dv, beta_d_sq=forcing.beta_d_sq, since_stop=forcing.since_stop)


@jax.jit
def rigid_drive(motion: SampledMotion, constants: ModelConstants) -> Drive:
    """Forcing increments of `motion` for the plant `constants` (pure JAX; vmap it over
    a batch of constants or motions)."""
    forcing = node_forcing(motion, constants.guide_angle)
    drive = drive_of(forcing, constants)
    return drive.replace(since_stop=drive.since_stop.astype(constants.omega.dtype))


def quasi_static(constants: ModelConstants, motion: JointMotion) -> Array:
    """q_qs = f / ω², (..., 3, r): the static deflection of every mode under the rigid
    forcing of `motion` (any leading axes, e.g. the control samples). w_qs(L) =
    Σ_j Y_j(L) q_qs,j is the part of the deflection that feedback cannot reach and
    feedforward can (MODEL.md §7 `qs_share`)."""
    slider = motion.rho_dd * jnp.sin(constants.guide_angle - motion.beta)
    return rigid_force(constants, slider, motion.beta_dd) / constants.omega**2


def commanded(motion: SampledMotion) -> Commanded:
    """The commanded accelerations of `motion` at its control samples."""
    s = motion.samples
    return Commanded(rho_dd=s.rho_dd, beta_d=s.beta_d, beta_dd=s.beta_dd)


def preview(plan: Commanded, index: Array, horizon: int) -> Commanded:
    """Samples `index` … `index + horizon` of `plan`, (horizon + 1, 3) each; samples past
    the end of the run repeat its last (the platform has stopped)."""
    last = plan.rho_dd.shape[0] - 1
    rows = jnp.minimum(index + jnp.arange(horizon + 1), last)
    return jax.tree.map(lambda x: x[rows], plan)
