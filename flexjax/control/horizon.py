"""The finite-horizon LQ problem of one member, solved by a backward Riccati recursion
(MODEL.md §7, "Privileged variants": LQG with full preview, and the replay of the
nominal bound).

The problem
-----------
For one member — its plant `constants`, its `drive` and its initial state x_0 = (q₀, q̇₀)
— and an effort weight e > 0, the unconstrained bound of `flexjax.bound` is

    min over V of  Σ_p C_p(x_p, V_p) + e Σ_p |V_p|²,   x_{p+1} = F_p(x_p, V_p),

per link l (the links are decoupled), with x_p (2r,) the link's sample state (q, q̇) of
all r = r_sim simulated modes, V_p (m,) the voltages held over control period p < N_c,
F_p one period of the kernel's `control_step` and C_p its vibration cost (the objective
with `vibration_only()` weights, summed on the plant grid). The member's period maps
(`flexjax.member_problem`) give, about the uncontrolled sample states x^f_p (the same map
scanned with V = 0 from x_0), the exact affine map and the exact quadratic cost of every
period (exact: the map is affine, the cost quadratic; the trajectory enters through β̇²
in Ā_p and through the phase weights of the cost, the settling ramp included). In the
deviation δx_p = x_p − x^f_p,

    δx_{p+1} = Ā_p δx_p + B̄_p V_p,                      δx_0 = 0,
    C_p = C^f_p + gx_pᵀ δx_p + gv_pᵀ V_p
          + ½ δx_pᵀ Hxx_p δx_p + δx_pᵀ Hxv_p V_p + ½ V_pᵀ Hvv_p V_p.

This is the bound's QP written as a control problem: its optimum is
`MemberQP.unconstrained(e)` (tests/flexjax/test_horizon.py checks it to round-off).

Backward recursion (Riccati with the linear terms)
--------------------------------------------------
The cost-to-go from period p is ½ δxᵀ S_p δx + s_pᵀ δx + c_p, with S_{N_c} = 0,
s_{N_c} = 0, c_{N_c} = 0. With

    Qxx = Hxx_p + Ā_pᵀ S_{p+1} Ā_p,        qx = gx_p + Ā_pᵀ s_{p+1},
    Qxv = Hxv_p + Ā_pᵀ S_{p+1} B̄_p,        qv = gv_p + B̄_pᵀ s_{p+1},
    Qvv = Hvv_p + 2e I + B̄_pᵀ S_{p+1} B̄_p  (> 0),

the minimising voltage is V_p = −K_p δx_p − k_p with

    K_p = Qvv⁻¹ Qxvᵀ   (m, 2r),        k_p = Qvv⁻¹ qv   (m,),

and S_p = Qxx − Qxv K_p, s_p = qx − Qxv k_p, c_p = c_{p+1} + C^f_p − ½ qvᵀ k_p. The optimum
of the whole problem (δx_0 = 0) is J* = c_0 per link. NumPy float64, vectorised over the
three links (O(N_c (2r)³)).

In the residual phase with a constant phase weight (`settling = 0`) the maps are
stationary (β̇ = 0, the platform at rest), and K_p far from the end of the run tends to
the stationary `flexjax.control.lqg.lq_gain` (S_lqg = ½ S_p: lqg writes the stage cost
without the ½).

Forward pass. `optimal_voltages`: δx_0 = 0, V_p = −K_p δx_p − k_p, δx_{p+1} = Ā_p δx_p +
B̄_p V_p: the open-loop optimum (N_c, 3, m). It may exceed V_sat: this is the
unconstrained optimum (the box is `flexjax.bound`'s business).

LQG with full preview (`horizon_lqg`, privileged)
-------------------------------------------------
The same gains in closed loop, with a state estimator on the sensor voltages
y_p = C x_p + noise (C = [diag(λ_s g_s) A_s, 0], `flexjax.control.lqg.lqg_model` with all
r_sim modes). The estimator carries the prior δx̂_{p|p−1} (δx̂_{0|−1} = 0: x_0 is known)
and, at sample p,

    δx̂ ← δx̂ + L (y_p − y^f_p − C δx̂),        y^f_p = C x^f_p,
    V_p = −K_p δx̂ − k_p,
    δx̂ ← Ā_p δx̂ + B̄_p clip(V_p, ±V_sat)                (the exact time-varying map).

L is the *stationary* Kalman gain of the model at rest (`lqg.kalman_gain` on
`lqg.lqg_model`; process noise a white modal force σ_f per unit modal mass, sensor noise
σ). The time-varying maps differ from the one at rest only by the centrifugal β̇² term
(~1e−5 of ω_1²), so a time-varying Kalman gain would differ by as little; the estimate
error obeys e_{p+1} = Ā_p (I − L C) e_p + noise, stable. It reads the whole plan (the
full preview, beyond any declared P) and the initial state: privileged (MODEL.md §7).
On its own plant, noise-free, the innovations vanish and it applies exactly the open-loop
optimum (tests check this to round-off); designed on the nominal plant and run on a
perturbed one, the innovations correct the estimate.

Replay of the nominal bound (`replay`, privileged)
--------------------------------------------------
The voltages `optimal_voltages` of the *nominal* plant (the design `constants`, the
member's trajectory and q₀, its drive on the nominal plant) applied open loop, plus
modal feedback (`flexjax.control.modal_feedback`, e.g. EMC) on top; they add before the
amplifier clips the sum, as `flexjax.control.feedforward.with_feedback`. On a perturbed
member the plan is still the nominal one: the design never sees the perturbation, only
the feedback reacts to it.

Precision. The maps are computed in the dtype of `constants` (float32 members are exact
to float32 only, as in `flexjax.bound`); the recursion runs in float64 NumPy. On the paper
circle (N_c = 1301 at 1 ms) `period_maps` takes about 0.5 s once compiled, the recursion
about 0.1 s per effort, the forward pass about 0.01 s.

Efforts. `HorizonProblem.effort(μ)` is the benchmark's set-floor effort of this member,
e = μ · loss_vib_none / n with n = 3 m N_c (`flexjax.bound.set_efforts`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.bound.sweep import set_efforts
from flexjax.constants import ModelConstants
from flexjax.control.lqg import (
    DEFAULT_FORCE_NOISE,
    DEFAULT_SENSOR_NOISE,
    LQGModel,
    kalman_gain,
    lqg_model,
)
from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.control.open_loop import no_control
from flexjax.drive import Drive, SampledMotion, rigid_drive
from flexjax.loop import Measurement
from flexjax.member_problem import MemberProblem, member_problem
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import PlantState
from flexjax.rollout import rollout

__all__ = [
    "HorizonGains",
    "HorizonLQG",
    "HorizonLQGState",
    "HorizonProblem",
    "Replay",
    "horizon_gains",
    "horizon_lqg",
    "horizon_lqg_params",
    "horizon_problem",
    "optimal_voltages",
    "replay",
    "replay_params",
]

N_LINKS = 3


# ---------------------------------------------------------------------------------------
# the problem


@dataclasses.dataclass(frozen=True, eq=False)
class HorizonProblem(MemberProblem):
    """The finite-horizon LQ problem of one member (module docstring), NumPy float64: the
    member's period maps (`flexjax.member_problem.MemberProblem`: Ā_p, B̄_p, C^f_p, the
    gradients and Hessians, `n_values`, `loss_vib_none`) and its uncontrolled sample
    states.

    Leading axes (N_c, 3) (period, link); s = 2r (r = r_sim), m patches."""

    x_free: np.ndarray  # (N_c + 1, 3, s) the uncontrolled sample states x^f_p (and the end)

    def effort(self, multiplier: float) -> float:
        """The member's effort at the set multiplier μ of the benchmark's set floor,
        e = μ loss_vib_none / n (`flexjax.bound.sweep.set_efforts`)."""
        return float(set_efforts([multiplier], [self.loss_vib_none], self.n_values)[0, 0])


def _record_state(constants: ModelConstants, sample) -> tuple[Array, Array]:
    return sample.state.q, sample.state.q_dot


@functools.partial(jax.jit, static_argnames=("weights",))
def _free_states(constants, drive, initial_state, weights):
    run = rollout(constants, drive, no_control, None, None, initial_state, _record_state,
                  weights=weights)  # fmt: skip
    q, q_dot = run.recorded
    x = jnp.concatenate([q, q_dot], axis=-1)  # (N_c, 3, s)
    end = jnp.concatenate([run.state.q, run.state.q_dot], axis=-1)
    return jnp.concatenate([x, end[None]])


def horizon_problem(
    constants: ModelConstants,
    drive: Drive,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
) -> HorizonProblem:
    """The member's finite-horizon LQ problem: its period maps (`member_problem`) along
    `drive` (leaves (N_c · substeps, ...)) from `initial_state` (None: at rest), with
    `weights.vibration_only()`, and the uncontrolled sample states by one rollout of no
    control (the same kernel)."""
    maps = member_problem(constants, drive, initial_state, weights)
    state = PlantState.zeros(constants) if initial_state is None else initial_state
    x_free = np.asarray(_free_states(constants, drive, state, weights.vibration_only()), np.float64)
    fields = {f.name: getattr(maps, f.name) for f in dataclasses.fields(maps)}
    return HorizonProblem(**fields, x_free=x_free)


# ---------------------------------------------------------------------------------------
# the recursion


@dataclasses.dataclass(frozen=True, eq=False)
class HorizonGains:
    """The optimal time-varying law V_p = −K_p δx_p − k_p of one effort (module
    docstring), and the optimum J* = loss_vib + e ΣV² per link at δx_0 = 0."""

    effort: float
    k: np.ndarray  # (N_c, 3, m, s) K_p
    k_ff: np.ndarray  # (N_c, 3, m) k_p
    value: np.ndarray  # (3,) J* per link

    @property
    def objective(self) -> float:
        """J* = min loss_vib + e ΣV² of the member (unconstrained)."""
        return float(self.value.sum())


def horizon_gains(problem: HorizonProblem, effort: float) -> HorizonGains:
    """The backward Riccati recursion of the module docstring, effort e > 0 (1/V² per
    period and patch, as `flexjax.bound`)."""
    if not (np.isfinite(effort) and effort > 0):
        raise ValueError(f"effort must be finite and > 0, got {effort!r}")
    a, b = problem.a, problem.b
    n_c, links, s, _ = a.shape
    m = b.shape[-1]
    a_t, b_t = np.swapaxes(a, -1, -2), np.swapaxes(b, -1, -2)
    hxx, hxv = problem.hess[..., :s, :s], problem.hess[..., :s, s:]
    hvv = problem.hess[..., s:, s:] + 2.0 * effort * np.eye(m)
    gx, gv = problem.grad[..., :s, None], problem.grad[..., s:, None]
    gains = np.empty((n_c, links, m, s))
    k_ff = np.empty((n_c, links, m))
    s_next = np.zeros((links, s, s))
    v_next = np.zeros((links, s, 1))
    value = problem.cost.sum(axis=0)
    for p in range(n_c - 1, -1, -1):
        sa, sb = s_next @ a[p], s_next @ b[p]
        q_xv = hxv[p] + a_t[p] @ sb  # (3, s, m)
        q_vv = hvv[p] + b_t[p] @ sb  # (3, m, m)
        q_v = gv[p] + b_t[p] @ v_next  # (3, m, 1)
        sol = np.linalg.solve(q_vv, np.concatenate([np.swapaxes(q_xv, 1, 2), q_v], axis=-1))
        gain, ff = sol[..., :s], sol[..., s:]
        s_next = hxx[p] + a_t[p] @ sa - q_xv @ gain
        s_next = 0.5 * (s_next + np.swapaxes(s_next, 1, 2))
        v_next = gx[p] + a_t[p] @ v_next - q_xv @ ff
        value -= 0.5 * (q_v * ff).sum(axis=(1, 2))
        gains[p], k_ff[p] = gain, ff[..., 0]
    return HorizonGains(effort=float(effort), k=gains, k_ff=k_ff, value=value)


def optimal_voltages(
    problem: HorizonProblem, effort: float, gains: HorizonGains | None = None
) -> np.ndarray:
    """The open-loop optimum (N_c, 3, m) of `effort` (forward pass from δx_0 = 0 of the
    law of `horizon_gains`, which is computed unless given). Unconstrained: it may exceed
    V_sat."""
    gains = horizon_gains(problem, effort) if gains is None else gains
    if gains.effort != float(effort):
        raise ValueError(f"gains are of effort {gains.effort!r}, not {effort!r}")
    n_c, links, s, _ = problem.a.shape
    x = np.zeros((links, s, 1))
    volts = np.empty((n_c, links, problem.n_patches))
    for p in range(n_c):
        v = -(gains.k[p] @ x) - gains.k_ff[p][..., None]
        volts[p] = v[..., 0]
        x = problem.a[p] @ x + problem.b[p] @ v
    return volts


# ---------------------------------------------------------------------------------------
# LQG with full preview


@pytree_dataclass
class HorizonLQGState:
    """The sample index and the prior estimate δx̂_{p|p−1} of the deviation (3, s)."""

    index: Array  # () int32
    estimate: Array  # (3, s)


@pytree_dataclass
class HorizonLQG:
    """Parameters of `horizon_lqg` (arrays in the design plant's dtype)."""

    a: Array  # (N_c, 3, s, s) Ā_p
    b: Array  # (N_c, 3, s, m) B̄_p
    c: Array  # (3, m, s) sensor map
    k: Array  # (N_c, 3, m, s) K_p
    k_ff: Array  # (N_c, 3, m) k_p
    y_free: Array  # (N_c, 3, m) C x^f_p, the uncontrolled sensor voltages of the design
    kalman: Array  # (3, s, m) stationary Kalman gain L
    v_saturation: Array  # () the amplifier limit the prediction clips at, V

    def init_state(self) -> HorizonLQGState:
        """Sample 0, δx̂_{0|−1} = 0 (the design's initial state is known)."""
        return HorizonLQGState(
            index=jnp.zeros((), jnp.int32),
            estimate=jnp.zeros(self.a.shape[1:3], self.a.dtype),
        )


def horizon_lqg_params(
    constants: ModelConstants,
    drive: Drive,
    effort: float,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    sensor_noise: float = DEFAULT_SENSOR_NOISE,
    force_noise: float = DEFAULT_FORCE_NOISE,
    problem: HorizonProblem | None = None,
    gains: HorizonGains | None = None,
    model: LQGModel | None = None,
) -> HorizonLQG:
    """The privileged LQG with full preview designed on the plant `constants` for the
    member's `drive` (on `constants`) and `initial_state` (module docstring).

    Args:
        effort: e > 0 (1/V² per period and patch).
        weights: the objective whose vibration part is minimised.
        sensor_noise, force_noise: σ (V) and σ_f of the stationary Kalman design.
        problem, gains: `horizon_problem` / `horizon_gains` of these inputs when already
            built.
        model: `lqg_model(constants, weights=weights)` when built (the filter's model).

    Returns `HorizonLQG`; start a rollout with `params.init_state()`.
    """
    if problem is None:
        problem = horizon_problem(constants, drive, initial_state, weights)
    gains = horizon_gains(problem, effort) if gains is None else gains
    if gains.effort != float(effort):
        raise ValueError(f"gains are of effort {gains.effort!r}, not {effort!r}")
    model = lqg_model(constants, weights=weights) if model is None else model
    kalman, _ = kalman_gain(model, sensor_noise, force_noise)
    y_free = np.einsum("lms,nls->nlm", model.c, problem.x_free[:-1])
    dtype = constants.omega.dtype

    def arr(x):
        return jnp.asarray(x, dtype)

    return HorizonLQG(
        a=arr(problem.a), b=arr(problem.b), c=arr(model.c), k=arr(gains.k), k_ff=arr(gains.k_ff),
        y_free=arr(y_free), kalman=arr(kalman), v_saturation=arr(constants.v_saturation),
    )  # fmt: skip


def horizon_lqg(
    params: HorizonLQG, state: HorizonLQGState, measurement: Measurement
) -> tuple[Array, HorizonLQGState]:
    """One sample of the LQG with full preview (module docstring): update δx̂ with the
    measured V_s, V_p = −K_p δx̂ − k_p (3, m), predict δx̂ with the period's exact map."""
    p = jnp.minimum(state.index, params.k.shape[0] - 1)
    x = state.estimate
    y = measurement.v_sensor.astype(x.dtype) - params.y_free[p]
    x = x + jnp.einsum("lsm,lm->ls", params.kalman, y - jnp.einsum("lms,ls->lm", params.c, x))
    volts = -jnp.einsum("lms,ls->lm", params.k[p], x) - params.k_ff[p]
    applied = jnp.clip(volts, -params.v_saturation, params.v_saturation)
    x_next = jnp.einsum("lst,lt->ls", params.a[p], x) + jnp.einsum(
        "lsm,lm->ls", params.b[p], applied
    )
    return volts.astype(measurement.v_sensor.dtype), HorizonLQGState(
        index=state.index + 1, estimate=x_next
    )


# ---------------------------------------------------------------------------------------
# the replay of the nominal bound


@pytree_dataclass
class Replay:
    """Parameters of `replay`: the nominal plan's voltages and the feedback's gains."""

    voltages: Array  # (N_c, 3, m) the nominal open-loop optimum
    feedback: ModalGains  # modal feedback on top (EMC, IMSC, …)

    def init_state(self) -> tuple[Array, Any]:
        """(sample index 0, the feedback's initial state)."""
        return jnp.zeros((), jnp.int32), self.feedback.init_state()


def replay_params(
    nominal: ModelConstants,
    plan: SampledMotion | Drive,
    effort: float,
    feedback: ModalGains,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    problem: HorizonProblem | None = None,
) -> Replay:
    """The privileged replay of the nominal bound (module docstring).

    Args:
        nominal: the design plant. The voltages are optimal for it, whatever plant the
            replay then runs on: on a perturbed member they are still the nominal plan.
        plan: the member's trajectory (`flexjax.drive.sample_motion`), or its drive
            computed on the nominal plant (`rigid_drive(motion, nominal)`: the drive's
            increments depend on the plant's ω, ζ).
        effort: e > 0 of the plan (1/V² per period and patch).
        feedback: `ModalGains` of the feedback added on top (zero gains: the bare
            replay).
        initial_state: the member's q₀, q̇₀ (None: at rest).
        problem: `horizon_problem(nominal, drive, initial_state, weights)` when built.
    """
    drive = rigid_drive(plan, nominal) if isinstance(plan, SampledMotion) else plan
    if problem is None:
        problem = horizon_problem(nominal, drive, initial_state, weights)
    volts = optimal_voltages(problem, effort)
    return Replay(voltages=jnp.asarray(volts, nominal.omega.dtype), feedback=feedback)


def replay(
    params: Replay, state: tuple[Array, Any], measurement: Measurement
) -> tuple[Array, tuple[Array, Any]]:
    """V_p = V*_p (the nominal plan, open loop) + modal feedback (3, m), before the
    amplifier clips their sum; state (sample index, the feedback's state)."""
    index, fb_state = state
    last = params.voltages.shape[0] - 1
    v_plan = params.voltages[jnp.minimum(index, last)]
    v_fb, fb_state = modal_feedback(params.feedback, fb_state, measurement)
    volts = (v_plan + v_fb).astype(measurement.v_sensor.dtype)
    return volts, (index + 1, fb_state)
