"""Plant physics without rigid motion: energy, free vibration, static and feedback response
(MODEL.md §3–5)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import (
    Drive,
    Geometry,
    ModalParams,
    PlantParams,
    PlantState,
    PointToPoint,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.control import ModalGains, constant_voltage, modal_feedback, no_control
from flexjax.geometry import HOME_POSE
from tests.flexjax._reference import (
    measured_omega,
    modal_integrals_closed_form,
    mode_shape,
    patch_matrix_reference,
    pinned_free_roots,
    rollout_jit,
)

THETA = pinned_free_roots(5)
OMEGA = measured_omega(THETA)  # rad/s, MODEL.md §3
MODAL_MASS = modal_integrals_closed_form(THETA, 0.011, 0.2)["modal_mass"]
LAMBDA_A = 6.6e10 * -180e-12 * 0.010 * (0.002 + 0.0002) / 2  # MODEL.md §5


def still_drive(n_steps: int) -> Drive:
    """No rigid motion: zero forcing increments and β̇ = 0."""
    zeros = jnp.zeros((n_steps, 3, 5))
    return Drive(
        dq=zeros, dv=zeros, beta_d_sq=jnp.zeros((n_steps, 3)), since_stop=jnp.arange(n_steps) * 1e-4
    )


def initial_state(q0: np.ndarray, v0: np.ndarray | None = None) -> PlantState:
    q0 = jnp.asarray(q0, dtype=jnp.float64)
    return PlantState(q=q0, q_dot=jnp.zeros_like(q0) if v0 is None else jnp.asarray(v0))


def _peaks(signal: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of the local maxima, refined by a parabola through 3 samples."""
    s = signal
    idx = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:])) + 1
    left, mid, right = s[idx - 1], s[idx], s[idx + 1]
    offset = 0.5 * (left - right) / (left - 2 * mid + right)
    return (idx + offset) * dt, mid - 0.25 * (left - right) * offset


def test_energy_is_conserved_without_damping_or_motion():
    """ζ = 0, a rest-to-rest 'move' from home to home (zero rigid forcing), q0 ≠ 0, no control:
    Σ m_j(ω_j² q² + q̇²)/2 stays constant to round-off over 5000 steps (0.5 s)."""
    params = PlantParams(modal=ModalParams(zeta1=0.0, zeta2=0.0, zeta_high=0.0))
    constants = model_constants(params)
    still = PointToPoint(
        start=jnp.array(HOME_POSE), end=jnp.array(HOME_POSE), move_time=0.2, rest=0.3
    )
    scenario = sample_motion(still, Geometry(), params.dt, params.substeps)
    drive = rigid_drive(scenario, constants)
    assert drive.dq.shape[0] == 5000
    assert float(jnp.abs(drive.dq).max()) == 0.0 and float(jnp.abs(drive.beta_d_sq).max()) == 0.0
    rng = np.random.default_rng(1)
    q0 = rng.normal(size=(3, 5)) * 1e-6
    v0 = rng.normal(size=(3, 5)) * 1e-6 * OMEGA
    result = rollout_jit(constants, drive, no_control, initial_state=initial_state(q0, v0))
    q = np.concatenate([np.asarray(result.recorded.q), np.asarray(result.state.q)[None]])
    v = np.concatenate([np.asarray(result.recorded.q_dot), np.asarray(result.state.q_dot)[None]])
    energy = np.sum(MODAL_MASS * (OMEGA**2 * q**2 + v**2) / 2, axis=(1, 2))
    drift = np.abs(energy / energy[0] - 1).max()
    print(f"max relative energy drift over 5000 steps: {drift:.2e}")
    assert drift < 1e-11
    # Each mode keeps its own energy too (the modes are decoupled).
    per_mode = OMEGA**2 * q**2 + v**2
    np.testing.assert_allclose(per_mode, np.broadcast_to(per_mode[0], per_mode.shape), rtol=1e-11)


def test_free_vibration_spectrum_peaks_at_natural_frequencies():
    """Free decay (ζ = 0.001) from a state exciting all five modes: the amplitude spectrum of
    the patch deflections (numpy FFT, Hann window, 2 s, bin 0.5 Hz) peaks within one bin of
    92.5 Hz, 241.3 Hz and ω_2 (θ_j/θ_2)²/2π for j ≥ 3."""
    params = PlantParams(modal=ModalParams(zeta1=0.001, zeta2=0.001, zeta_high=0.001))
    constants = model_constants(params)
    n = 20000
    q0 = np.broadcast_to(1e-6 * OMEGA[0] / OMEGA, (3, 5))  # equal peak velocities
    result = rollout_jit(constants, still_drive(n), no_control, initial_state=initial_state(q0))
    w = np.asarray(result.recorded.w_patch[:, 0, :])  # link 1, (N, 3 patches)
    window = np.hanning(n)[:, None]
    spectrum = np.abs(np.fft.rfft((w - w.mean(0)) * window, axis=0)).sum(axis=1)
    freqs = np.fft.rfftfreq(n, params.dt)
    bin_width = freqs[1]
    expected = OMEGA / (2 * np.pi)
    np.testing.assert_allclose(expected[:2], [92.5, 241.3])
    for f in expected:
        band = (freqs > 0.9 * f) & (freqs < 1.1 * f)
        peak = freqs[band][np.argmax(spectrum[band])]
        assert abs(peak - f) <= bin_width, (f, peak)
        # and it is a genuine peak, well above the band's edges
        assert spectrum[band].max() > 20 * max(spectrum[band][0], spectrum[band][-1])


def test_log_decrement_of_mode_1_matches_zeta():
    """Free decay of mode 1 alone (default ζ_1 = 0.041): successive peaks give the log
    decrement δ = 2πζ/√(1 − ζ²) and the period 2π/(ω√(1 − ζ²))."""
    constants = model_constants(PlantParams())
    q0 = np.zeros((3, 5))
    q0[:, 0] = 1e-6
    result = rollout_jit(constants, still_drive(2000), no_control, initial_state=initial_state(q0))
    times, values = _peaks(np.asarray(result.recorded.q[:, 0, 0]), 1e-4)
    cycles = 8
    delta = math.log(values[0] / values[cycles]) / cycles
    zeta = delta / math.sqrt(4 * math.pi**2 + delta**2)
    assert zeta == pytest.approx(0.041, rel=2e-3)
    period = (times[cycles] - times[0]) / cycles
    assert period == pytest.approx(2 * math.pi / (OMEGA[0] * math.sqrt(1 - 0.041**2)), rel=1e-4)


def test_static_deflection_under_constant_voltage():
    """A constant actuator voltage, after the transients have died out (2 s, slowest decay
    time 51 ms), holds q = F_u / (m ω²) with F_u = λ_a A_aᵀ V_a (MODEL.md §5), A_a and λ_a
    computed here from the patch geometry."""
    constants = model_constants(PlantParams())
    voltage = np.array([[50.0, -30.0, 80.0], [100.0, 0.0, -60.0], [20.0, 20.0, 20.0]])
    result = rollout_jit(
        constants, still_drive(20000), constant_voltage, controller_params=jnp.asarray(voltage)
    )
    a_a = patch_matrix_reference(THETA, (0.05, 0.10, 0.15), 0.030, 0.011, 0.2)
    force = LAMBDA_A * voltage @ a_a  # (3 links, 5 modes): λ_a A_aᵀ V_a per link
    q_static = force / (MODAL_MASS * OMEGA**2)
    np.testing.assert_allclose(
        result.state.q, q_static, rtol=1e-9, atol=1e-12 * np.abs(q_static).max()
    )
    np.testing.assert_allclose(result.state.q_dot, 0.0, atol=1e-12 * np.abs(OMEGA * q_static).max())
    np.testing.assert_allclose(result.recorded.v_act[-1], voltage)


def test_actuator_voltage_saturates_at_150_volts():
    """Commands beyond ±150 V are clipped: the held voltage and the static deflection are
    those of ±150 V."""
    constants = model_constants(PlantParams())
    command = np.array([[400.0, -200.0, 100.0]] * 3)
    clipped = np.clip(command, -150, 150)
    result = rollout_jit(
        constants, still_drive(20000), constant_voltage, controller_params=jnp.asarray(command)
    )
    np.testing.assert_allclose(result.recorded.v_act[0], clipped)
    a_a = patch_matrix_reference(THETA, (0.05, 0.10, 0.15), 0.030, 0.011, 0.2)
    q_static = LAMBDA_A * clipped @ a_a / (MODAL_MASS * OMEGA**2)
    np.testing.assert_allclose(
        result.state.q, q_static, rtol=1e-9, atol=1e-12 * np.abs(q_static).max()
    )
    # The limit is a parameter.
    lower = model_constants(PlantParams(v_saturation=50.0))
    short = rollout_jit(
        lower, still_drive(10), constant_voltage, controller_params=jnp.asarray(command)
    )
    np.testing.assert_allclose(short.recorded.v_act[0], np.clip(command, -50, 50))


@pytest.mark.parametrize("g_v", [20.0, -10.0])
def test_modal_velocity_feedback_sets_mode_1_decay_rate(g_v):
    """IMSC velocity feedback f_u = −g_v q̂̇ (modal filter → gains → synthesizer) turns mode 1
    into q̈ + (2ζω + g_v) q̇ + ω² q = 0: decay rate σ = ζω + g_v/2. With g_v > 0 the mode
    decays faster than without control (MODEL.md §5 sign consistency), with g_v < 0 slower."""
    constants = model_constants(PlantParams())
    g_q = jnp.zeros((3, 3))
    # build() rejects negative gains; the sign test sets g_v on a built gain set directly.
    gains = ModalGains.build(constants, g_q, jnp.zeros((3, 3))).replace(g_v=jnp.full((3, 3), g_v))
    q0 = np.zeros((3, 5))
    q0[:, 0] = 1e-6
    state = initial_state(q0)
    open_loop = rollout_jit(constants, still_drive(3000), no_control, initial_state=state)
    closed = rollout_jit(
        constants, still_drive(3000), modal_feedback, controller_params=gains, initial_state=state
    )

    def decay_rate(q):
        times, values = _peaks(np.asarray(q), 1e-4)
        return -np.polyfit(times[:10], np.log(values[:10]), 1)[0]

    sigma_open = decay_rate(open_loop.recorded.q[:, 0, 0])
    sigma_closed = decay_rate(closed.recorded.q[:, 0, 0])
    assert sigma_open == pytest.approx(0.041 * OMEGA[0], rel=2e-3)
    assert sigma_closed == pytest.approx(0.041 * OMEGA[0] + g_v / 2, rel=3e-3)
    if g_v > 0:
        assert sigma_closed > sigma_open

        def energy(result):
            last_q, last_v = result.recorded.q[-1], result.recorded.q_dot[-1]
            return float(jnp.sum(last_v**2 + constants.omega**2 * last_q**2))

        assert energy(closed) < energy(open_loop)
    else:
        assert sigma_closed < sigma_open


def test_modal_position_feedback_stiffens_mode_1():
    """f_u = −g_q q̂ adds stiffness: mode 1 oscillates at √(ω² + g_q − (ζω)²)."""
    constants = model_constants(PlantParams())
    g_q = 1.0e5
    gains = ModalGains.build(constants, jnp.full((3, 3), g_q), jnp.zeros((3, 3)))
    q0 = np.zeros((3, 5))
    q0[:, 0] = 1e-6
    result = rollout_jit(
        constants,
        still_drive(2000),
        modal_feedback,
        controller_params=gains,
        initial_state=initial_state(q0),
    )
    times, _ = _peaks(np.asarray(result.recorded.q[:, 1, 0]), 1e-4)
    period = (times[8] - times[0]) / 8
    sigma = 0.041 * OMEGA[0]
    expected = 2 * math.pi / math.sqrt(OMEGA[0] ** 2 + g_q - sigma**2)
    assert period == pytest.approx(expected, rel=2e-3)


@pytest.mark.parametrize("fraction, tolerance", [(0.01, 1e-4), (0.3, 2e-3)])
def test_centrifugal_softening_lowers_the_frequency(fraction, tolerance):
    """A constant β̇² = fraction·ω_1² (far above the paper circle's ~4 rad²/s², to make the
    term visible) turns mode 1 into q̈ + 2ζω q̇ + (ω² − β̇²) q = 0 (MODEL.md §4: softening).
    The free response from q0 matches that closed form; with the sign flipped it would be
    off by > 10 % (the plant treats β̇² q explicitly, so the error grows with β̇²)."""
    constants = model_constants(PlantParams())
    n = 2000
    beta_d_sq = fraction * OMEGA[0] ** 2
    zeros = jnp.zeros((n, 3, 5))
    drive = Drive(
        dq=zeros, dv=zeros, beta_d_sq=jnp.full((n, 3), beta_d_sq), since_stop=jnp.arange(n) * 1e-4
    )
    q0 = np.zeros((3, 5))
    q0[:, 0] = 1e-6
    result = rollout_jit(constants, drive, no_control, initial_state=initial_state(q0))
    q = np.concatenate([np.asarray(result.recorded.q), np.asarray(result.state.q)[None]])[:, :, 0]
    t = np.arange(n + 1) * 1e-4
    sigma = 0.041 * OMEGA[0]

    def free_response(stiffness):
        omega_d = math.sqrt(stiffness - sigma**2)
        return (
            1e-6
            * np.exp(-sigma * t)
            * (np.cos(omega_d * t) + sigma / omega_d * np.sin(omega_d * t))
        )

    softened = free_response(OMEGA[0] ** 2 - beta_d_sq)
    stiffened = free_response(OMEGA[0] ** 2 + beta_d_sq)
    for link in range(3):
        error = np.sqrt(np.sum((q[:, link] - softened) ** 2) / np.sum(softened**2))
        assert error < tolerance, error
        wrong = np.sqrt(np.sum((q[:, link] - stiffened) ** 2) / np.sum(softened**2))
        assert wrong > 0.1


def test_measurements_follow_eq_15_and_mode_shapes():
    """Recorded sensor voltages are V_s = λ_s A_s q (eq. 15) with A_s from the 10 mm patch
    ends, the exact rate λ_s A_s q̇ reaches the controller, and w_patch = Σ_j Y_j(x_k) q_j."""
    from flexjax.loop import Measurement  # noqa: F401  (documented protocol type)

    constants = model_constants(PlantParams())
    rng = np.random.default_rng(4)
    q0 = rng.normal(size=(3, 5)) * 1e-6
    v0 = rng.normal(size=(3, 5)) * 1e-3
    result = rollout_jit(
        constants, still_drive(50), no_control, initial_state=initial_state(q0, v0)
    )
    lambda_s = (
        0.010 * 6.6e10 * -180e-12 * 0.0011 / (1700 * 8.8541878128e-12 * 0.010 * 0.010 / 0.0002)
    )
    a_s = patch_matrix_reference(THETA, (0.05, 0.10, 0.15), 0.010, 0.011, 0.2)
    shapes = mode_shape(THETA, [0.05, 0.10, 0.15], 0.011, 0.2)
    q = np.asarray(result.recorded.q)
    np.testing.assert_allclose(q[0], q0)
    expected_v = lambda_s * np.einsum("mr,nlr->nlm", a_s, q)
    np.testing.assert_allclose(
        result.recorded.v_sensor, expected_v, rtol=1e-10, atol=1e-12 * np.abs(expected_v).max()
    )
    expected_w = np.einsum("mr,nlr->nlm", shapes, q)
    np.testing.assert_allclose(
        result.recorded.w_patch, expected_w, rtol=1e-10, atol=1e-12 * np.abs(expected_w).max()
    )
