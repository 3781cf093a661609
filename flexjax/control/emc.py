"""Efficient modal control (MODEL.md §6, eq. 14): IMSC gains on mode 1 of each link, and
mode j's gains scaled by c_ij = (E_ij / E_i1)(ω_i1 / ω_ij), with E_ij the time-mean of
ω_ij² q̂_ij² + q̂̇_ij² over an uncontrolled run of the same scenario (offline, as the
paper), or over a running exponential window (online variant)."""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.estimation import RateEstimator
from flexjax.control.lqr import lqr_gains
from flexjax.control.modal import DEFAULT_CUTOFF_HZ, ModalGains, modal_estimate, modal_law
from flexjax.loop import Measurement

__all__ = [
    "modal_energies",
    "emc_ratios",
    "emc_gains",
    "imsc_gains",
    "OnlineEMC",
    "OnlineEMCState",
    "online_emc",
]


def modal_energies(q_hat: Array, q_hat_dot: Array, omega: Array) -> Array:
    """E_ij = mean over time of ω² q̂² + q̂̇²: q_hat, q_hat_dot (N, 3, r_ctrl) → (3, r_ctrl)."""
    return jnp.mean(omega**2 * q_hat**2 + q_hat_dot**2, axis=0)


def emc_ratios(energies: Array, omega: Array) -> Array:
    """c_ij = (E_ij / E_i1)(ω_i1 / ω_ij), (3, r_ctrl); c_i1 = 1."""
    return (energies / energies[:, :1]) * (omega[:, :1] / omega)


def imsc_gains(
    constants: ModelConstants,
    r_ctrl: int,
    weighting: float,
    velocity: Literal["ideal", "estimated"] = "ideal",
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> ModalGains:
    """IMSC: the exact LQR gains of every controlled mode for weighting λ."""
    g_q, g_v = lqr_gains(constants.omega[:, :r_ctrl], weighting)
    return ModalGains.build(constants, g_q, g_v, velocity=velocity, cutoff_hz=cutoff_hz)


def emc_gains(
    constants: ModelConstants,
    ratios: Array,
    weighting: float | None = None,
    mode1_gains: tuple[Array, Array] | None = None,
    velocity: Literal["ideal", "estimated"] = "ideal",
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> ModalGains:
    """EMC: mode-1 gains (LQR for `weighting`, or `mode1_gains` = (g_q, g_v) per link, (3,)
    each) times `ratios` (3, r_ctrl). A link whose mode-1 gains are 0 is uncontrolled."""
    ratios = jnp.asarray(ratios)
    if mode1_gains is None:
        if weighting is None:
            raise ValueError("emc_gains needs a weighting or mode1_gains")
        g_q1, g_v1 = lqr_gains(constants.omega[:, 0], weighting)
    else:
        g_q1, g_v1 = (jnp.broadcast_to(jnp.asarray(g), (3,)) for g in mode1_gains)
    return ModalGains.build(
        constants,
        g_q1[:, None] * ratios,
        g_v1[:, None] * ratios,
        velocity=velocity,
        cutoff_hz=cutoff_hz,
    )


@pytree_dataclass
class OnlineEMC:
    """EMC whose ratios follow a running energy estimate (exponential window of time
    constant `window_s`): the gains of mode j are c_ij(t) times the mode-1 gains."""

    base: ModalGains  # its g_q, g_v columns must hold the mode-1 gains in every column
    forgetting: Array  # () per-sample weight 1 − exp(−T_c / window)
    window_s: float = static_field(default=0.05)

    @classmethod
    def build(cls, base_mode1: ModalGains, window_s: float = 0.05) -> OnlineEMC:
        if not window_s > 0:
            raise ValueError(f"window_s must be positive, got {window_s!r}")
        gains = base_mode1.replace(
            g_q=jnp.broadcast_to(base_mode1.g_q[:, :1], base_mode1.g_q.shape),
            g_v=jnp.broadcast_to(base_mode1.g_v[:, :1], base_mode1.g_v.shape),
        )
        forgetting = 1 - jnp.exp(-base_mode1.period / window_s)
        return cls(
            base=gains, forgetting=jnp.asarray(forgetting, gains.g_q.dtype), window_s=window_s
        )

    def init_state(self) -> OnlineEMCState:
        return OnlineEMCState(
            estimator=self.base.init_state(), energy=jnp.zeros_like(self.base.g_q)
        )


@pytree_dataclass
class OnlineEMCState:
    estimator: RateEstimator | None
    energy: Array  # (3, r_ctrl) running mean of ω² q̂² + q̂̇²


def online_emc(
    params: OnlineEMC, state: OnlineEMCState, measurement: Measurement
) -> tuple[Array, OnlineEMCState]:
    """EMC with ratios from the running energies (c_i1 = 1; before any energy has been
    seen, the higher modes get no gain)."""
    base = params.base
    q_hat, q_hat_dot, estimator = modal_estimate(base, state.estimator, measurement)
    energy = state.energy + params.forgetting * (
        base.omega**2 * q_hat**2 + q_hat_dot**2 - state.energy
    )
    tiny = jnp.finfo(energy.dtype).tiny
    ratios = (energy / jnp.maximum(energy[:, :1], tiny)) * (base.omega[:, :1] / base.omega)
    ratios = ratios.at[:, 0].set(1.0)
    scaled = base.replace(g_q=base.g_q * ratios, g_v=base.g_v * ratios)
    return modal_law(scaled, q_hat, q_hat_dot), OnlineEMCState(estimator=estimator, energy=energy)
