"""Modal feedback: modal filter → per-mode gains → modal synthesizer (MODEL.md §6).

This is the structure IMSC and EMC share: q̂ = W_s V_s, q̂̇ = W_s V̇_s ("ideal" velocity),
f_u = −g_q q̂ − g_v q̂̇ per unit modal mass, F = m ⊙ f_u, V_a = W_a F.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants
from flexjax.control.base import Measurement

__all__ = ["ModalGains", "modal_filter_matrix", "synthesizer_matrix", "modal_feedback"]


def modal_filter_matrix(constants: ModelConstants, r_ctrl: int) -> Array:
    """W_s = pinv(A_s[:, :r_ctrl]) / λ_s per link, (3, r_ctrl, m): eq. (17) when m = r_ctrl,
    the least-squares modal estimate when m > r_ctrl."""
    a_s = constants.sensor_matrix[:, :, :r_ctrl]
    return jax.vmap(jnp.linalg.pinv)(a_s) / constants.sensor_constant[:, None, None]


def synthesizer_matrix(constants: ModelConstants, r_ctrl: int) -> Array:
    """W_a = pinv(A_a[:, :r_ctrl]ᵀ) / λ_a per link, (3, m, r_ctrl): the minimum-norm
    voltages that produce given modal forces (eq. 20 when m = r_ctrl)."""
    a_a_t = jnp.swapaxes(constants.actuator_matrix[:, :, :r_ctrl], -1, -2)
    return jax.vmap(jnp.linalg.pinv)(a_a_t) / constants.actuator_constant[:, None, None]


@pytree_dataclass
class ModalGains:
    """Parameters of `modal_feedback` for r_ctrl controlled modes per link."""

    filter: Array  # (3, r_ctrl, m) W_s
    synthesizer: Array  # (3, m, r_ctrl) W_a
    modal_mass: Array  # (3, r_ctrl)
    g_q: Array  # (3, r_ctrl) position gain, 1/s²
    g_v: Array  # (3, r_ctrl) velocity gain, 1/s

    @classmethod
    def build(cls, constants: ModelConstants, g_q: Array, g_v: Array) -> ModalGains:
        """Filter and synthesizer of `constants` with the gains (3, r_ctrl) given."""
        g_q, g_v = jnp.asarray(g_q), jnp.asarray(g_v)
        r_ctrl = g_q.shape[-1]
        return cls(
            filter=modal_filter_matrix(constants, r_ctrl),
            synthesizer=synthesizer_matrix(constants, r_ctrl),
            modal_mass=constants.modal_mass[:, :r_ctrl],
            g_q=jnp.broadcast_to(g_q, (3, r_ctrl)),
            g_v=jnp.broadcast_to(g_v, (3, r_ctrl)),
        )


def modal_feedback(params: ModalGains, state: None, measurement: Measurement) -> tuple[Array, None]:
    """V_a = W_a (m ⊙ (−g_q W_s V_s − g_v W_s V̇_s)); reads the exact V̇_s (privileged)."""
    q_hat = jnp.einsum("lkm,lm->lk", params.filter, measurement.v_sensor)
    q_hat_dot = jnp.einsum("lkm,lm->lk", params.filter, measurement.v_sensor_rate)
    force = params.modal_mass * (-params.g_q * q_hat - params.g_v * q_hat_dot)
    return jnp.einsum("lmk,lk->lm", params.synthesizer, force), state
