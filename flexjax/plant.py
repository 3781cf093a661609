"""The elastic plant of the three links: one exact step per mode (MODEL.md §4–5).

For link i, mode j, the equation of MODEL.md §4 divided by the modal mass m_j:

    q̈ + 2ζω q̇ + ω² q = β̇² q + F_u / m_j + f_rigid(t)

The homogeneous part is stepped exactly (damped-oscillator transition over h). The
actuator force is constant over a control period (zero-order hold), and so is the
centrifugal term, taken as β̇²(t_n + h/2) (q_n + h/2 q̇_n) (explicit: β̇² is ~1e−5 of ω_1²);
both use the exact response to a constant force. The rigid-motion force enters through
the increments of `flexjax.drive`.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants

__all__ = [
    "Plant",
    "PlantState",
    "StepCoefficients",
    "impulse_response",
    "oscillator_transition",
    "step_coefficients",
    "plant_step",
    "sensor_voltages",
    "actuator_force",
    "patch_deflection",
    "tip_deflection",
    "modal_energy",
]


@pytree_dataclass
class PlantState:
    """Modal coordinates of the links."""

    q: Array  # (3, r)
    q_dot: Array  # (3, r)

    @classmethod
    def zeros(cls, constants: ModelConstants) -> PlantState:
        z = jnp.zeros_like(constants.omega)
        return cls(q=z, q_dot=z)


def _damped(omega: Array, zeta: Array, tau: Array) -> tuple[Array, Array, Array, Array]:
    sigma = zeta * omega
    omega_d = omega * jnp.sqrt(1 - zeta**2)
    decay = jnp.exp(-sigma * tau)
    return sigma, omega_d, decay * jnp.cos(omega_d * tau), decay * jnp.sin(omega_d * tau)


def impulse_response(omega: Array, zeta: Array, tau: Array) -> tuple[Array, Array]:
    """q(τ) and q̇(τ) of ẍ + 2ζωẋ + ω²x = δ(t) from rest: φ12(τ), φ22(τ)."""
    sigma, omega_d, ec, es = _damped(omega, zeta, tau)
    return es / omega_d, ec - sigma / omega_d * es


@pytree_dataclass
class StepCoefficients:
    """Exact transition of every mode over one plant step h, each (3, r).

    [q, q̇]_{n+1} = [[a11, a12], [a21, a22]] [q, q̇]_n + [hold_q, hold_v] u for a force u
    per unit mass held constant over the step.
    """

    a11: Array
    a12: Array
    a21: Array
    a22: Array
    hold_q: Array
    hold_v: Array


def oscillator_transition(omega: Array, zeta: Array, h: float) -> tuple[Array, Array, Array, Array]:
    """a11, a12, a21, a22 of the exact step over h of ẍ + 2ζωẋ + ω²x = 0."""
    sigma, omega_d, ec, es = _damped(omega, zeta, h)
    return (
        ec + sigma / omega_d * es,
        es / omega_d,
        -(omega**2) / omega_d * es,
        ec - sigma / omega_d * es,
    )


def step_coefficients(constants: ModelConstants) -> StepCoefficients:
    """The exact step over `constants.dt` of every mode of `constants`."""
    a11, a12, a21, a22 = oscillator_transition(constants.omega, constants.zeta, constants.dt)
    return StepCoefficients(
        a11=a11, a12=a12, a21=a21, a22=a22, hold_q=(1 - a11) / constants.omega**2, hold_v=a12
    )


@pytree_dataclass
class Plant:
    """The plant as the closed-loop kernel reads it: its constants and their exact step
    coefficients, computed once (`Plant.of`) rather than in every step."""

    constants: ModelConstants
    coefficients: StepCoefficients

    @classmethod
    def of(cls, constants: ModelConstants) -> Plant:
        """The plant of `constants` (vmap it over a batch of constants)."""
        return cls(constants=constants, coefficients=step_coefficients(constants))


def plant_step(
    coefficients: StepCoefficients,
    state: PlantState,
    force_per_mass: Array,
    dq_rigid: Array,
    dv_rigid: Array,
    beta_d_sq: Array,
    dt: float,
) -> PlantState:
    """One plant step.

    Args:
        force_per_mass: (3, r) actuator force / m_j, held over the step.
        dq_rigid, dv_rigid: (3, r) the rigid forcing's increments over the step
            (`flexjax.drive.Drive`).
        beta_d_sq: (3,) β̇² at mid-step.

    Returns the state one step `dt` later.
    """
    c = coefficients
    q, v = state.q, state.q_dot
    u = force_per_mass + beta_d_sq[..., None] * (q + (dt / 2) * v)
    q_next = c.a11 * q + c.a12 * v + c.hold_q * u + dq_rigid
    v_next = c.a21 * q + c.a22 * v + c.hold_v * u + dv_rigid
    return PlantState(q=q_next, q_dot=v_next)


def sensor_voltages(constants: ModelConstants, q: Array) -> Array:
    """V_s = λ_s g_s ⊙ (A_s q) (eq. 15), (3, m); pass q̇ for the exact voltage rate."""
    gain = constants.sensor_constant[..., None] * constants.sensor_gain
    return gain * jnp.einsum("lmr,lr->lm", constants.sensor_matrix, q)


def actuator_force(constants: ModelConstants, v_act: Array) -> Array:
    """F_u = λ_a A_aᵀ (g_a ⊙ V_a) (eq. 6), (3, r), from actuator voltages (3, m)."""
    volts = constants.actuator_gain * v_act  # (3, m)
    return constants.actuator_constant[..., None] * jnp.einsum(
        "lmr,lm->lr", constants.actuator_matrix, volts
    )


def patch_deflection(constants: ModelConstants, q: Array) -> Array:
    """w at the patch centres, (3, m) (m)."""
    return jnp.einsum("lmr,lr->lm", constants.patch_shapes, q)


def tip_deflection(constants: ModelConstants, q: Array) -> Array:
    """w(L) of each link, (3,) (m)."""
    return jnp.einsum("lr,lr->l", constants.tip_shapes, q)


def modal_energy(constants: ModelConstants, state: PlantState) -> Array:
    """Per mode ω² q² + q̇² (per unit modal mass; twice the mode's energy / m_j), (3, r)."""
    return constants.omega**2 * state.q**2 + state.q_dot**2
