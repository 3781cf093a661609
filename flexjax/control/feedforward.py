"""Model-based feedforward: cancel the planned rigid forcing (MODEL.md §6, "Feedforward and
preview").

The joint motion is planned, so the rigid-motion force per unit modal mass

    f_j(t_n) = (−ρ̈ sin(α − β) g0_j − β̈ g1_j) / m_j      (`flexjax.drive.rigid_force`)

is known at every control sample. The canceller commands, at sample n, the voltages whose
modal forces on the controlled modes j = 1 … r_ff are −m_j f_j(t_n):

    V_n = W_a (−m ⊙ f(t_n))[:r_ff],   W_a = pinv(A_a[:, :r_ff]ᵀ) / λ_a   (3, m, r_ff)

(`flexjax.control.modal.synthesizer_matrix`: λ_a A_a[:, :r_ff]ᵀ V = F exactly for every
r_ff ≤ m — the unique solution when r_ff = m, the minimum-norm one when r_ff < m; the
patch gains g_a are taken as 1, as in every modal controller). The voltages also force
modes r_ff + 1 … r (spillover). The preview is P = 0: sample n reads the plan at n only,
and V_n is held over [t_n, t_n + T_c] while f varies inside the period, so the cancelled
modes see f(t) − f(t_n), a half-period lag, q_j ≈ ḟ_j T_c / (2 ω_j²). On a slow 1 s move
this costs 0.18 pp of tip-deflection reduction at T_c = 1 ms (99.60 % against the
quasi-static 99.77 % for r_ff = 3), and 0.002 pp at 0.1 ms (tests/flexjax/test_feedforward.py).

Feedback and feedforward add (`with_feedback`).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.modal import synthesize, synthesizer_matrix
from flexjax.drive import Commanded, SampledMotion, commanded, preview, rigid_force
from flexjax.loop import Controller, Measurement

__all__ = [
    "Feedforward",
    "feedforward",
    "feedforward_forces",
    "feedforward_params",
    "with_feedback",
]


@pytree_dataclass
class Feedforward:
    """Parameters of `feedforward`: the run's plan and the controller's plant model.

    `Commanded` carries ρ̈, β̇, β̈ but not β, so the plan's geometric factor sin(α − β)
    rides beside it in `lever`.
    """

    plan: Commanded  # (N_c + 1, 3) leaves: commanded accelerations at the control samples
    lever: Array  # (N_c + 1, 3) sin(α − β) at the control samples
    model: ModelConstants  # the plant the forcing is computed for (g0, g1, m)
    synthesizer: Array  # (3, m, r_ff) W_a
    r_ff: int = static_field(default=3)

    def init_state(self) -> Array:
        """The controller state to start a rollout with: sample index 0."""
        return jnp.zeros((), jnp.int32)


def feedforward_params(constants: ModelConstants, motion: SampledMotion, r_ff: int) -> Feedforward:
    """The canceller of the rigid forcing of `motion` (`flexjax.drive.sample_motion` of
    the run, on the grid of `constants`) on modes 1 … `r_ff` of the plant `constants`."""
    limit = min(constants.n_patches, constants.r_sim)
    if not 1 <= r_ff <= limit:
        raise ValueError(
            f"r_ff={r_ff!r} must lie in 1 … {limit}: m={constants.n_patches} patches set at "
            f"most m modal forces exactly, and r={constants.r_sim} modes are simulated"
        )
    t = motion.t_samples
    if not isinstance(t, jax.core.Tracer) and t.shape[0] > 1:  # only concrete grids check
        period = constants.dt * constants.substeps
        if abs(float(t[1] - t[0]) - period) > 1e-9 * period:
            raise ValueError(
                f"motion's control period {float(t[1] - t[0])!r} s is not that of constants, "
                f"{period!r} s"
            )
    return Feedforward(
        plan=commanded(motion),
        lever=jnp.sin(constants.guide_angle - motion.samples.beta),
        model=constants,
        synthesizer=synthesizer_matrix(constants, r_ff),
        r_ff=r_ff,
    )


def feedforward_forces(params: Feedforward, index: Array) -> Array:
    """f_j(t_n) per unit modal mass at sample `index` (clipped to the plan), (3, r)."""
    plan = preview(params.plan, index, 0)  # P = 0: row n only, (1, 3) leaves
    lever = params.lever[jnp.minimum(index, params.lever.shape[0] - 1)]
    return rigid_force(params.model, plan.rho_dd[0] * lever, plan.beta_dd[0])


def feedforward(params: Feedforward, state: Array, measurement: Measurement) -> tuple[Array, Array]:
    """V_n = W_a (−m ⊙ f(t_n))[:r_ff], (3, m), whatever is measured (open loop); `state`
    the sample index n (int32 (), `params.init_state()`), returned as n + 1."""
    f = feedforward_forces(params, state)[:, : params.r_ff]
    volts = synthesize(params.synthesizer, params.model.modal_mass[:, : params.r_ff], -f)
    return volts.astype(measurement.v_sensor.dtype), state + 1


@functools.cache
def feedforward_plus(feedforward_law: Controller, feedback: Controller) -> Controller:
    """The controller `feedforward_law` + `feedback` (MODEL.md §6: they add): params
    (the law's params, feedback's params), state (the law's state, feedback's state),
    voltages V = V_ff + V_fb (3, m) before the amplifier clips their sum. Cached, so that
    one pair gives one function (a static argument of jitted rollouts compiles once)."""

    def controller(
        params: tuple[Any, Any], state: tuple[Any, Any], measurement: Measurement
    ) -> tuple[Array, tuple[Any, Any]]:
        v_ff, ff_state = feedforward_law(params[0], state[0], measurement)
        v_fb, fb_state = feedback(params[1], state[1], measurement)
        return v_ff + v_fb, (ff_state, fb_state)

    names = (getattr(f, "__name__", repr(f)) for f in (feedforward_law, feedback))
    controller.__name__ = controller.__qualname__ = "{} + {}".format(*names)
    return controller


def with_feedback(feedback: Controller) -> Controller:
    """`feedforward_plus(feedforward, feedback)`: the model-based canceller + `feedback`;
    params (Feedforward, feedback's params), state (sample index, feedback's state)."""
    return feedforward_plus(feedforward, feedback)
