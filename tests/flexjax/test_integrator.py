"""Integrator accuracy against a tight SciPy DOP853 solution of the same ODE (MODEL.md §4).

The reference integrates, for link i and mode j,

    q̈ + 2ζ_j ω_j q̇ + (ω_j² − β̇_i²) q = (−ρ̈_i sin(α_i − β_i) g0_j − β̈_i g1_j) / m_j

with continuous kinematics written in closed form (`circle_force_terms`: the paper
circle's time scaling and the implicit derivatives of the loop closure, exact to
round-off — no interpolation; checked against the vectorised `circle_joint_motion`,
itself checked against the library's JAX derivatives in test_trajectories.py), and with ω, ζ, m, g0, g1 computed from MODEL.md in closed
form, not taken from the library.
"""

import time

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexjax import (
    Geometry,
    ModalParams,
    PaperCircle,
    PlantParams,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.control import no_control
from flexjax.modes import paper_roots
from tests.flexjax._reference import (
    circle_force_terms,
    circle_joint_motion,
    layout,
    measured_omega,
    modal_integrals_closed_form,
    pinned_free_roots,
    relative_rms,
    rollout_jit,
)

R_SIM = 5
THETA = pinned_free_roots(R_SIM)
ZETA = np.array([0.041, 0.013, 0.01, 0.01, 0.01])
ALPHA = layout()[2]
REFERENCE_GRID = 5e-5  # reference output spacing: the finest plant step compared


def reference_solution(
    circle: PaperCircle,
    t_eval: np.ndarray,
    rtol: float = 1e-12,
    theta: np.ndarray = THETA,
    rotation_coupling: bool = True,
) -> np.ndarray:
    """q at t_eval, (n, 3, r), from solve_ivp(DOP853) of the modal ODE from rest.

    atol is scaled to the state: 1e−18 m·√kg on q (q ~ 1e−6 … 1e−8) and ω_j times that on
    q̇, so the tolerance is relative (rtol) on every component. `theta` picks the mode
    roots (ω, ζ, m, g0, g1 follow from them as in MODEL.md §3); `rotation_coupling=False`
    drops the β̈ g1 term (to show that a test can see it).
    """
    omega = measured_omega(theta)
    integrals = modal_integrals_closed_form(theta, 0.011, 0.2)
    g0_per_mass = integrals["g0"] / integrals["modal_mass"]
    g1_per_mass = integrals["g1"] / integrals["modal_mass"] * rotation_coupling
    damping, stiffness = 2 * ZETA * omega, omega**2

    circle_kwargs = dict(
        radius=circle.radius,
        center=(circle.center_x, circle.center_y),
        phi=circle.phi,
        frequency_hz=circle.frequency_hz,
        n_rev=circle.n_rev,
        t_ramp=circle.t_ramp,
    )
    n = 3 * R_SIM

    def rhs(t, y):
        q, v = y[:n].reshape(3, R_SIM), y[n:].reshape(3, R_SIM)
        slider, beta_d, beta_dd = (
            np.array(k)[:, None] for k in circle_force_terms(t, **circle_kwargs)
        )
        accel = (
            -slider * g0_per_mass
            - beta_dd * g1_per_mass
            - damping * v
            - (stiffness - beta_d**2) * q
        )
        return np.concatenate([v.ravel(), accel.ravel()])

    atol_q = 1e-18
    atol = np.concatenate([np.full(n, atol_q), np.tile(atol_q * omega, 3)])
    sol = solve_ivp(
        rhs,
        (0.0, t_eval[-1]),
        np.zeros(2 * n),
        method="DOP853",
        rtol=rtol,
        atol=atol,
        t_eval=t_eval,
    )
    assert sol.success, sol.message
    return sol.y[:n].T.reshape(-1, 3, R_SIM)


def simulated_q(circle: PaperCircle, dt: float, modal: ModalParams | None = None) -> np.ndarray:
    """q of the library at t = n dt, n = 0 … N (recorded samples and the final state)."""
    params = PlantParams(dt=dt, control_period=dt, modal=modal or ModalParams())
    constants = model_constants(params)
    scenario = sample_motion(circle, Geometry(), dt, params.substeps)
    result = rollout_jit(constants, rigid_drive(scenario, constants), no_control)
    return np.concatenate([np.asarray(result.recorded.q), np.asarray(result.state.q)[None]])


def test_scalar_reference_kinematics_match_vectorised():
    """The scalar kinematics of the solver's right-hand side equal the vectorised closed form."""
    for t in (0.0, 3e-4, 1e-3, 0.4, 1.0004, 1.001, 1.2):
        rho_dd, beta, beta_d, beta_dd = (
            k[0] for k in np.array(circle_joint_motion(t))[[2, 3, 4, 5]]
        )
        slider, scalar_beta_d, scalar_beta_dd = circle_force_terms(t)
        np.testing.assert_allclose(slider, rho_dd * np.sin(ALPHA - beta), atol=1e-12)
        np.testing.assert_allclose(scalar_beta_d, beta_d, atol=1e-14)
        np.testing.assert_allclose(scalar_beta_dd, beta_dd, atol=1e-11)


@pytest.fixture(scope="module")
def paper_circle_reference():
    """Reference q of the default paper circle (1 ms ramp) on a 5e−5 s grid."""
    circle = PaperCircle()
    n = int(round(circle.duration / REFERENCE_GRID))
    start = time.perf_counter()
    q = reference_solution(circle, np.arange(n + 1) * REFERENCE_GRID)
    print(f"DOP853 reference of the paper circle: {time.perf_counter() - start:.1f} s")
    return circle, q


def test_reference_is_converged(paper_circle_reference):
    """The reference is far more accurate than the errors measured below: loosening rtol
    100-fold (1e−12 → 1e−10) moves it by < 1e−7 relative, so at 1e−12 it is good to ≲ 1e−9."""
    circle, q_ref = paper_circle_reference
    t = np.arange(q_ref.shape[0]) * REFERENCE_GRID
    coarse = reference_solution(circle, t[::20], rtol=1e-10)
    assert relative_rms(coarse, q_ref[::20]) < 1e-7


def test_default_step_meets_model_md_accuracy(paper_circle_reference):
    """Over the whole paper circle at the default step 1e−4 s, the pooled relative RMS error
    of q (all links and modes) is ≤ 1e−4 (MODEL.md §4); no single mode is off by > 1e−2
    (RK4 had 0.21 on mode 5 in MODEL.md's prototype)."""
    circle, q_ref = paper_circle_reference
    q = simulated_q(circle, 1e-4)
    reference = q_ref[::2]
    assert q.shape == reference.shape == (13011, 3, 5)
    error = relative_rms(q, reference)
    per_mode = np.sqrt(np.sum((q - reference) ** 2, axis=0) / np.sum(reference**2, axis=0))
    print(f"paper circle, dt=1e-4: pooled rel RMS {error:.3e}; worst mode {per_mode.max():.3e}")
    assert error <= 1e-4
    assert per_mode.max() <= 1e-2
    # The response is not trivially small: mode 1 of link 2 reaches a few µm·√kg.
    assert np.abs(reference).max() > 1e-6


def test_step_halving_shows_second_order_convergence(paper_circle_reference):
    """Errors at dt = 2e−4, 1e−4, 5e−5 on a smooth circle (10 ms ramp, two revolutions)
    fall by ≥ 3.5 per halving: the scheme is (at least) second order. Measured ratios ≈ 4.1
    and 4.0 (the explicit centrifugal β̇² q term is the second-order part; the Gauss
    quadrature of the rigid forcing is of higher order). On the default 1 ms-ramp circle
    the ratios are larger and less regular; there every step must still meet 1e−4."""
    smooth = PaperCircle(t_ramp=1e-2, n_rev=2, rest=0.1)
    n = int(round(smooth.duration / REFERENCE_GRID))
    q_ref = reference_solution(smooth, np.arange(n + 1) * REFERENCE_GRID)
    errors = {}
    for dt in (2e-4, 1e-4, 5e-5):
        stride = int(round(dt / REFERENCE_GRID))
        errors[dt] = relative_rms(simulated_q(smooth, dt), q_ref[::stride])
    print("smooth circle rel RMS:", {k: f"{v:.3e}" for k, v in errors.items()})
    ratios = errors[2e-4] / errors[1e-4], errors[1e-4] / errors[5e-5]
    print(f"ratios per halving: {ratios[0]:.2f}, {ratios[1]:.2f}")
    assert min(ratios) >= 3.5
    assert max(errors.values()) <= 1e-4

    circle, q_paper = paper_circle_reference
    paper_errors = {}
    for dt in (2e-4, 5e-5):
        stride = int(round(dt / REFERENCE_GRID))
        paper_errors[dt] = relative_rms(simulated_q(circle, dt), q_paper[::stride])
    print("paper circle rel RMS:", {k: f"{v:.3e}" for k, v in paper_errors.items()})
    assert paper_errors[2e-4] <= 1e-4
    assert paper_errors[2e-4] / paper_errors[5e-5] >= 3.5**2


def test_paper_roots_include_rotation_coupling():
    """With the paper's roots g1 = ∫ρ_A x Y_j ≠ 0, so β̈ drives the modes too: the library
    still matches the reference to ≤ 1e−4, and dropping the β̈ g1 term from the reference
    moves it by ~1e−3, so the comparison does see that term."""
    theta = paper_roots(R_SIM)
    circle = PaperCircle(n_rev=1, rest=0.05)
    t = np.arange(int(round(circle.duration / 1e-4)) + 1) * 1e-4
    q_ref = reference_solution(circle, t, theta=theta)
    q_no_g1 = reference_solution(circle, t, theta=theta, rotation_coupling=False)
    q = simulated_q(circle, 1e-4, ModalParams(roots="paper"))
    error = relative_rms(q, q_ref)
    print(f"paper roots, one revolution, dt=1e-4: rel RMS {error:.3e}")
    assert error <= 1e-4
    assert relative_rms(q_no_g1, q_ref) > 5e-4
    assert relative_rms(q, q_no_g1) > 5e-4


def test_float32_rollout_stays_float32_and_close_to_reference(paper_circle_reference):
    """float32 is allowed for throughput (MODEL.md §9): a float32 paper-circle rollout keeps
    float32 arrays and its pooled error against the float64 DOP853 reference is ≤ 1e−3
    (measured about 3e−5, from the float32 time grid and round-off)."""
    circle, q_ref = paper_circle_reference
    params = PlantParams()
    constants = model_constants(params, dtype=jnp.float32)
    scenario = sample_motion(circle, Geometry(), params.dt, params.substeps, dtype=jnp.float32)
    drive = rigid_drive(scenario, constants)
    result = rollout_jit(constants, drive, no_control)
    assert drive.dq.dtype == result.recorded.q.dtype == result.state.q.dtype == jnp.float32
    q = np.concatenate([np.asarray(result.recorded.q), np.asarray(result.state.q)[None]])
    error = relative_rms(q.astype(np.float64), q_ref[::2])
    print(f"float32 paper circle, dt=1e-4: rel RMS {error:.3e}")
    assert error <= 1e-3
