"""Controllers (MODEL.md §5–§7, §10): IMSC/EMC/MIMSC, DVF, PPF, delay, noise, presets.

Every expected value is computed here from first principles, independently of the
library: LQR gains from `scipy.linalg.solve_continuous_are`, patch matrices and modal
masses from the closed forms of `_reference.py`, PZT constants from the numbers of
MODEL.md §5, filter/synthesizer matrices as pseudo-inverses of those, closed-loop poles
from state matrices assembled here, exact sampled-data poles from `scipy.linalg.expm`,
gradients from central finite differences.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from flexjax import (
    Drive,
    Geometry,
    ModalParams,
    PaperCircle,
    PatchParams,
    PlantParams,
    PlantState,
    model_constants,
    rigid_drive,
    rollout,
    sample_motion,
)
from flexjax.control import (
    PPF,
    ModalGains,
    OnlineEMC,
    VelocityFeedback,
    constant_voltage,
    delayed,
    delayed_init,
    emc_gains,
    emc_ratios,
    estimate_rate,
    imsc_gains,
    lowpass_coefficient,
    lqr_gains,
    modal_energies,
    modal_estimate,
    modal_feedback,
    modal_filter_matrix,
    no_control,
    online_emc,
    ppf,
    synthesizer_matrix,
    velocity_feedback,
)
from flexjax.control.estimation import RateEstimator
from flexjax.control.poles import modal_state_matrix
from flexjax.loop import Measurement, SensorNoise
from flexjax.metrics import Reference, find_divergence, rollout_metrics
from flexjax.presets import (
    CONTROLLERS,
    make_controller,
    paper_simulation_emc,
    uncontrolled_energies,
)
from tests.flexjax._reference import (
    measured_omega,
    modal_integrals_closed_form,
    mode_shape,
    patch_matrix_reference,
    pinned_free_roots,
    rollout_jit,
)

# --------------------------------------------------------------------------------------
# Independent model data (MODEL.md §3, §5, §6)
# --------------------------------------------------------------------------------------

LINK_MASS, LINK_LENGTH = 0.011, 0.200
CENTERS = (0.05, 0.10, 0.15)
SENSOR_LENGTH, ACTUATOR_LENGTH = 0.010, 0.030
E_P, D31, WIDTH, T_BEAM, T_PZT = 6.6e10, -180e-12, 0.010, 0.002, 0.0002
EPSILON_33 = 1700 * 8.8541878128e-12
LAMBDA_A = E_P * D31 * WIDTH * (T_BEAM + T_PZT) / 2
C_P = EPSILON_33 * WIDTH * SENSOR_LENGTH / T_PZT
LAMBDA_S = WIDTH * E_P * D31 * (T_BEAM + T_PZT) / 2 / C_P

THETA = pinned_free_roots(5)
A_S = patch_matrix_reference(THETA, CENTERS, SENSOR_LENGTH, LINK_MASS, LINK_LENGTH)  # (3, 5)
A_A = patch_matrix_reference(THETA, CENTERS, ACTUATOR_LENGTH, LINK_MASS, LINK_LENGTH)
MODAL_MASS = modal_integrals_closed_form(THETA, LINK_MASS, LINK_LENGTH)["modal_mass"]
OMEGA = measured_omega(THETA)
ZETA = np.array([0.041, 0.013, 0.01, 0.01, 0.01])
PATCH_SHAPES = mode_shape(THETA, CENTERS, LINK_MASS, LINK_LENGTH)  # (3, 5) Y_j(x_k)

SIM_WEIGHTING = 3.39e-3  # MODEL.md §6
T_C = 1e-4
N_STEPS = 300  # short drives: 30 ms


def are_gains(omega, weighting):
    """(g_q, g_v) of the LQR of ẍ + ω² x = u, Q = diag(ω², 1), R = λ, by SciPy's CARE."""
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    g_q, g_v = np.empty_like(omega), np.empty_like(omega)
    for index, w in np.ndenumerate(omega):
        a = np.array([[0.0, 1.0], [-(w**2), 0.0]])
        b = np.array([[0.0], [1.0]])
        p = scipy.linalg.solve_continuous_are(a, b, np.diag([w**2, 1.0]), np.array([[weighting]]))
        k = (b.T @ p)[0] / weighting
        g_q[index], g_v[index] = k
    return g_q, g_v


def filter_ref(r_ctrl, a_s=A_S):
    """W_s = pinv(A_s[:, :r]) / λ_s (eq. 16), (r, m)."""
    return np.linalg.pinv(a_s[:, :r_ctrl]) / LAMBDA_S


def synthesizer_ref(r_ctrl, a_a=A_A):
    """W_a = pinv(A_a[:, :r]ᵀ) / λ_a (eq. 19–20), (m, r)."""
    return np.linalg.pinv(a_a[:, :r_ctrl].T) / LAMBDA_A


def sensor_ref(q):
    """V_s = λ_s A_s q (eq. 15) for q (..., 3, r) → (..., 3, m)."""
    q = np.asarray(q)
    return LAMBDA_S * np.einsum("mr,...lr->...lm", A_S[:, : q.shape[-1]], q)


def modal_law_ref(g_q, g_v, q_hat, q_hat_dot, r_ctrl, mask=None):
    """V_a = W_a (m ⊙ f), f = −g_q q̂ − g_v q̂̇ (eq. 10, 19–20), per link (3, m)."""
    f = -np.asarray(g_q) * q_hat - np.asarray(g_v) * q_hat_dot
    if mask is not None:
        f = f * mask
    return np.einsum("mk,lk->lm", synthesizer_ref(r_ctrl), MODAL_MASS[:r_ctrl] * f)


def measurement(q, q_dot, t=0.0):
    q, q_dot = np.asarray(q, dtype=float), np.asarray(q_dot, dtype=float)
    return Measurement(
        t=jnp.asarray(t),
        v_sensor=jnp.asarray(sensor_ref(q)),
        v_sensor_rate=jnp.asarray(sensor_ref(q_dot)),
        q=jnp.asarray(q),
        q_dot=jnp.asarray(q_dot),
    )


def zero_drive(n=N_STEPS, r=5):
    zeros = jnp.zeros((n, 3, r))
    return Drive(dq=zeros, dv=zeros, beta_d_sq=jnp.zeros((n, 3)), since_stop=jnp.arange(n) * 1e-4)


def disturbance(seed=0, r=5):
    """A random initial modal state with every mode excited (about 20 µm deflection)."""
    rng = np.random.default_rng(seed)
    return PlantState(
        q=jnp.asarray(rng.normal(size=(3, r)) * 1e-6),
        q_dot=jnp.asarray(rng.normal(size=(3, r)) * 1e-3),
    )


def state_matrix(stiffness_fb, damping_fb, r=5):
    """ẋ = A x, x = (q, q̇), for m q̈ + m(2ζω q̇ + ω² q) = −K q − D q̇ (one link)."""
    inv_m = 1 / MODAL_MASS[:r, None]
    k = np.diag(OMEGA[:r] ** 2) + inv_m * stiffness_fb
    d = np.diag(2 * ZETA[:r] * OMEGA[:r]) + inv_m * damping_fb
    return np.block([[np.zeros((r, r)), np.eye(r)], [-k, -d]])


def modal_feedback_matrix(g_q, g_v, r_ctrl):
    """Closed loop of one link under modal feedback through W_s, W_a (r_sim = 5)."""

    def chain(g):
        w_s_a_s = filter_ref(r_ctrl) @ (LAMBDA_S * A_S)
        return (
            LAMBDA_A * A_A.T @ synthesizer_ref(r_ctrl) @ np.diag(MODAL_MASS[:r_ctrl] * g) @ w_s_a_s
        )

    return state_matrix(chain(np.asarray(g_q)), chain(np.asarray(g_v)))


def damping_near(a, omega):
    """−Re p / |p| of the upper-half-plane eigenvalue of `a` nearest i ω."""
    poles = np.linalg.eigvals(a)
    upper = poles[poles.imag > 0]
    pole = upper[np.argmin(np.abs(upper - 1j * omega))]
    return -pole.real / abs(pole)


# --------------------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def constants3():
    """r_sim = r_ctrl = m = 3: the modal filter is exact."""
    return model_constants(PlantParams(modal=ModalParams(r_sim=3, r_ctrl=3)))


@pytest.fixture(scope="module")
def circle_drive(constants):
    """The paper circle, shortened: one revolution, 50 ms rest (2510 plant steps)."""
    circle = PaperCircle(n_rev=1, rest=0.05)
    scenario = sample_motion(circle, Geometry(), constants.dt, constants.substeps)
    return rigid_drive(scenario, constants)


@pytest.fixture(scope="module")
def uncontrolled_q(constants, circle_drive):
    """Recorded q, q̇ (N, 3, 5) of the uncontrolled short paper circle."""
    result = rollout_jit(constants, circle_drive, no_control)
    return np.asarray(result.recorded.q), np.asarray(result.recorded.q_dot)


@pytest.fixture(scope="module")
def emc_ratios_here(uncontrolled_q):
    """c_ij of eq. (14) from the uncontrolled run, computed here (3, 3)."""
    q, q_dot = uncontrolled_q
    mix = filter_ref(3) @ (LAMBDA_S * A_S)  # (3, 5): q̂ = W_s λ_s A_s q
    q_hat = np.einsum("kr,nlr->nlk", mix, q)
    q_hat_dot = np.einsum("kr,nlr->nlk", mix, q_dot)
    energy = np.mean(OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2, axis=0)
    return (energy / energy[:, :1]) * (OMEGA[0] / OMEGA[:3])


def test_independent_constants_match_model_md(constants):
    """Sanity of this file's data: λ_a, λ_s and the library's plant agree with MODEL.md."""
    assert LAMBDA_A == pytest.approx(-1.3068e-4, rel=1e-4)
    assert LAMBDA_S == pytest.approx(-1.7364e4, rel=1e-4)
    np.testing.assert_allclose(constants.sensor_matrix[0], A_S, rtol=1e-9)
    np.testing.assert_allclose(constants.actuator_matrix[0], A_A, rtol=1e-9)
    np.testing.assert_allclose(constants.modal_mass[0], MODAL_MASS, rtol=1e-9)
    np.testing.assert_allclose(constants.omega[0], OMEGA, rtol=1e-12)


# --------------------------------------------------------------------------------------
# 1. IMSC gains = LQR
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("frequency_hz", [50.0, 92.5, 241.3, 1000.0])
def test_lqr_gains_equal_the_riccati_solution(frequency_hz):
    """lqr_gains = −K of SciPy's CARE for ẍ + ω²x = u, Q = diag(ω², 1), R = λ, over
    λ = 1e−5 … 1e−1 (vectorised over λ too)."""
    omega = 2 * math.pi * frequency_hz
    weightings = np.logspace(-5, -1, 9)
    for weighting in weightings:
        want_q, want_v = are_gains(omega, weighting)
        g_q, g_v = lqr_gains(jnp.asarray(omega), weighting)
        assert float(g_q) == pytest.approx(want_q[0], rel=1e-8)
        assert float(g_v) == pytest.approx(want_v[0], rel=1e-8)
    g_q, g_v = lqr_gains(jnp.full(weightings.shape, omega), jnp.asarray(weightings))
    want_q, want_v = zip(*(are_gains(omega, w) for w in weightings), strict=True)
    np.testing.assert_allclose(g_q, np.concatenate(want_q), rtol=1e-8)
    np.testing.assert_allclose(g_v, np.concatenate(want_v), rtol=1e-8)


def test_lqr_gains_at_the_simulation_weighting():
    """MODEL.md §6: λ = 3.39e−3 at 92.5 Hz gives g_v ≈ 24.3 and g_q ≈ 147.6 (to 0.2 %)."""
    g_q, g_v = lqr_gains(jnp.asarray(2 * math.pi * 92.5), SIM_WEIGHTING)
    assert float(g_v) == pytest.approx(24.3, rel=2e-3)
    assert float(g_q) == pytest.approx(147.6, rel=2e-3)


def test_imsc_gains_are_the_lqr_gains_of_every_controlled_mode(constants):
    gains = imsc_gains(constants, 3, SIM_WEIGHTING)
    want_q, want_v = are_gains(OMEGA[:3], SIM_WEIGHTING)
    for link in range(3):
        np.testing.assert_allclose(gains.g_q[link], want_q, rtol=1e-8)
        np.testing.assert_allclose(gains.g_v[link], want_v, rtol=1e-8)


# --------------------------------------------------------------------------------------
# 2. IMSC closed-loop poles (r_sim = r_ctrl = m = 3)
# --------------------------------------------------------------------------------------


def _predicted_poles(weighting):
    """Per mode, s² + (2ζω + g_v) s + (ω² + g_q) = 0: the upper root (3,)."""
    g_q, g_v = are_gains(OMEGA[:3], weighting)
    a = 2 * ZETA[:3] * OMEGA[:3] + g_v
    b = OMEGA[:3] ** 2 + g_q
    return (-a + np.sqrt(a * a - 4 * b + 0j)) / 2, g_q, g_v


@pytest.mark.parametrize("weighting", [SIM_WEIGHTING, 1e-4])
def test_imsc_state_matrix_poles_are_the_decoupled_closed_forms(constants3, weighting):
    """With an exact filter each mode is q̈ + (2ζω + g_v) q̇ + (ω² + g_q) q = 0: the
    eigenvalues of poles.modal_state_matrix are those roots, and each eigenvector lives
    on one mode (the loop decouples the modes)."""
    gains = imsc_gains(constants3, 3, weighting)
    upper, _, _ = _predicted_poles(weighting)
    want = np.sort_complex(np.concatenate([upper, upper.conj()]))
    for link in range(3):
        a = modal_state_matrix(constants3, gains, link)
        got, vectors = np.linalg.eig(a)
        np.testing.assert_allclose(np.sort_complex(got), want, rtol=1e-10)
        weight = np.abs(vectors[:3]) ** 2 + np.abs(vectors[3:]) ** 2  # (mode, eigenvector)
        assert np.all(weight.max(axis=0) > (1 - 1e-12) * weight.sum(axis=0))


def _discrete_poles(g_q, g_v, period=T_C):
    """Exact sampled-data poles of one mode under the held force −g_q q_n − g_v q̇_n."""
    out = []
    for j in range(3):
        a = np.array([[0.0, 1.0], [-(OMEGA[j] ** 2), -2 * ZETA[j] * OMEGA[j]]])
        augmented = np.zeros((3, 3))
        augmented[:2, :2], augmented[1, 2] = a, 1.0
        step = scipy.linalg.expm(augmented * period)
        phi, gamma = step[:2, :2], step[:2, 2:]
        z = np.linalg.eigvals(phi - gamma @ np.array([[g_q[j], g_v[j]]]))
        s = np.log(z.astype(complex)) / period
        out.append(s[np.argmax(s.imag)])
    return np.array(out)


def _fit_pole(x, period=T_C):
    """Pole of a sampled single damped sinusoid: least squares on the exact two-term
    recursion x_{n+1} = c1 x_n + c2 x_{n−1}, roots z of z² − c1 z − c2, s = log z / T."""
    (c1, c2), *_ = np.linalg.lstsq(np.stack([x[1:-1], x[:-2]], 1), x[2:], rcond=None)
    s = np.log(np.roots([1.0, -c1, -c2]).astype(complex)) / period
    return s[np.argmax(s.imag)]


@pytest.mark.parametrize("weighting", [SIM_WEIGHTING, 1e-4])
def test_imsc_free_decay_has_the_predicted_poles(constants3, weighting):
    """A simulated free decay (ideal velocity, T_c = 1e−4 s, link i starts in mode i)
    decays at the exact sampled-data pole (expm of the plant, held force) to 1e−9, and at
    the continuous prediction within the sampled-data error, measured ≤ 0.4 % in frequency
    and ≤ 0.6 % in decay rate at λ = 1e−4 (≤ 0.06 % and ≤ 0.35 % at λ = 3.39e−3).
    The other modes stay at rest (the loop decouples the modes)."""
    upper, g_q, g_v = _predicted_poles(weighting)
    gains = imsc_gains(constants3, 3, weighting)
    start = PlantState(q=jnp.eye(3) * 1e-6, q_dot=jnp.zeros((3, 3)))
    result = rollout_jit(constants3, zero_drive(600, 3), modal_feedback, gains, None, start)
    q = np.asarray(result.recorded.q)
    exact = _discrete_poles(g_q, g_v)
    for mode in range(3):
        measured = _fit_pole(q[:, mode, mode])
        assert abs(measured - exact[mode]) < 1e-9 * abs(exact[mode])
        assert measured.imag == pytest.approx(upper[mode].imag, rel=5e-3)
        assert measured.real == pytest.approx(upper[mode].real, rel=1e-2)
        others = np.delete(q[:, mode], mode, axis=-1)
        assert np.abs(others).max() < 1e-12 * np.abs(q[:, mode, mode]).max()


# --------------------------------------------------------------------------------------
# 3–4. Modal filter and synthesizer
# --------------------------------------------------------------------------------------


def test_modal_filter_recovers_q_exactly_when_square(constants3):
    """r_sim = r_ctrl = m = 3: q̂ = W_s V_s = q to round-off, for any q, on every link,
    through modal_filter_matrix and through modal_estimate (ideal velocity)."""
    rng = np.random.default_rng(1)
    q, q_dot = rng.normal(size=(3, 3)) * 1e-6, rng.normal(size=(3, 3)) * 1e-3
    w_s = np.asarray(modal_filter_matrix(constants3, 3))
    q_hat = np.einsum("lkm,lm->lk", w_s, sensor_ref(q))
    np.testing.assert_allclose(q_hat, q, rtol=0, atol=1e-12 * np.abs(q).max())
    gains = ModalGains.build(constants3, np.ones((3, 3)), np.ones((3, 3)))
    est_q, est_v, _ = modal_estimate(gains, None, measurement(q, q_dot))
    np.testing.assert_allclose(est_q, q, rtol=0, atol=1e-12 * np.abs(q).max())
    np.testing.assert_allclose(est_v, q_dot, rtol=0, atol=1e-12 * np.abs(q_dot).max())


def test_modal_filter_spillover_from_uncontrolled_modes(constants):
    """r_sim = 5 > r_ctrl = 3: modes 4–5 leak into q̂ with exactly W_s λ_s A_s[:, 3:] q[3:]."""
    rng = np.random.default_rng(2)
    q = rng.normal(size=(3, 5)) * 1e-6
    w_s = np.asarray(modal_filter_matrix(constants, 3))
    np.testing.assert_allclose(w_s, np.broadcast_to(filter_ref(3), w_s.shape), rtol=1e-9)
    error = np.einsum("lkm,lm->lk", w_s, sensor_ref(q)) - q[:, :3]
    want = np.einsum("km,mr,lr->lk", filter_ref(3), LAMBDA_S * A_S[:, 3:], q[:, 3:])
    assert np.abs(want).min() > 1e-3 * np.abs(q[:, 3:]).max()  # spillover is real
    np.testing.assert_allclose(error, want, rtol=1e-8, atol=1e-14)
    # Energy only in modes 4–5: q̂ is pure spillover.
    high = q.copy()
    high[:, :3] = 0.0
    q_hat = np.einsum("lkm,lm->lk", w_s, sensor_ref(high))
    np.testing.assert_allclose(q_hat, want, rtol=1e-8, atol=1e-14)


def test_synthesizer_gives_the_requested_forces_with_minimum_norm(constants):
    """λ_a A_a[:, :r]ᵀ W_a F = F link-wise, and W_a F is the minimum-norm solution:
    equal to np.linalg.lstsq's (minimum-norm for an underdetermined system) and to
    pinv; adding any null-space voltage keeps F and increases the norm."""
    rng = np.random.default_rng(3)
    for r_ctrl in (3, 2, 1):
        w_a = np.asarray(synthesizer_matrix(constants, r_ctrl))
        forces = rng.normal(size=(3, r_ctrl)) * 1e-3
        volts = np.einsum("lmk,lk->lm", w_a, forces)
        a_t = LAMBDA_A * A_A[:, :r_ctrl].T  # (r, m)
        for link in range(3):
            np.testing.assert_allclose(a_t @ volts[link], forces[link], rtol=1e-10)
            least, *_ = np.linalg.lstsq(a_t, forces[link], rcond=None)
            np.testing.assert_allclose(volts[link], least, rtol=1e-10)
            np.testing.assert_allclose(volts[link], np.linalg.pinv(a_t) @ forces[link], rtol=1e-10)
            null = scipy.linalg.null_space(a_t)
            if null.size:
                other = volts[link] + null @ rng.normal(size=null.shape[1])
                np.testing.assert_allclose(a_t @ other, forces[link], rtol=1e-8)
                assert np.linalg.norm(other) > np.linalg.norm(volts[link])


def test_synthesizer_and_filter_with_four_patches():
    """m = 4 > r_ctrl = 3 (a non-square case of both pseudo-inverses)."""
    centers = (0.03, 0.07, 0.11, 0.16)
    params = PlantParams(patches=PatchParams(centers=centers))
    constants4 = model_constants(params)
    a_s = patch_matrix_reference(THETA, centers, SENSOR_LENGTH, LINK_MASS, LINK_LENGTH)
    a_a = patch_matrix_reference(THETA, centers, ACTUATOR_LENGTH, LINK_MASS, LINK_LENGTH)
    w_a = np.asarray(synthesizer_matrix(constants4, 3))[2]
    w_s = np.asarray(modal_filter_matrix(constants4, 3))[2]
    np.testing.assert_allclose(w_a, synthesizer_ref(3, a_a), rtol=1e-9)
    np.testing.assert_allclose(w_s, filter_ref(3, a_s), rtol=1e-9)
    force = np.array([1e-3, -2e-3, 5e-4])
    least, *_ = np.linalg.lstsq(LAMBDA_A * a_a[:, :3].T, force, rcond=None)
    np.testing.assert_allclose(w_a @ force, least, rtol=1e-9)


# --------------------------------------------------------------------------------------
# 5. EMC ratios (eq. 14)
# --------------------------------------------------------------------------------------


def test_modal_energies_and_ratios_on_synthetic_estimates():
    """E_ij = mean_t(ω_ij² q̂_ij² + q̂̇_ij²), c_ij = (E_ij/E_i1)(ω_i1/ω_ij), per link."""
    rng = np.random.default_rng(4)
    n = 200
    omega = OMEGA[:3] * np.array([[1.0], [1.05], [0.95]])  # links differ
    q_hat = rng.normal(size=(n, 3, 3)) * np.array([1e-6, 3e-7, 1e-7])
    q_hat_dot = rng.normal(size=(n, 3, 3)) * np.array([5e-4, 3e-4, 2e-4])
    energy = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            energy[i, j] = (
                sum(
                    omega[i, j] ** 2 * q_hat[t, i, j] ** 2 + q_hat_dot[t, i, j] ** 2
                    for t in range(n)
                )
                / n
            )
    got = modal_energies(jnp.asarray(q_hat), jnp.asarray(q_hat_dot), jnp.asarray(omega))
    np.testing.assert_allclose(got, energy, rtol=1e-12)
    ratios = emc_ratios(jnp.asarray(energy), jnp.asarray(omega))
    want = np.array(
        [
            [energy[i, j] / energy[i, 0] * omega[i, 0] / omega[i, j] for j in range(3)]
            for i in range(3)
        ]
    )
    np.testing.assert_allclose(ratios, want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(ratios)[:, 0], 1.0, rtol=0, atol=0)


def test_uncontrolled_energies_of_the_paper_circle(constants, circle_drive, uncontrolled_q):
    """uncontrolled_energies = the means of ω² q̂² + q̂̇² recomputed here from a no-control
    rollout's q, q̇ with this file's W_s and A_s (q̂ = W_s λ_s A_s q)."""
    q, q_dot = uncontrolled_q
    mix = filter_ref(3) @ (LAMBDA_S * A_S)
    q_hat = np.einsum("kr,nlr->nlk", mix, q)
    q_hat_dot = np.einsum("kr,nlr->nlk", mix, q_dot)
    want = np.mean(OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2, axis=0)
    got = np.asarray(uncontrolled_energies(constants, circle_drive, 3))
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_paper_simulation_emc_ratios_and_gains(constants, circle_drive, emc_ratios_here):
    """paper_simulation_emc: ratios from eq. (14) (recomputed here), gains = LQR mode-1
    gains × ratios. The mode-2 ratio lies near MODEL.md §10.6's prototype figure of about
    0.11 at t_ramp = 1 ms (a prototype value, measured there on the full 5-revolution
    circle; here one revolution and a 50 ms rest): a generous band 0.07–0.16. The
    mode-3 ratio is an order of magnitude smaller."""
    gains, ratios = paper_simulation_emc(constants, circle_drive)
    np.testing.assert_allclose(ratios, emc_ratios_here, rtol=1e-9)
    g_q1, g_v1 = are_gains(OMEGA[0], SIM_WEIGHTING)
    np.testing.assert_allclose(gains.g_q, g_q1 * emc_ratios_here, rtol=1e-8)
    np.testing.assert_allclose(gains.g_v, g_v1 * emc_ratios_here, rtol=1e-8)
    mode2 = np.asarray(ratios)[:, 1]
    assert np.all((mode2 > 0.07) & (mode2 < 0.16)), mode2
    assert np.all(np.asarray(ratios)[:, 2] < 0.5 * mode2)


# --------------------------------------------------------------------------------------
# 6. MIMSC
# --------------------------------------------------------------------------------------


def _mimsc_case(seed=5):
    """q (3, 5), q̇ (3, 5) whose dominant controlled mode is mode (link + 1) on each link."""
    rng = np.random.default_rng(seed)
    scale = np.full((3, 5), 0.2)
    scale[np.arange(3), np.arange(3)] = 1.0
    q = rng.normal(size=(3, 5)) * 1e-6 * scale / OMEGA * OMEGA[0]
    q_dot = rng.normal(size=(3, 5)) * 1e-3 * scale / OMEGA * OMEGA[0]
    return q, q_dot


def test_mimsc_controls_only_the_mode_of_highest_energy(constants):
    """selection="max_energy": V = W_a (m ⊙ f) with f = −g_q q̂ − g_v q̂̇ kept only in the
    argmax over modes of ω² q̂² + q̂̇² (per link), computed here; with modes 4–5 moving
    (spillover into q̂) and different argmax modes on the three links."""
    rng = np.random.default_rng(6)
    g_q, g_v = rng.uniform(100, 1000, (3, 3)), rng.uniform(10, 50, (3, 3))
    gains = ModalGains.build(constants, g_q, g_v, selection="max_energy")
    for seed in (5, 7, 8):
        q, q_dot = _mimsc_case(seed)
        mix = filter_ref(3) @ (LAMBDA_S * A_S)
        q_hat, q_hat_dot = q @ mix.T, q_dot @ mix.T
        energy = OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2
        chosen = np.argmax(energy, axis=-1)
        mask = np.eye(3)[chosen]
        want = modal_law_ref(g_q, g_v, q_hat, q_hat_dot, 3, mask)
        volts, _ = modal_feedback(gains, None, measurement(q, q_dot))
        np.testing.assert_allclose(volts, want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
        if seed == 5:
            np.testing.assert_array_equal(chosen, [0, 1, 2])
        # The selection matters: IMSC (all modes) commands different voltages.
        everything = modal_law_ref(g_q, g_v, q_hat, q_hat_dot, 3)
        assert np.abs(everything - want).max() > 1e-3 * np.abs(want).max()


def test_make_controller_mimsc_is_lqr_with_max_energy_selection(constants, circle_drive):
    setup = make_controller("mimsc", constants, circle_drive)
    g_q, g_v = are_gains(OMEGA[:3], SIM_WEIGHTING)
    q, q_dot = _mimsc_case(5)
    mix = filter_ref(3) @ (LAMBDA_S * A_S)
    q_hat, q_hat_dot = q @ mix.T, q_dot @ mix.T
    mask = np.eye(3)[np.argmax(OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2, axis=-1)]
    want = modal_law_ref(g_q, g_v, q_hat, q_hat_dot, 3, mask)
    volts, _ = setup.controller(setup.params, setup.state, measurement(q, q_dot))
    np.testing.assert_allclose(volts, want, rtol=1e-8, atol=1e-12 * np.abs(want).max())


def test_online_emc_follows_its_running_energies(constants):
    """online_emc over a sequence of constructed measurements: E_k = E_{k−1} +
    α (ω² q̂² + q̂̇² − E_{k−1}), α = 1 − exp(−T_c / window), c = (E / E_1)(ω_1 / ω) with
    c_1 = 1, and V = W_a (m ⊙ (−c g_q1 q̂ − c g_v1 q̂̇)), all computed here."""
    window = 0.002
    g_q1, g_v1 = are_gains(OMEGA[0], SIM_WEIGHTING)
    params = OnlineEMC.build(imsc_gains(constants, 3, SIM_WEIGHTING), window_s=window)
    alpha = 1 - math.exp(-T_C / window)
    rng = np.random.default_rng(21)
    mix = filter_ref(3) @ (LAMBDA_S * A_S)
    state, energy = params.init_state(), np.zeros((3, 3))
    for k in range(6):
        q, q_dot = rng.normal(size=(3, 5)) * 1e-6, rng.normal(size=(3, 5)) * 1e-3
        q_hat, q_hat_dot = q @ mix.T, q_dot @ mix.T
        energy = energy + alpha * (OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2 - energy)
        ratios = energy / energy[:, :1] * OMEGA[0] / OMEGA[:3]
        want = modal_law_ref(g_q1 * ratios, g_v1 * ratios, q_hat, q_hat_dot, 3)
        volts, state = online_emc(params, state, measurement(q, q_dot, k * T_C))
        np.testing.assert_allclose(state.energy, energy, rtol=1e-10)
        np.testing.assert_allclose(volts, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())


def test_ppf_filter_is_the_exact_step_response_and_feeds_back_positively(constants):
    """PPF with a constant measurement: ξ_k is the closed-form step response of
    ξ̈ + 2ζ_f ω_f ξ̇ + ω_f² ξ = ω_f² q̂ at t = k T_c (ζ_f = 0.3, ω_f = ω_j), and the voltages
    are W_a (m ⊙ g ω_f² ξ_k) (positive feedback on the filter state held at the sample)."""
    rng = np.random.default_rng(22)
    gain = rng.uniform(0.01, 0.2, (3, 3))
    params = PPF.build(constants, gain, 3)
    q = rng.normal(size=(3, 5)) * 1e-6
    q_hat = q @ (filter_ref(3) @ (LAMBDA_S * A_S)).T
    w, zeta = OMEGA[:3], 0.3
    w_d = w * math.sqrt(1 - zeta**2)
    state = params.init_state()
    for k in range(12):
        t = k * T_C
        decay = np.exp(-zeta * w * t)
        xi = q_hat * (1 - decay * (np.cos(w_d * t) + zeta * w / w_d * np.sin(w_d * t)))
        xi_dot = q_hat * w**2 / w_d * decay * np.sin(w_d * t)
        np.testing.assert_allclose(state.xi, xi, rtol=0, atol=1e-10 * np.abs(q_hat).max())
        np.testing.assert_allclose(
            state.xi_dot, xi_dot, rtol=0, atol=1e-10 * np.abs(q_hat * w).max()
        )
        volts, state = ppf(params, state, measurement(q, np.zeros((3, 5)), t))
        want = np.einsum("mk,lk->lm", synthesizer_ref(3), MODAL_MASS[:3] * gain * w**2 * xi)
        np.testing.assert_allclose(volts, want, rtol=0, atol=1e-10 * (np.abs(want).max() + 1e-30))


def test_velocity_feedback_law(constants):
    """DVF: V_a = −g V̇_s per pair ("ideal" reads the exact rate λ_s A_s q̇)."""
    rng = np.random.default_rng(23)
    gain = rng.uniform(0, 1e-3, (3, 3))
    q, q_dot = rng.normal(size=(3, 5)) * 1e-6, rng.normal(size=(3, 5)) * 1e-3
    volts, state = velocity_feedback(
        VelocityFeedback.build(constants, gain), None, measurement(q, q_dot)
    )
    np.testing.assert_allclose(volts, -gain * sensor_ref(q_dot), rtol=1e-12)
    assert state is None


# --------------------------------------------------------------------------------------
# 7. Saturation
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("limit", [None, 37.5])
def test_saturation_bounds_every_voltage(limit):
    """Huge modal gains saturate; every recorded v_act satisfies |v_act| ≤ v_saturation
    (150 V default, or a custom limit), and the limit is reached. A constant 10 kV
    command acts on the plant exactly as a command at the limit."""
    params = PlantParams() if limit is None else PlantParams(v_saturation=limit)
    bound = 150.0 if limit is None else limit
    constants = model_constants(params)
    gains = ModalGains.build(constants, np.full((3, 3), 1e9), np.full((3, 3), 1e6))
    result = rollout_jit(constants, zero_drive(), modal_feedback, gains, None, disturbance(9))
    v = np.asarray(result.recorded.v_act)
    assert np.all(np.isfinite(v))
    assert np.abs(v).max() <= bound
    assert np.abs(v).max() == bound
    assert np.mean(np.abs(v) == bound) > 0.5
    command = jnp.asarray([[1e4, -1e4, 3e3], [-1e4, 1e4, 2e3], [5e3, 0.5 * bound, -5e3]])
    clipped = jnp.clip(command, -bound, bound)
    big = rollout_jit(constants, zero_drive(), constant_voltage, command, None, disturbance(9))
    at = rollout_jit(constants, zero_drive(), constant_voltage, clipped, None, disturbance(9))
    np.testing.assert_array_equal(big.recorded.v_act, np.broadcast_to(clipped, (N_STEPS, 3, 3)))
    np.testing.assert_array_equal(big.recorded.q, at.recorded.q)


# --------------------------------------------------------------------------------------
# 8. Differentiability
# --------------------------------------------------------------------------------------


def _gradient_check(loss, theta, seed, rel=1e-5, h=1e-4, coordinates=()):
    """jax.grad of `loss` at the pytree `theta` against central differences along a
    random relative direction (δθ = θ ⊙ u) and along chosen coordinates."""
    loss = jax.jit(loss)
    grad = jax.jit(jax.grad(loss))(theta)
    leaves, treedef = jax.tree.flatten(theta)
    grad_leaves = jax.tree.leaves(grad)
    assert all(np.all(np.isfinite(g)) for g in grad_leaves)
    assert max(float(jnp.abs(g).max()) for g in grad_leaves) > 0
    rng = np.random.default_rng(seed)
    direction = [np.asarray(x) * rng.normal(size=np.shape(x)) for x in leaves]

    def along(d):
        plus = treedef.unflatten([x + h * dx for x, dx in zip(leaves, d, strict=True)])
        minus = treedef.unflatten([x - h * dx for x, dx in zip(leaves, d, strict=True)])
        fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
        exact = sum(float(jnp.sum(g * dx)) for g, dx in zip(grad_leaves, d, strict=True))
        return fd, exact

    fd, exact = along(direction)
    assert fd == pytest.approx(exact, rel=rel)
    for leaf, index in coordinates:
        d = [np.zeros(np.shape(x)) for x in leaves]
        d[leaf][index] = float(np.asarray(leaves[leaf])[index])
        fd, exact = along(d)
        assert fd == pytest.approx(exact, rel=rel)
    return grad


def _deflection_loss(constants, controller, build, n=N_STEPS, seed=10):
    """θ ↦ Σ (w_patch / 1 µm)² over a short free decay from a random disturbance."""
    drive, start = zero_drive(n), disturbance(seed)

    def loss(theta):
        params, state = build(theta)
        result = rollout(constants, drive, controller, params, state, start)
        return jnp.sum((result.recorded.w_patch / 1e-6) ** 2)

    return loss


@pytest.mark.parametrize("velocity", ["ideal", "estimated"])
def test_gradient_of_imsc_gains(constants, velocity):
    base = imsc_gains(constants, 3, SIM_WEIGHTING, velocity=velocity)

    def build(theta):
        params = base.replace(g_q=theta[0], g_v=theta[1])
        return params, params.init_state()

    loss = _deflection_loss(constants, modal_feedback, build)
    _gradient_check(loss, (base.g_q, base.g_v), 11, coordinates=((0, (0, 0)), (1, (1, 1))))


def test_gradient_of_emc_mode1_gains(constants, emc_ratios_here):
    """EMC: θ = mode-1 gains (3,) each, ratios fixed; emc_gains rebuilt inside the loss."""
    ratios = jnp.asarray(emc_ratios_here)

    def build(theta):
        return emc_gains(constants, ratios, mode1_gains=theta), None

    g_q1, g_v1 = are_gains(np.full(3, OMEGA[0]), SIM_WEIGHTING)
    loss = _deflection_loss(constants, modal_feedback, build)
    _gradient_check(loss, (jnp.asarray(g_q1), jnp.asarray(g_v1)), 12, coordinates=((1, (2,)),))


def test_gradient_of_online_emc(constants):
    base = imsc_gains(constants, 3, SIM_WEIGHTING)

    def build(theta):
        params = OnlineEMC.build(base.replace(g_q=theta[0], g_v=theta[1]), window_s=0.01)
        return params, params.init_state()

    loss = _deflection_loss(constants, online_emc, build)
    theta = (base.g_q[:, :1] * jnp.ones((3, 3)), base.g_v[:, :1] * jnp.ones((3, 3)))
    _gradient_check(loss, theta, 13, coordinates=((0, (1, 0)), (1, (0, 0))))


@pytest.mark.parametrize("velocity", ["ideal", "estimated"])
def test_gradient_of_velocity_feedback_gain(constants, velocity):
    base = VelocityFeedback.build(constants, 2e-4, velocity=velocity)

    def build(theta):
        params = base.replace(gain=theta)
        return params, params.init_state()

    loss = _deflection_loss(constants, velocity_feedback, build)
    _gradient_check(loss, base.gain, 14, coordinates=((0, (0, 1)),))


def test_gradient_of_ppf_gain(constants):
    base = PPF.build(constants, 0.05, 3)

    def build(theta):
        return base.replace(gain=theta), base.init_state()

    loss = _deflection_loss(constants, ppf, build)
    _gradient_check(loss, base.gain, 15, coordinates=((0, (2, 0)),))


def test_gradient_of_mimsc_between_switches(constants):
    """MIMSC's mode choice is piecewise constant in the gains. The gradient is checked
    against central differences with a perturbation (relative 1e−6) too small to change
    any choice: the argmax sequence, recomputed here from the recorded sensor voltages
    and q̇ with this file's W_s, is identical in the three runs."""
    base = imsc_gains(constants, 3, SIM_WEIGHTING).replace(selection="max_energy")
    drive, start = zero_drive(), disturbance(16)

    def run(theta):
        params = base.replace(g_q=theta[0], g_v=theta[1])
        return rollout(constants, drive, modal_feedback, params, None, start).recorded

    run_jit = jax.jit(run)

    def loss(theta):
        return jnp.sum((run(theta).w_patch / 1e-6) ** 2)

    def choices(theta, h):
        rec = run_jit(tuple(x * (1 + h) for x in theta))
        q_hat = np.einsum("km,nlm->nlk", filter_ref(3), np.asarray(rec.v_sensor))
        mix = filter_ref(3) @ (LAMBDA_S * A_S)
        q_hat_dot = np.einsum("kr,nlr->nlk", mix, np.asarray(rec.q_dot))
        return np.argmax(OMEGA[:3] ** 2 * q_hat**2 + q_hat_dot**2, axis=-1)

    theta = (base.g_q, base.g_v)
    h = 1e-6
    reference = choices(theta, 0.0)
    assert len(np.unique(reference)) > 1  # the choice does switch during the run
    for sign in (1, -1):
        np.testing.assert_array_equal(choices(theta, sign * h), reference)
    grad = jax.jit(jax.grad(loss))(theta)
    fd = (
        float(loss(tuple(x * (1 + h) for x in theta)))
        - float(loss(tuple(x * (1 - h) for x in theta)))
    ) / (2 * h)
    exact = float(jnp.sum(grad[0] * theta[0]) + jnp.sum(grad[1] * theta[1]))
    assert np.isfinite(exact) and exact != 0
    assert fd == pytest.approx(exact, rel=1e-5)


# --------------------------------------------------------------------------------------
# 9. Estimated velocity
# --------------------------------------------------------------------------------------


def _expected_rate_gain(frequency_hz, cutoff_hz=2000.0, period=T_C):
    """Complex gain of the backward difference (1 − z⁻¹)/T followed by the low-pass
    y_n = y_{n−1} + a (x_n − y_{n−1}), a = 1 − exp(−2π f_c T) (the documented recurrence),
    at z = e^{iωT}, relative to the exact derivative iω."""
    w = 2 * math.pi * frequency_hz
    a = 1 - math.exp(-2 * math.pi * cutoff_hz * period)
    z = np.exp(1j * w * period)
    return a / (1 - (1 - a) / z) * (1 - 1 / z) / period / (1j * w)


def test_lowpass_coefficient_closed_form_and_nyquist():
    assert lowpass_coefficient(2000.0, 1e-4) == pytest.approx(1 - math.exp(-0.4 * math.pi))
    for bad in (6000.0, 5000.0, 0.0, -10.0, math.inf, math.nan):
        with pytest.raises(ValueError, match=f"cutoff {bad!r}"):
            lowpass_coefficient(bad, 1e-4)
    with pytest.raises(ValueError, match="6000"):
        lowpass_coefficient(6000.0, 1e-4)


@pytest.mark.parametrize("frequency_hz", [92.5, 241.3, 1000.0])
def test_estimated_rate_of_a_sampled_sinusoid(frequency_hz):
    """estimate_rate on x_n = sin(ω n T): after the start transient, y_n = Im(G iω e^{iωnT})
    with G the exact z-domain gain (to 1e−9). Against continuous models: the amplitude is
    that of a first-order low-pass at f_c, |G| = 1/√(1 + (ω/ω_c)²), within 0.2 % up to
    1 kHz (the backward difference's sinc(ωT/2) and the discrete filter's gain cancel
    to second order); the phase lies within half a sample (ωT/2) of "low-pass at f_c plus
    the half-sample delay of the backward difference", −atan(ω/ω_c) − ωT/2. (It is
    −atan(ω τ) − ωT/2 with τ = T/(e^{ω_c T} − 1) ≈ 1/ω_c − T/2: the current-sample
    update of the filter cancels most of the half-sample delay.)"""
    n = 400
    w = 2 * math.pi * frequency_hz
    t = np.arange(n) * T_C
    a = lowpass_coefficient(2000.0, T_C)

    def step(state, x):
        rate, state = estimate_rate(x, state, T_C, a)
        return state, rate

    _, rates = jax.lax.scan(step, RateEstimator.zeros(()), jnp.asarray(np.sin(w * t)))
    gain = _expected_rate_gain(frequency_hz)
    want = np.imag(gain * 1j * w * np.exp(1j * w * t))
    settled = slice(60, None)  # (1 − a)^60 ≈ 1e−33
    np.testing.assert_allclose(np.asarray(rates)[settled], want[settled], rtol=0, atol=1e-9 * w)
    assert float(rates[0]) == 0.0  # no predecessor at the first sample
    w_c = 2 * math.pi * 2000.0
    assert abs(gain) == pytest.approx(1 / math.sqrt(1 + (w / w_c) ** 2), rel=2e-3)
    brief_phase = -math.atan(w / w_c) - w * T_C / 2
    assert abs(np.angle(gain) - brief_phase) <= w * T_C / 2
    tau = T_C / math.expm1(w_c * T_C)
    phase = -math.atan(w * tau) - w * T_C / 2  # agrees to third order in ωT
    assert np.angle(gain) == pytest.approx(phase, abs=0.2 * (w * T_C) ** 3)


def test_modal_estimated_velocity_follows_the_rate_filter(constants3):
    """ModalGains(velocity="estimated"): q̂̇ of a mode-2 sinusoid on link 2 is the filtered
    backward difference of q̂ = q (exact filter), with the gain computed here."""
    f, amplitude = 241.3, 1e-6
    w = 2 * math.pi * f
    gains = ModalGains.build(constants3, np.ones((3, 3)), np.ones((3, 3)), velocity="estimated")
    state = gains.init_state()
    rates = []
    for k in range(120):
        q = np.zeros((3, 3))
        q[1, 1] = amplitude * math.sin(w * k * T_C)
        _, q_hat_dot, state = modal_estimate(gains, state, measurement(q, np.zeros((3, 3))))
        rates.append(np.asarray(q_hat_dot))
    rates = np.array(rates)
    t = np.arange(120) * T_C
    want = amplitude * np.imag(_expected_rate_gain(f) * 1j * w * np.exp(1j * w * t))
    np.testing.assert_allclose(rates[60:, 1, 1], want[60:], rtol=0, atol=1e-9 * amplitude * w)
    others = rates.copy()
    others[:, 1, 1] = 0.0
    assert np.abs(others).max() < 1e-9 * amplitude * w


def test_estimated_velocity_rejects_cutoff_above_nyquist(constants):
    for build in (
        lambda: ModalGains.build(
            constants, np.ones((3, 3)), np.ones((3, 3)), velocity="estimated", cutoff_hz=6000.0
        ),
        lambda: VelocityFeedback.build(constants, 1e-4, velocity="estimated", cutoff_hz=6000.0),
    ):
        with pytest.raises(ValueError, match="6000"):
            build()


# --------------------------------------------------------------------------------------
# 10. Sensor noise
# --------------------------------------------------------------------------------------


def test_sensor_noise_reproducible_and_of_the_given_sigma(constants):
    """Same key → identical runs; another key → different; v_sensor minus the noiseless
    λ_s A_s q (from the recorded q, this file's A_s) has sample std ≈ σ and mean ≈ 0,
    under estimated-velocity feedback (the noise reaches the loop) and without control
    (the plant is then the noiseless one, so the difference is the noise itself)."""
    sigma = 0.05
    gains = imsc_gains(constants, 3, SIM_WEIGHTING, velocity="estimated")
    drive, start = zero_drive(), disturbance(17)

    def run(controller, params, state, key):
        noise = None if key is None else SensorNoise(jnp.asarray(sigma), jax.random.key(key))
        return rollout_jit(constants, drive, controller, params, state, start, noise=noise).recorded

    a = run(modal_feedback, gains, gains.init_state(), 1)
    b = run(modal_feedback, gains, gains.init_state(), 1)
    c = run(modal_feedback, gains, gains.init_state(), 2)
    clean = run(modal_feedback, gains, gains.init_state(), None)
    for name in ("v_sensor", "v_act", "q"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert np.abs(np.asarray(getattr(a, name)) - np.asarray(getattr(c, name))).max() > 0
    # Noiseless: the recorded v_sensor is λ_s A_s q.
    scale = np.abs(np.asarray(clean.v_sensor)).max()
    np.testing.assert_allclose(clean.v_sensor, sensor_ref(clean.q), rtol=0, atol=1e-10 * scale)
    n = np.asarray(a.v_sensor).size
    for rec in (a, c):
        residual = np.asarray(rec.v_sensor) - sensor_ref(rec.q)
        assert residual.std() == pytest.approx(sigma, rel=4 / math.sqrt(2 * n))
        assert abs(residual.mean()) < 4 * sigma / math.sqrt(n)
    open_noisy = run(no_control, None, None, 3)
    open_clean = run(no_control, None, None, None)
    np.testing.assert_array_equal(open_noisy.q, open_clean.q)
    difference = np.asarray(open_noisy.v_sensor) - np.asarray(open_clean.v_sensor)
    assert difference.std() == pytest.approx(sigma, rel=4 / math.sqrt(2 * n))


# --------------------------------------------------------------------------------------
# 11. Delay
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_delay", [1, 4])
def test_delayed_constant_voltage(constants, n_delay):
    """0 V for the first n_delay samples, then the command."""
    command = jnp.asarray([[10.0, -20.0, 30.0], [1.0, 2.0, 3.0], [-5.0, 0.0, 5.0]])
    state = delayed_init(None, n_delay, 3)
    result = rollout_jit(constants, zero_drive(50), delayed(constant_voltage), command, state)
    v = np.asarray(result.recorded.v_act)
    np.testing.assert_array_equal(v[:n_delay], 0.0)
    np.testing.assert_array_equal(v[n_delay:], np.broadcast_to(command, (50 - n_delay, 3, 3)))


def test_delayed_modal_feedback_applies_the_command_n_samples_late(constants):
    """v_act[k] of delayed(modal_feedback) equals the modal law (computed here, W_a, W_s,
    gains from SciPy's CARE) on the run's own measurements at sample k − n, clipped to
    ±150 V; 0 V before. (This 0.3 ms delay destabilises the IMSC loop through its
    spillover into modes 4–5: the commands grow past the limit by the end of the run.)"""
    n_delay = 3
    gains = imsc_gains(constants, 3, SIM_WEIGHTING)
    state = delayed_init(gains.init_state(), n_delay, 3)
    result = rollout_jit(
        constants, zero_drive(), delayed(modal_feedback), gains, state, disturbance(18)
    )
    rec = result.recorded
    q_hat = np.einsum("km,nlm->nlk", filter_ref(3), np.asarray(rec.v_sensor))
    q_hat_dot = np.einsum("km,nlm->nlk", filter_ref(3), sensor_ref(rec.q_dot))
    g_q, g_v = are_gains(OMEGA[:3], SIM_WEIGHTING)
    f = -g_q * q_hat - g_v * q_hat_dot
    commands = np.einsum("mk,nlk->nlm", synthesizer_ref(3), MODAL_MASS[:3] * f)
    held = np.clip(commands, -150.0, 150.0)  # the amplifier limit acts after the delay
    v = np.asarray(rec.v_act)
    np.testing.assert_array_equal(v[:n_delay], 0.0)
    np.testing.assert_allclose(v[n_delay:], held[:-n_delay], rtol=0, atol=1e-9 * np.abs(held).max())
    # The queue holds the last n commands at the end.
    np.testing.assert_allclose(
        result.controller_state.queue,
        commands[-n_delay:],
        rtol=0,
        atol=1e-9 * np.abs(commands).max(),
    )


def test_delayed_init_rejects_bad_delays():
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match=f"got {bad!r}"):
            delayed_init(None, bad, 3)


# --------------------------------------------------------------------------------------
# 12. Bad input
# --------------------------------------------------------------------------------------


def test_more_controlled_modes_than_sensors_raises():
    constants2 = model_constants(PlantParams(patches=PatchParams(centers=(0.05, 0.15))))
    for call in (
        lambda: modal_filter_matrix(constants2, 3),
        lambda: synthesizer_matrix(constants2, 3),
        lambda: ModalGains.build(constants2, np.ones((3, 3)), np.ones((3, 3))),
        lambda: PPF.build(constants2, 0.1, 3),
    ):
        with pytest.raises(ValueError, match=r"r_ctrl=3.*m=2"):
            call()
    # Two modes on two sensors is fine.
    assert modal_filter_matrix(constants2, 2).shape == (3, 2, 2)


@pytest.mark.parametrize("bad", [-1.5, math.nan, math.inf])
def test_bad_gains_raise_naming_the_value(constants, bad):
    good = np.ones((3, 3))
    text = {-1.5: "-1.5", math.nan: "nan", math.inf: "inf"}[bad]
    with pytest.raises(ValueError, match=rf"(?s)g_q.*{text}"):
        ModalGains.build(constants, np.full((3, 3), bad), good)
    with pytest.raises(ValueError, match=rf"(?s)g_v.*{text}"):
        ModalGains.build(constants, good, _with(good, bad))
    with pytest.raises(ValueError, match=rf"(?s)velocity feedback gain.*{text}"):
        VelocityFeedback.build(constants, bad)
    with pytest.raises(ValueError, match=rf"(?s)PPF gain.*{text}"):
        PPF.build(constants, bad, 3)


def _with(array, value, index=(1, 2)):
    out = np.array(array, dtype=float)
    out[index] = value
    return out


def test_bad_plant_timing_and_saturation_raise():
    for value in (0.0, -10.0, math.nan):
        with pytest.raises(ValueError, match=rf"v_saturation.*{value!r}"):
            PlantParams(v_saturation=value)
    with pytest.raises(ValueError, match=r"control_period=0\.00015 s.*dt=0\.0001"):
        PlantParams(control_period=1.5e-4)
    with pytest.raises(ValueError, match="control_period"):
        PlantParams(control_period=0.5e-4)


def test_unknown_controller_name_raises(constants, circle_drive):
    with pytest.raises(ValueError, match="unknown controller 'lqg'"):
        make_controller("lqg", constants, circle_drive)
    with pytest.raises(ValueError, match="'paper-sim'"):
        make_controller("emc", constants, circle_drive, preset="paper-sim")


# --------------------------------------------------------------------------------------
# 13. Divergence
# --------------------------------------------------------------------------------------


def _metrics_of(constants, rec, q_hat):
    n = rec.q.shape[0]
    t = np.arange(n) * T_C
    reference = Reference(residual_peak_m=np.full(3, 1e-5), frequencies_hz=(92.5, 241.3))
    return rollout_metrics(
        t,
        np.asarray(rec.q),
        np.asarray(rec.q_dot),
        np.asarray(rec.v_act),
        np.asarray(rec.w_patch),
        q_hat,
        omega=np.asarray(constants.omega),
        probe_shapes=np.asarray(constants.probe_shapes),
        motion_end_s=t[n // 2],
        reference=reference,
    )


def test_unstable_gains_are_flagged_as_diverged():
    """A negative velocity gain (build() rejects it, so .replace after) destabilises the
    loop. With the default 150 V limit the saturated loop only limit-cycles (about 3.6 mm
    peak patch deflection, below the 5 mm criterion), so the amplifier limit is raised to
    1e6 V here. find_divergence returns the first sample at which a patch deflection,
    recomputed here from q and the mode shapes, exceeds 5 mm; rollout_metrics flags the
    run with that finite time and reports every metric as None, not as a number. A
    non-finite state injected earlier (NaN in q at a sample still below 5 mm) moves the
    flag to that sample."""
    constants = model_constants(PlantParams(v_saturation=1e6))
    gains = imsc_gains(constants, 3, SIM_WEIGHTING).replace(g_v=jnp.full((3, 3), -300.0))
    rec = rollout_jit(constants, zero_drive(), modal_feedback, gains, None, disturbance(19))
    rec = rec.recorded
    q = np.asarray(rec.q)
    assert np.isfinite(q).all()
    w = np.einsum("kr,nlr->nlk", PATCH_SHAPES, q)
    np.testing.assert_allclose(rec.w_patch, w, rtol=1e-9, atol=0)
    first = int(np.flatnonzero(np.abs(w).max(axis=(1, 2)) > 5e-3)[0])
    assert 10 < first < N_STEPS - 10
    t = np.arange(N_STEPS) * T_C
    at = find_divergence(t, rec.w_patch, rec.q, rec.q_dot)
    assert at is not None and math.isfinite(at)
    assert at == pytest.approx(t[first], abs=1e-12)
    q_hat = np.einsum("km,nlm->nlk", filter_ref(3), np.asarray(rec.v_sensor))
    for injected in (None, first // 2):
        if injected is not None:
            q = q.copy()
            q[injected, 1, 2] = np.nan
            rec = rec.replace(q=jnp.asarray(q))
            assert find_divergence(t, rec.w_patch, rec.q, rec.q_dot) == pytest.approx(
                t[injected], abs=1e-12
            )
        metrics = _metrics_of(constants, rec, q_hat)
        assert metrics["diverged"] is True
        want = t[first if injected is None else injected]
        assert metrics["diverged_at_s"] == pytest.approx(want, abs=1e-12)
        others = {k: v for k, v in metrics.items() if k not in ("diverged", "diverged_at_s")}
        assert len(others) > 10 and all(v is None for v in others.values())


def test_stable_run_is_not_flagged(constants):
    gains = imsc_gains(constants, 3, SIM_WEIGHTING)
    rec = rollout_jit(
        constants, zero_drive(), modal_feedback, gains, None, disturbance(19)
    ).recorded
    t = np.arange(N_STEPS) * T_C
    assert find_divergence(t, rec.w_patch, rec.q, rec.q_dot) is None
    q_hat = np.einsum("km,nlm->nlk", filter_ref(3), np.asarray(rec.v_sensor))
    metrics = _metrics_of(constants, rec, q_hat)
    assert metrics["diverged"] is False and metrics["diverged_at_s"] is None
    assert all(
        isinstance(v, float) and not math.isnan(v)
        for k, v in metrics.items()
        if k not in ("diverged", "diverged_at_s") and v is not None
    )


# --------------------------------------------------------------------------------------
# 14. make_controller
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["paper-simulation", "paper-experiment"])
@pytest.mark.parametrize("velocity", ["ideal", "estimated"])
def test_every_named_controller_builds_and_runs(constants, circle_drive, preset, velocity):
    """Each name of CONTROLLERS runs a short rollout (the start of the circle, with its
    1 ms ramp, from a disturbance) without NaN; under paper-experiment links 2 and 3 get
    exactly 0 V; every controller but "none" commands a non-zero voltage on link 1."""
    short = jax.tree.map(lambda x: x[:200], circle_drive)
    for name in CONTROLLERS:
        setup = make_controller(name, constants, circle_drive, velocity=velocity, preset=preset)
        assert setup.description["name"] == name
        result = rollout_jit(
            constants, short, setup.controller, setup.params, setup.state, disturbance(20)
        )
        rec = result.recorded
        for leaf in jax.tree.leaves((rec, result.state, result.controller_state)):
            assert np.all(np.isfinite(np.asarray(leaf))), name
        v = np.asarray(rec.v_act)
        if name == "none":
            np.testing.assert_array_equal(v, 0.0)
            continue
        assert np.abs(v[:, 0]).max() > 0, name
        if preset == "paper-experiment":
            np.testing.assert_array_equal(v[:, 1:], 0.0, err_msg=name)
        else:
            assert np.abs(v[:, 1:]).max() > 0, name


def _emc_reference_gains(preset, ratios):
    """(g_q, g_v, r_ctrl) of link 1's EMC in `preset`, built here."""
    if preset == "paper-experiment":
        ratio = np.array([1.0, 0.259])
        return 118.7 * ratio, 24.3 * ratio, 2
    g_q1, g_v1 = are_gains(OMEGA[0], SIM_WEIGHTING)
    return g_q1 * ratios[0], g_v1 * ratios[0], 3


@pytest.mark.parametrize("preset", ["paper-simulation", "paper-experiment"])
def test_default_dvf_gain_matches_emc_damping(constants, circle_drive, emc_ratios_here, preset):
    """The default DVF gain gives mode 1 of link 1 the damping ratio of EMC; both from
    eigenvalues of state matrices assembled here (r_sim = 5, continuous time):
    DVF F_u = −g λ_a λ_s A_aᵀ A_s q̇; EMC through W_s, W_a."""
    g_q, g_v, r_ctrl = _emc_reference_gains(preset, emc_ratios_here)
    target = damping_near(modal_feedback_matrix(g_q, g_v, r_ctrl), OMEGA[0])
    setup = make_controller("dvf", constants, circle_drive, preset=preset)
    gain = setup.description["gain"]
    np.testing.assert_allclose(setup.params.gain[0], gain, rtol=0)
    dvf = state_matrix(np.zeros((5, 5)), gain * LAMBDA_A * LAMBDA_S * A_A.T @ A_S)
    assert damping_near(dvf, OMEGA[0]) == pytest.approx(target, rel=1e-6)
    assert target > ZETA[0]  # control adds damping


@pytest.mark.parametrize("preset", ["paper-simulation", "paper-experiment"])
def test_default_ppf_gain_matches_emc_damping(constants, circle_drive, emc_ratios_here, preset):
    """Same for PPF (ζ_f = 0.3, ω_f = ω_j, f_u = g ω_f² ξ), with the filter states
    ξ̈ = −2ζ_f ω_f ξ̇ − ω_f² ξ + ω_f² W_s λ_s A_s q assembled here."""
    g_q, g_v, r_ctrl = _emc_reference_gains(preset, emc_ratios_here)
    target = damping_near(modal_feedback_matrix(g_q, g_v, r_ctrl), OMEGA[0])
    setup = make_controller("ppf", constants, circle_drive, preset=preset)
    gain = setup.description["gain"]
    r, k = 5, r_ctrl
    omega_f = OMEGA[:k]
    a = np.zeros((2 * r + 2 * k, 2 * r + 2 * k))
    a[: 2 * r, : 2 * r] = state_matrix(np.zeros((r, r)), np.zeros((r, r)))
    force = LAMBDA_A * A_A.T @ synthesizer_ref(k) @ np.diag(MODAL_MASS[:k] * gain * omega_f**2)
    a[r : 2 * r, 2 * r : 2 * r + k] = force / MODAL_MASS[:, None]
    a[2 * r : 2 * r + k, 2 * r + k :] = np.eye(k)
    a[2 * r + k :, 2 * r : 2 * r + k] = -np.diag(omega_f**2)
    a[2 * r + k :, 2 * r + k :] = -np.diag(2 * 0.3 * omega_f)
    a[2 * r + k :, :r] = np.diag(omega_f**2) @ filter_ref(k) @ (LAMBDA_S * A_S)
    assert damping_near(a, OMEGA[0]) == pytest.approx(target, rel=1e-6)
    np.testing.assert_allclose(setup.params.gain[0], gain, rtol=0)
