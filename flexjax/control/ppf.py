"""Positive position feedback per controlled mode (MODEL.md §6).

Each mode drives a second-order filter ξ̈ + 2ζ_f ω_f ξ̇ + ω_f² ξ = ω_f² q̂ (ω_f = ω_j,
ζ_f = 0.3), stepped exactly with q̂ held over the control period, and the modal force is
f_u = g_p ω_f² ξ (positive feedback), synthesised like IMSC.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants
from flexjax.control.modal import (
    modal_coordinates,
    modal_filter_matrix,
    synthesize,
    synthesizer_matrix,
)
from flexjax.loop import Measurement
from flexjax.plant import oscillator_transition

__all__ = ["PPF", "PPFState", "ppf", "PPF_DAMPING"]

PPF_DAMPING = 0.3


@pytree_dataclass
class PPF:
    filter: Array  # (3, r_ctrl, m) W_s
    synthesizer: Array  # (3, m, r_ctrl) W_a
    modal_mass: Array  # (3, r_ctrl)
    gain: Array  # (3, r_ctrl) g_p, dimensionless
    omega_f: Array  # (3, r_ctrl)
    zeta_f: Array  # (3, r_ctrl)
    transition: Array  # (3, r_ctrl, 2, 2) exact filter step over T_c
    hold: Array  # (3, r_ctrl, 2) response to a unit held input

    @classmethod
    def build(
        cls,
        constants: ModelConstants,
        gain: float | Array,
        r_ctrl: int,
        zeta_f: float = PPF_DAMPING,
    ) -> PPF:
        if not 0 < zeta_f < 1:
            raise ValueError(f"PPF filter damping zeta_f must lie in (0, 1), got {zeta_f!r}")
        dtype = constants.omega.dtype
        gain = jnp.broadcast_to(jnp.asarray(gain, dtype), (3, r_ctrl))
        if not isinstance(gain, jax.core.Tracer):
            if not bool(jnp.all(jnp.isfinite(gain))) or bool(jnp.any(gain < 0)):
                raise ValueError(f"PPF gain must be finite and ≥ 0, got {gain!r}")
        omega = constants.omega[:, :r_ctrl]
        zeta = jnp.full_like(omega, zeta_f)
        period = constants.dt * constants.substeps
        a11, a12, a21, a22 = oscillator_transition(omega, zeta, period)
        transition = jnp.stack([jnp.stack([a11, a12], -1), jnp.stack([a21, a22], -1)], -2)
        # Input ω_f² q̂ held over T_c: (1 − a11) q̂ on ξ and ω_f² a12 q̂ on ξ̇.
        hold = jnp.stack([1 - a11, omega**2 * a12], -1)
        return cls(
            filter=modal_filter_matrix(constants, r_ctrl),
            synthesizer=synthesizer_matrix(constants, r_ctrl),
            modal_mass=constants.modal_mass[:, :r_ctrl],
            gain=gain,
            omega_f=omega,
            zeta_f=zeta,
            transition=transition,
            hold=hold,
        )

    def init_state(self) -> PPFState:
        z = jnp.zeros_like(self.gain)
        return PPFState(xi=z, xi_dot=z)


@pytree_dataclass
class PPFState:
    xi: Array  # (3, r_ctrl)
    xi_dot: Array


def ppf(params: PPF, state: PPFState, measurement: Measurement) -> tuple[Array, PPFState]:
    q_hat = modal_coordinates(params.filter, measurement.v_sensor)
    force = params.gain * params.omega_f**2 * state.xi
    volts = synthesize(params.synthesizer, params.modal_mass, force)
    t = params.transition
    xi = t[..., 0, 0] * state.xi + t[..., 0, 1] * state.xi_dot + params.hold[..., 0] * q_hat
    xi_dot = t[..., 1, 0] * state.xi + t[..., 1, 1] * state.xi_dot + params.hold[..., 1] * q_hat
    return volts, PPFState(xi=xi, xi_dot=xi_dot)
