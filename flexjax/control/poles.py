"""Closed-loop poles of one link under linear feedback (continuous time, MODEL.md §6).

The sampled controller is modelled as continuous (T_c = 1e−4 s is 100× shorter than the
mode-1 period, and ~8× shorter than mode 5's), with ideal velocity and without
centrifugal softening. These poles define the default DVF and PPF gains: those that give
mode 1 of link 1 the damping ratio of paper-simulation EMC.
"""

from __future__ import annotations

import numpy as np

from flexjax.constants import ModelConstants
from flexjax.control.modal import ModalGains

__all__ = [
    "open_loop_matrices",
    "modal_state_matrix",
    "velocity_feedback_state_matrix",
    "ppf_state_matrix",
    "mode_damping",
    "match_damping",
]


def open_loop_matrices(constants: ModelConstants, link: int) -> dict[str, np.ndarray]:
    c = {k: np.asarray(getattr(constants, k), dtype=np.float64)[link] for k in (
        "omega", "zeta", "modal_mass", "sensor_matrix", "actuator_matrix")}  # fmt: skip
    c["sensor"] = float(np.asarray(constants.sensor_constant)[link]) * c["sensor_matrix"]  # (m, r)
    c["actuator"] = float(np.asarray(constants.actuator_constant)[link]) * c["actuator_matrix"]
    return c


def _state_matrix(c, stiffness_fb: np.ndarray, damping_fb: np.ndarray) -> np.ndarray:
    r = c["omega"].size
    inv_m = 1 / c["modal_mass"][:, None]
    stiffness = np.diag(c["omega"] ** 2) + inv_m * stiffness_fb
    damping = np.diag(2 * c["zeta"] * c["omega"]) + inv_m * damping_fb
    return np.block([[np.zeros((r, r)), np.eye(r)], [-stiffness, -damping]])


def modal_state_matrix(constants: ModelConstants, gains: ModalGains, link: int) -> np.ndarray:
    """A of ẋ = A x, x = (q, q̇) (2 r_sim), under modal feedback through filter/synthesizer."""
    c = open_loop_matrices(constants, link)
    w_s, w_a = np.asarray(gains.filter[link]), np.asarray(gains.synthesizer[link])
    m = np.asarray(gains.modal_mass[link])
    # F_u = A_aᵀ λ_a W_a diag(m g) W_s λ_s A_s q (and likewise for q̇)
    chain = lambda g: c["actuator"].T @ w_a @ np.diag(m * np.asarray(g[link])) @ w_s @ c["sensor"]  # noqa: E731
    return _state_matrix(c, chain(gains.g_q), chain(gains.g_v))


def velocity_feedback_state_matrix(constants: ModelConstants, gain: float, link: int) -> np.ndarray:
    """V_a = −g V̇_s on collocated pairs: F_u = −g λ_a λ_s A_aᵀ A_s q̇."""
    c = open_loop_matrices(constants, link)
    r = c["omega"].size
    return _state_matrix(c, np.zeros((r, r)), gain * c["actuator"].T @ c["sensor"])


def ppf_state_matrix(
    constants: ModelConstants, gain: float, r_ctrl: int, link: int, zeta_f: float
) -> np.ndarray:
    """x = (q, q̇, ξ, ξ̇): ξ̈ = −2ζ_f ω_f ξ̇ − ω_f² ξ + ω_f² W_s λ_s A_s q; F_u = λ_a A_aᵀ W_a (m ⊙ g ω_f² ξ)."""
    from flexjax.control.modal import modal_filter_matrix, synthesizer_matrix

    c = open_loop_matrices(constants, link)
    r = c["omega"].size
    w_s = np.asarray(modal_filter_matrix(constants, r_ctrl)[link])
    w_a = np.asarray(synthesizer_matrix(constants, r_ctrl)[link])
    omega_f = c["omega"][:r_ctrl]
    m = c["modal_mass"][:r_ctrl]
    a = np.zeros((2 * r + 2 * r_ctrl, 2 * r + 2 * r_ctrl))
    a[: 2 * r, : 2 * r] = _state_matrix(c, np.zeros((r, r)), np.zeros((r, r)))
    force_from_xi = c["actuator"].T @ w_a @ np.diag(m * gain * omega_f**2)  # (r, r_ctrl)
    a[r : 2 * r, 2 * r : 2 * r + r_ctrl] = force_from_xi / c["modal_mass"][:, None]
    xi, xi_dot = slice(2 * r, 2 * r + r_ctrl), slice(2 * r + r_ctrl, 2 * r + 2 * r_ctrl)
    a[xi, xi_dot] = np.eye(r_ctrl)
    a[xi_dot, xi] = -np.diag(omega_f**2)
    a[xi_dot, xi_dot] = -np.diag(2 * zeta_f * omega_f)
    a[xi_dot, :r] = np.diag(omega_f**2) @ w_s @ c["sensor"]
    return a


def mode_damping(state_matrix: np.ndarray, omega: float) -> float:
    """Damping ratio −Re λ / |λ| of the pole nearest the undamped mode i ω (upper half plane).
    An unstable nearest pole gives a negative ratio."""
    poles = np.linalg.eigvals(state_matrix)
    upper = poles[poles.imag > 0]
    pole = upper[np.argmin(np.abs(upper - 1j * omega))]
    return float(-pole.real / abs(pole))


def match_damping(
    damping_of_gain, target: float, start: float = 1e-6, iterations: int = 100
) -> float:
    """The smallest gain ≥ 0 at which `damping_of_gain` reaches `target`: the gain is
    doubled from `start` until the target is bracketed, then bisected. Raises if the
    damping peaks below the target (or the loop goes unstable first)."""
    if damping_of_gain(0.0) >= target:
        return 0.0
    lo, hi = 0.0, float(start)
    best = damping_of_gain(0.0)
    while damping_of_gain(hi) < target:
        current = damping_of_gain(hi)
        if current < best:  # past the peak of damping vs gain
            raise ValueError(
                f"damping peaks at {best:.4g} near gain {lo:.4g}, below the target {target!r}"
            )
        best, lo, hi = current, hi, 2 * hi
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if damping_of_gain(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)
