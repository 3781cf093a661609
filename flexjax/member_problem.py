"""One member's period maps: the exact affine state map and quadratic cost of every control
period of the kernel (MODEL.md §7), what the bound's QP (`flexjax.bound`) and the
finite-horizon LQ problem (`flexjax.control.horizon`) are built from; `period_maps` at
rest is also the discrete model of `flexjax.control.lqg`.

For one member — its plant `constants`, its `drive` (the rigid forcing per plant step)
and its initial state x_0 = (q₀, q̇₀) — one control period p of `control_step`
(constant voltages V_p (m,) held over the period, the member's forcing of that period,
the vibration-only weights) maps the sample state x_p = (q, q̇) (2r,) of link l and V_p
to x_{p+1} and to the period's cost C_p. It is run with the other two links at rest and
unforced (their cost is then exactly 0), so the cost splits per link. The map is affine
and C_p is quadratic in (x_p, V_p), so their forward-mode derivatives (`jax.jacfwd`; the
Hessian forward over forward) at the uncontrolled trajectory x^f_p (a scan of the same
map with V = 0 from x_0) are exact: in the deviation δx_p = x_p − x^f_p,

    x_{p+1} = x^f_{p+1} + Ā_p δx_p + B̄_p V_p,
    C_p = C^f_p + [gx_p; gv_p]ᵀ [δx_p; V_p]
          + ½ [δx_p; V_p]ᵀ [[Hxx, Hxv], [Hvx, Hvv]]_p [δx_p; V_p].

(Ā_p is the product of the period's k plant-step transitions. The trajectory enters only
through β̇² in Ā_p, the explicit centrifugal term of `plant_step`, and through the phase
weights of the cost, the stop time and the settling ramp; g and C^f carry the rigid
forcing and x_0.)

`MemberProblem` holds these maps in float64 NumPy with the two counts every user of them
shares: `n_values` = n = 3 m N_c voltage values (ΣV² = n v_rms², the budget of
`flexjax.bound`) and `loss_vib_none` = Σ_{p,l} C^f_p, loss_vib of no control. The maps
are computed in the dtype of `constants` (float32 members are exact to float32 only).

This module sits below `flexjax.control` (whose horizon and LQG laws build on it), so it
drives `control_step` with its own held-voltage controller rather than importing
`flexjax.control.open_loop.constant_voltage`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.loop import LoopState, Measurement, control_step
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import Plant, PlantState

__all__ = ["MemberProblem", "member_problem", "period_maps"]

N_LINKS = 3


def _held(params: Array, state: None, measurement: Measurement) -> tuple[Array, None]:
    """The period's voltages `params` (3, m), whatever is measured (a `Controller`)."""
    return jnp.broadcast_to(params, measurement.v_sensor.shape).astype(
        measurement.v_sensor.dtype
    ), state


@functools.partial(jax.jit, static_argnames=("weights",))
def period_maps(
    constants: ModelConstants, drive: Drive, q0: Array, v0: Array, weights: ObjectiveWeights
) -> tuple[Array, Array, Array, Array]:
    """Per link and period, the exact affine state map and quadratic cost of one control
    period of `control_step` about the uncontrolled trajectory (module docstring), from
    the state (q0, v0) (3, r) each, under the objective `weights` (pass
    `vibration_only()` weights for loss_vib).

    Returns arrays with leading axes (N_c, 3): jac (2r, 2r + m), cost (), grad (2r + m),
    hess (2r + m, 2r + m)."""
    plant = Plant.of(constants)
    dtype = constants.omega.dtype
    r = constants.omega.shape[-1]
    m = constants.actuator_matrix.shape[-2]
    k = constants.substeps
    n_samples = drive.dq.shape[0] // k
    forcing = jax.tree.map(lambda x: x.reshape(n_samples, k, *x.shape[1:]), drive)
    t0 = jnp.zeros((), dtype)

    def period(link: int, z: Array, f: Drive) -> tuple[Array, Array]:
        mask = (jnp.arange(N_LINKS) == link).astype(dtype)  # (3,)
        x, volts = z[: 2 * r], z[2 * r :]
        state = PlantState(q=mask[:, None] * x[:r], q_dot=mask[:, None] * x[r:])
        f = f.replace(dq=f.dq * mask[None, :, None], dv=f.dv * mask[None, :, None])
        loop = LoopState(plant=state, controller=None)
        params = mask[:, None] * volts  # (3, m)
        nxt, sample = control_step(plant, _held, params, loop, f, t0, None, weights)
        return jnp.concatenate([nxt.plant.q[link], nxt.plant.q_dot[link]]), sample.cost

    zeros_v = jnp.zeros((m,), dtype)
    out = []
    for link in range(N_LINKS):

        def free(x, f, link=link):
            x_next, _ = period(link, jnp.concatenate([x, zeros_v]), f)
            return x_next, x

        x0 = jnp.concatenate([q0[link], v0[link]])
        _, xs = jax.lax.scan(free, x0, forcing)  # (N_c, 2r) the uncontrolled sample states

        def linearise(x, f, link=link):
            z = jnp.concatenate([x, zeros_v])
            jac = jax.jacfwd(lambda z: period(link, z, f)[0])(z)
            cost_of = lambda z: period(link, z, f)[1]  # noqa: E731
            cost, grad = jax.value_and_grad(cost_of)(z)
            # Forward over forward: with jaxlib 0.10.2 on CPU, `jax.hessian` (forward over
            # reverse) of this function, vmapped over ≥ 32 periods and jitted, returns
            # wrong (zero) rows in float32. `flexjax.bound.quadratic(check=True)` guards
            # against any such miscompilation by a replay through the rollout.
            return jac, cost, grad, jax.jacfwd(jax.jacfwd(cost_of))(z)

        out.append(jax.vmap(linearise)(xs, forcing))
    return tuple(jnp.stack(parts, axis=1) for parts in zip(*out, strict=True))


@dataclasses.dataclass(frozen=True, eq=False)
class MemberProblem:
    """One member's period maps (module docstring), NumPy float64.

    Leading axes (N_c, 3) (period, link); s = 2r (r = r_sim), m patches."""

    a: np.ndarray  # (N_c, 3, s, s) Ā_p
    b: np.ndarray  # (N_c, 3, s, m) B̄_p
    cost: np.ndarray  # (N_c, 3) C^f_p, the uncontrolled period costs
    grad: np.ndarray  # (N_c, 3, s + m) (gx_p, gv_p)
    hess: np.ndarray  # (N_c, 3, s + m, s + m) symmetric

    @property
    def n_samples(self) -> int:
        """N_c."""
        return self.a.shape[0]

    @property
    def n_patches(self) -> int:
        """m."""
        return self.b.shape[-1]

    @property
    def n_values(self) -> int:
        """n = 3 m N_c: the number of voltage values; ΣV² = n v_rms²."""
        return N_LINKS * self.n_patches * self.n_samples

    @property
    def loss_vib_none(self) -> float:
        """loss_vib of no control: Σ_{p,l} C^f_p."""
        return float(self.cost.sum())


def member_problem(
    constants: ModelConstants,
    drive: Drive,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
) -> MemberProblem:
    """The member's period maps: `period_maps` along `drive` from `initial_state` with
    `weights.vibration_only()`, in float64 with the Hessians symmetrised.

    Args:
        constants: the member's plant (one plant: no batch axis).
        drive: its rigid forcing, leaves (N, ...) with N = N_c · substeps plant steps.
        initial_state: q₀, q̇₀ (3, r) (None: at rest).
        weights: the objective; its effort and saturation weights are ignored.
    """
    if constants.omega.ndim != 2:
        raise ValueError(
            f"constants must be one plant (omega (3, r)), got omega {constants.omega.shape}"
        )
    k = constants.substeps
    if drive.dq.ndim != 3 or drive.dq.shape[0] % k:
        raise ValueError(
            f"drive must be one member's, (N, 3, r) with N a multiple of {k}, got {drive.dq.shape}"
        )
    state = PlantState.zeros(constants) if initial_state is None else initial_state
    jac, cost, grad, hess = period_maps(
        constants, drive, jnp.asarray(state.q), jnp.asarray(state.q_dot), weights.vibration_only()
    )
    s = 2 * constants.r_sim
    jac, grad, hess = (np.asarray(x, np.float64) for x in (jac, grad, hess))
    hess = 0.5 * (hess + np.swapaxes(hess, -1, -2))
    return MemberProblem(
        a=np.ascontiguousarray(jac[..., :s]), b=np.ascontiguousarray(jac[..., s:]),
        cost=np.asarray(cost, np.float64), grad=grad, hess=hess,
    )  # fmt: skip
