"""Pinned-free assumed modes and modal integrals (MODEL.md §3)."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from flexjax import LinkParams, ModalParams, PlantParams, model_constants
from flexjax.modes import exact_roots, modal_integrals, natural_frequencies, paper_roots, shape
from tests.flexjax._reference import (
    MODEL_EXACT_ROOTS,
    MODEL_G0,
    measured_omega,
    modal_integrals_closed_form,
    mode_shape,
    pinned_free_roots,
)

LINK = LinkParams()
L = LINK.length
RHO_A = LINK.mass / LINK.length


def _y(theta, x, derivative=0):
    """Library shape of one mode at a scalar x (for scipy.integrate.quad)."""
    return float(shape(np.atleast_1d(theta), np.atleast_1d(x), LINK, derivative)[0, 0])


def test_exact_roots_solve_tan_equals_tanh_and_match_model_md():
    """θ_j solve tan θ = tanh θ (brentq bracketing) and equal MODEL.md's printed values."""
    theta = exact_roots(5)
    np.testing.assert_allclose(theta, pinned_free_roots(5), rtol=1e-13)
    np.testing.assert_allclose(np.tan(theta) - np.tanh(theta), 0.0, atol=1e-12)
    np.testing.assert_allclose(theta, MODEL_EXACT_ROOTS, atol=1e-6)


def test_paper_roots_are_j_plus_quarter_pi():
    """Paper approximation θ_j = (j + 1/4)π, j = 1 … n."""
    np.testing.assert_allclose(
        paper_roots(4), [1.25 * np.pi, 2.25 * np.pi, 3.25 * np.pi, 4.25 * np.pi]
    )


@pytest.mark.parametrize("n", [0, -1])
def test_roots_reject_nonpositive_count(n):
    """Asking for no roots is an error that names the count."""
    for func in (exact_roots, paper_roots):
        with pytest.raises(ValueError, match=str(n)):
            func(n)


def test_shape_matches_eq2_closed_form():
    """Y_j and its derivatives 1–3 equal eq. (2) differentiated by hand."""
    theta = exact_roots(5)
    x = np.linspace(0.0, L, 41)
    for derivative in range(4):
        np.testing.assert_allclose(
            shape(theta, x, LINK, derivative),
            mode_shape(theta, x, LINK.mass, L, derivative),
            rtol=1e-12,
            atol=1e-12 * np.abs(mode_shape(theta, x, LINK.mass, L, derivative)).max(),
        )


def test_exact_roots_satisfy_pinned_free_boundary_conditions():
    """Y(0) = Y''(0) = 0 (pin), Y''(L) = Y'''(L) = 0 (free end) for the exact roots."""
    theta = exact_roots(5)
    ends = np.array([0.0, L])
    x = np.linspace(0, L, 201)
    for derivative, where in ((0, 0), (2, 0), (2, 1), (3, 1)):
        scale = np.abs(shape(theta, x, LINK, derivative)).max(axis=0)
        value = shape(theta, ends, LINK, derivative)[where]
        np.testing.assert_allclose(value / scale, 0.0, atol=1e-12, err_msg=f"Y^({derivative})")


def test_paper_roots_violate_free_end_shear_measurably():
    """With θ_j = (j + 1/4)π the shear Y'''(L) is not zero (while Y''(L) = 0 still holds).

    The approximation error of θ_j decays like e^(−2θ_j), so the violation is clear on
    modes 1–2 (about 5e−4 and 1e−6 of the shear scale, against ≤ 1e−12 for exact roots).
    """
    theta = paper_roots(5)
    x = np.linspace(0, L, 201)
    scale3 = np.abs(shape(theta, x, LINK, 3)).max(axis=0)
    scale2 = np.abs(shape(theta, x, LINK, 2)).max(axis=0)
    relative_shear = np.abs(shape(theta, np.array([L]), LINK, 3)[0]) / scale3
    assert relative_shear[0] > 1e-4, relative_shear
    assert relative_shear[1] > 1e-7, relative_shear
    np.testing.assert_allclose(shape(theta, np.array([L]), LINK, 2)[0] / scale2, 0.0, atol=1e-12)


def test_derivatives_match_finite_differences():
    """shape(derivative=k) equals the central difference of shape(derivative=k−1)."""
    theta = exact_roots(5)
    x = np.linspace(0.01, 0.19, 19)
    h = 1e-6
    for derivative in (1, 2, 3):
        fd = (
            shape(theta, x + h, LINK, derivative - 1) - shape(theta, x - h, LINK, derivative - 1)
        ) / (2 * h)
        exact = shape(theta, x, LINK, derivative)
        np.testing.assert_allclose(fd, exact, rtol=0, atol=1e-7 * np.abs(exact).max())


@pytest.mark.parametrize("i, j", [(0, 1), (0, 4), (1, 2), (2, 3), (3, 4)])
def test_exact_modes_are_mass_orthogonal(i, j):
    """∫ρ_A Y_i Y_j dx = 0 for i ≠ j (adaptive scipy quad, not the library's quadrature)."""
    theta = exact_roots(5)
    value, _ = quad(
        lambda x: RHO_A * _y(theta[i], x) * _y(theta[j], x), 0, L, epsabs=1e-13, limit=200
    )
    norm, _ = quad(lambda x: RHO_A * _y(theta[i], x) ** 2, 0, L, epsabs=1e-13, limit=200)
    assert abs(value) < 1e-10 * norm


def test_exact_modes_are_orthogonal_to_rigid_rotation():
    """∫ρ_A x Y_j dx = 0 (quad), so no mode is excited by rotation about the pin at constant speed."""
    theta = exact_roots(5)
    for th in theta:
        value, _ = quad(lambda x, th=th: RHO_A * x * _y(th, x), 0, L, epsabs=1e-14, limit=200)
        scale, _ = quad(lambda x, th=th: RHO_A * x * abs(_y(th, x)), 0, L, limit=200)
        assert abs(value) < 1e-10 * scale


@pytest.mark.parametrize("roots", [exact_roots, paper_roots])
def test_modal_integrals_match_closed_form_and_quad(roots):
    """Library Gauss–Legendre integrals equal closed forms and adaptive quadrature."""
    theta = roots(5)
    ints = modal_integrals(theta, LINK, 64)
    closed = modal_integrals_closed_form(theta, LINK.mass, L)
    for key in ("modal_mass", "g0", "g1", "curvature"):
        scale = np.abs(closed[key]).max() if key != "g1" else np.abs(closed["g0"]).max()
        np.testing.assert_allclose(ints[key], closed[key], rtol=0, atol=1e-11 * scale, err_msg=key)
    for j, th in enumerate(theta[:3]):
        m_quad, _ = quad(lambda x, th=th: RHO_A * _y(th, x) ** 2, 0, L, epsabs=1e-14)
        g0_quad, _ = quad(lambda x, th=th: RHO_A * _y(th, x), 0, L, epsabs=1e-14)
        k_quad, _ = quad(lambda x, th=th: _y(th, x, 2) ** 2, 0, L, epsrel=1e-13)
        np.testing.assert_allclose(ints["modal_mass"][j], m_quad, rtol=1e-11)
        np.testing.assert_allclose(ints["g0"][j], g0_quad, rtol=1e-10)
        np.testing.assert_allclose(ints["curvature"][j], k_quad, rtol=1e-10)


def test_modal_integrals_match_model_md_numbers(constants):
    """m_j = 5.000 and g0 = (−0.08685, 0.04686, −0.03249, …), g1 = 0 (MODEL.md §3)."""
    np.testing.assert_allclose(constants.modal_mass, 5.000, atol=5e-4)
    np.testing.assert_allclose(constants.g0[:, :3], np.broadcast_to(MODEL_G0, (3, 3)), atol=5e-6)
    assert np.all(np.abs(np.asarray(constants.g1)) < 1e-14)


def test_paper_roots_have_nonzero_rotation_coupling():
    """With the paper's approximate roots ∫ρ_A x Y_j ≠ 0: the closed form says so, and the
    library integrates it."""
    theta = paper_roots(5)
    closed = modal_integrals_closed_form(theta, LINK.mass, L)["g1"]
    assert abs(closed[0]) > 1e-6  # 9.3e-6 kg·m; the higher modes converge like e^(-2θ_j)
    np.testing.assert_allclose(modal_integrals(theta, LINK, 64)["g1"], closed, rtol=0, atol=1e-13)
    np.testing.assert_allclose(modal_integrals(theta, LINK, 64)["g1"][0], closed[0], rtol=1e-8)


def test_measured_frequencies_follow_model_md(constants):
    """ "measured": 92.5 Hz, 241.3 Hz, then ω_2 (θ_j/θ_2)²; ζ = (0.041, 0.013, 0.01, …)."""
    omega = measured_omega(pinned_free_roots(5))
    np.testing.assert_allclose(constants.omega, np.broadcast_to(omega, (3, 5)), rtol=1e-12)
    np.testing.assert_allclose(constants.zeta[0], [0.041, 0.013, 0.01, 0.01, 0.01])


def test_physical_frequencies_match_euler_bernoulli():
    """ "physical": ω_j = (θ_j/L)² √(EI/ρ_A) (Euler–Bernoulli pinned-free beam); f_1 ≈ 179 Hz."""
    modal = ModalParams(frequencies="physical")
    theta = exact_roots(5)
    omega, _ = natural_frequencies(modal, LINK, theta, modal_integrals(theta, LINK, 64))
    ei = 70e9 * 0.010 * 0.002**3 / 12
    expected = (pinned_free_roots(5) / L) ** 2 * math.sqrt(ei / RHO_A)
    np.testing.assert_allclose(omega, expected, rtol=1e-10)
    assert abs(omega[0] / (2 * np.pi) - 179.0) < 1.0
    built = model_constants(PlantParams(modal=modal))
    np.testing.assert_allclose(built.omega[1], expected, rtol=1e-10)


def test_paper_roots_preset_uses_paper_roots_in_frequencies():
    """With roots="paper", modes ≥ 3 scale with the paper's θ_j: ω_j = ω_2 (θ_j/θ_2)²."""
    built = model_constants(PlantParams(modal=ModalParams(roots="paper")))
    np.testing.assert_allclose(built.omega[0], measured_omega(paper_roots(5)), rtol=1e-12)
