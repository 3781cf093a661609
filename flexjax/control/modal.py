"""Modal feedback: modal filter → per-mode gains → modal synthesizer (MODEL.md §6).

The structure IMSC, EMC and MIMSC share: q̂ = W_s V_s; q̂̇ = W_s V̇_s ("ideal", privileged:
it reads the exact sensor rate) or a filtered backward difference of q̂ ("estimated");
f_u = −g_q q̂ − g_v q̂̇ per unit modal mass; F = m ⊙ f_u; V_a = W_a F. With
`selection="max_energy"` (MIMSC) only the mode of highest estimated energy
ω² q̂² + q̂̇² of each link is controlled at each sample.
"""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.estimation import RateEstimator, estimate_rate, lowpass_coefficient
from flexjax.loop import Measurement

__all__ = [
    "ModalGains",
    "modal_coordinates",
    "modal_filter_matrix",
    "synthesize",
    "synthesizer_matrix",
    "modal_estimate",
    "modal_law",
    "modal_feedback",
    "controlled_modes",
    "velocity_cutoff_hz",
    "DEFAULT_CUTOFF_HZ",
    "MAX_CONTROLLED_MODES",
]

DEFAULT_CUTOFF_HZ = 2000.0
MAX_CONTROLLED_MODES = 3


def controlled_modes(constants: ModelConstants, control_period: float) -> int:
    """The default number r_ctrl of modes a modal controller controls at the control
    period T_c (s) on the plant `constants` (one plant, omega (3, r)): the modes of link 1
    whose frequency ω_j / 2π lies strictly below the Nyquist frequency 1 / (2 T_c), at
    most `MAX_CONTROLLED_MODES` (3) and at most the patch count m (the modal filter
    separates at most m modes), and at least 1.

    E.g. link-1 modes at 100, 300, 600 Hz, … and m = 3: 2 at 1 ms (Nyquist 500 Hz), 3 at
    0.5 ms, 1 at 10 ms (none below 50 Hz)."""
    nyquist = 0.5 / control_period
    below = int(np.sum(np.asarray(constants.omega[0]) / (2 * math.pi) < nyquist))
    return max(1, min(MAX_CONTROLLED_MODES, below, constants.n_patches))


def velocity_cutoff_hz(control_period: float) -> float:
    """The default cutoff (Hz) of the estimated modal velocity's low-pass filter at the
    control period T_c (s): min(`DEFAULT_CUTOFF_HZ` = 2000, 0.4 / T_c), below the
    Nyquist frequency 0.5 / T_c (MODEL.md §6). E.g. 400 Hz at 1 ms, 2000 Hz at 0.1 ms."""
    return min(DEFAULT_CUTOFF_HZ, 0.4 / control_period)


def _check_modes(constants: ModelConstants, r_ctrl: int) -> None:
    m = constants.n_patches
    if not 1 <= r_ctrl <= constants.r_sim:
        raise ValueError(f"r_ctrl={r_ctrl!r} must lie in 1 … r_sim={constants.r_sim}")
    if r_ctrl > m:
        raise ValueError(
            f"r_ctrl={r_ctrl!r} controlled modes exceed the m={m} sensors per link: "
            "the modal filter cannot separate them"
        )


def modal_filter_matrix(constants: ModelConstants, r_ctrl: int) -> Array:
    """W_s = pinv(A_s[:, :r_ctrl]) / λ_s per link, (3, r_ctrl, m): eq. (17) when m = r_ctrl,
    the least-squares modal estimate when m > r_ctrl."""
    _check_modes(constants, r_ctrl)
    a_s = constants.sensor_matrix[:, :, :r_ctrl]
    return jax.vmap(jnp.linalg.pinv)(a_s) / constants.sensor_constant[:, None, None]


def modal_coordinates(modal_filter: Array, v_sensor: Array) -> Array:
    """q̂ = W_s V_s (eq. 16): `modal_filter` (3, r_ctrl, m) against sensor voltages
    (..., 3, m) with any leading axes (samples, members) → (..., 3, r_ctrl). Pass V̇_s
    for q̂̇. The one place the modal filter is applied."""
    return jnp.einsum("lkm,...lm->...lk", modal_filter, v_sensor)


def synthesize(synthesizer: Array, modal_mass: Array, force_per_mass: Array) -> Array:
    """V_a = W_a (m ⊙ f_u) (eqs. 19–20): actuator voltages (3, m) of the modal forces per
    unit modal mass `force_per_mass` (3, r_ctrl), `synthesizer` W_a (3, m, r_ctrl)."""
    return jnp.einsum("lmk,lk->lm", synthesizer, modal_mass * force_per_mass)


def synthesizer_matrix(constants: ModelConstants, r_ctrl: int) -> Array:
    """W_a = pinv(A_a[:, :r_ctrl]ᵀ) / λ_a per link, (3, m, r_ctrl): the minimum-norm
    voltages that produce given modal forces (eq. 20 when m = r_ctrl)."""
    _check_modes(constants, r_ctrl)
    a_a_t = jnp.swapaxes(constants.actuator_matrix[:, :, :r_ctrl], -1, -2)
    return jax.vmap(jnp.linalg.pinv)(a_a_t) / constants.actuator_constant[:, None, None]


def _check_gains(name: str, value: Array) -> None:
    # Only concrete gains can be checked; traced ones (inside jit or grad) pass through.
    if isinstance(value, jax.core.Tracer):
        return
    values = jnp.asarray(value)
    if not bool(jnp.all(jnp.isfinite(values))) or bool(jnp.any(values < 0)):
        raise ValueError(f"{name} must be finite and ≥ 0, got {jax.device_get(values)!r}")


@pytree_dataclass
class ModalGains:
    """Parameters of `modal_feedback` for r_ctrl controlled modes per link."""

    filter: Array  # (3, r_ctrl, m) W_s
    synthesizer: Array  # (3, m, r_ctrl) W_a
    modal_mass: Array  # (3, r_ctrl)
    g_q: Array  # (3, r_ctrl) position gain, 1/s²
    g_v: Array  # (3, r_ctrl) velocity gain, 1/s
    omega: Array | None = None  # (3, r_ctrl), for the energies of MIMSC
    lowpass: Array | None = None  # () coefficient of the velocity filter ("estimated")
    period: float = static_field(default=1e-4)
    velocity: Literal["ideal", "estimated"] = static_field(default="ideal")
    selection: Literal["all", "max_energy"] = static_field(default="all")

    @classmethod
    def build(
        cls,
        constants: ModelConstants,
        g_q: Array,
        g_v: Array,
        velocity: Literal["ideal", "estimated"] = "ideal",
        cutoff_hz: float = DEFAULT_CUTOFF_HZ,
        selection: Literal["all", "max_energy"] = "all",
    ) -> ModalGains:
        """Filter and synthesizer of `constants` with the gains (3, r_ctrl) given."""
        g_q, g_v = jnp.asarray(g_q), jnp.asarray(g_v)
        for name, value in (("g_q", g_q), ("g_v", g_v)):
            if value.ndim not in (1, 2) or (value.ndim == 2 and value.shape[0] != 3):
                raise ValueError(
                    f"{name} must have shape (r_ctrl,) or (3, r_ctrl), got shape {value.shape}"
                )
        if g_q.shape[-1] != g_v.shape[-1]:
            raise ValueError(f"g_q {g_q.shape} and g_v {g_v.shape} disagree on r_ctrl")
        _check_gains("g_q", g_q)
        _check_gains("g_v", g_v)
        if velocity not in ("ideal", "estimated"):
            raise ValueError(f"velocity must be 'ideal' or 'estimated', got {velocity!r}")
        if selection not in ("all", "max_energy"):
            raise ValueError(f"selection must be 'all' or 'max_energy', got {selection!r}")
        r_ctrl = g_q.shape[-1]
        period = constants.dt * constants.substeps
        lowpass = None
        if velocity == "estimated":
            lowpass = jnp.asarray(lowpass_coefficient(cutoff_hz, period), constants.omega.dtype)
        return cls(
            filter=modal_filter_matrix(constants, r_ctrl),
            synthesizer=synthesizer_matrix(constants, r_ctrl),
            modal_mass=constants.modal_mass[:, :r_ctrl],
            g_q=jnp.broadcast_to(g_q, (3, r_ctrl)),
            g_v=jnp.broadcast_to(g_v, (3, r_ctrl)),
            omega=constants.omega[:, :r_ctrl],
            lowpass=lowpass,
            period=period,
            velocity=velocity,
            selection=selection,
        )

    @property
    def r_ctrl(self) -> int:
        return self.g_q.shape[-1]

    def init_state(self) -> RateEstimator | None:
        """The controller state to start a rollout with."""
        if self.velocity == "ideal":
            return None
        return RateEstimator.zeros(self.g_q.shape, self.g_q.dtype)


def modal_estimate(
    params: ModalGains, state: RateEstimator | None, measurement: Measurement
) -> tuple[Array, Array, RateEstimator | None]:
    """q̂ (3, r_ctrl), q̂̇ (3, r_ctrl) and the next estimator state."""
    q_hat = modal_coordinates(params.filter, measurement.v_sensor)
    if params.velocity == "ideal":
        return q_hat, modal_coordinates(params.filter, measurement.v_sensor_rate), state
    q_hat_dot, state = estimate_rate(q_hat, state, params.period, params.lowpass)
    return q_hat, q_hat_dot, state


def modal_law(params: ModalGains, q_hat: Array, q_hat_dot: Array) -> Array:
    """Actuator voltages (3, m) from modal estimates (3, r_ctrl): gains, mode selection,
    synthesizer."""
    force = -params.g_q * q_hat - params.g_v * q_hat_dot
    if params.selection == "max_energy":
        energy = params.omega**2 * q_hat**2 + q_hat_dot**2
        chosen = jax.nn.one_hot(jnp.argmax(energy, axis=-1), params.r_ctrl, dtype=force.dtype)
        force = force * chosen
    return synthesize(params.synthesizer, params.modal_mass, force)


def modal_feedback(
    params: ModalGains, state: RateEstimator | None, measurement: Measurement
) -> tuple[Array, RateEstimator | None]:
    """IMSC/EMC law (MIMSC with `selection="max_energy"`); state from `params.init_state()`."""
    q_hat, q_hat_dot, state = modal_estimate(params, state, measurement)
    return modal_law(params, q_hat, q_hat_dot), state
