"""Modal filter and synthesizer (MODEL.md §6) and the controller protocol."""

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import Drive, PlantParams, PlantState, model_constants
from flexjax.control import (
    controlled_modes,
    modal_filter_matrix,
    synthesizer_matrix,
    velocity_cutoff_hz,
)
from tests.flexjax._reference import patch_matrix_reference, pinned_free_roots, rollout_jit

THETA = pinned_free_roots(5)
A_S = patch_matrix_reference(THETA, (0.05, 0.10, 0.15), 0.010, 0.011, 0.2)
A_A = patch_matrix_reference(THETA, (0.05, 0.10, 0.15), 0.030, 0.011, 0.2)
PATCHES = PlantParams().patches
LAMBDA_S, LAMBDA_A = PATCHES.sensor_constant, PATCHES.actuator_constant


@pytest.fixture(scope="module")
def constants():
    return model_constants(PlantParams())


@pytest.mark.parametrize(
    "period, patches, want",
    [
        (1e-3, 3, 2),  # Nyquist 500 Hz: 100 and 300 Hz below
        (5e-4, 3, 3),  # 1 kHz: 100, 300, 520, 600 Hz below; at most 3
        (1e-4, 3, 3),  # 5 kHz: every mode below; at most 3
        (1e-4, 2, 2),  # two patches: at most 2
        (4e-3, 3, 1),  # 125 Hz: 100 Hz below
        (1e-2, 3, 1),  # 50 Hz: none below, at least 1
    ],
)
def test_controlled_modes_by_hand(constants, period, patches, want):
    """Link-1 modes at 100, 300, 520, 600, 2500 Hz (links 2, 3 far above: only link 1
    counts): the modes strictly below 1 / (2 T_c), at most 3 and m, at least 1."""
    hz = np.array([[100.0, 300.0, 520.0, 600.0, 2500.0], [1e5] * 5, [1e5] * 5])
    plant = constants.replace(
        omega=jnp.asarray(2 * np.pi * hz), sensor_matrix=constants.sensor_matrix[:, :patches]
    )
    assert plant.n_patches == patches
    assert controlled_modes(plant, period) == want


@pytest.mark.parametrize(
    "period, want", [(1e-3, 400.0), (5e-4, 800.0), (2e-4, 2000.0), (1e-4, 2000.0), (2e-3, 200.0)]
)
def test_velocity_cutoff_by_hand(period, want):
    """min(2000 Hz, 0.4 / T_c)."""
    assert velocity_cutoff_hz(period) == pytest.approx(want, rel=1e-15)


def test_modal_filter_inverts_the_sensors_when_square(constants):
    """m = r_ctrl = 3: W_s λ_s A_s[:, :3] = I, so q̂ = q when only modes 1–3 move (eq. 17)."""
    w_s = np.asarray(modal_filter_matrix(constants, 3))
    assert w_s.shape == (3, 3, 3)
    for link in range(3):
        np.testing.assert_allclose(w_s[link] @ (LAMBDA_S * A_S[:, :3]), np.eye(3), atol=1e-10)
        np.testing.assert_allclose(w_s[link], np.linalg.inv(A_S[:, :3]) / LAMBDA_S, rtol=1e-9)


def test_modal_filter_is_least_squares_when_tall(constants):
    """m = 3 > r_ctrl = 2: W_s = pinv(A_s[:, :2])/λ_s, the least-squares estimate: it
    recovers q exactly for modes 1–2 and its residual is orthogonal to A_s[:, :2]."""
    w_s = np.asarray(modal_filter_matrix(constants, 2))[0]
    a = A_S[:, :2]
    np.testing.assert_allclose(w_s @ (LAMBDA_S * a), np.eye(2), atol=1e-10)
    rng = np.random.default_rng(0)
    v = rng.normal(size=3)
    q_hat = w_s @ v
    residual = v / LAMBDA_S - a @ q_hat
    np.testing.assert_allclose(a.T @ residual, 0.0, atol=1e-12 * np.abs(v / LAMBDA_S).max())


def test_synthesizer_produces_the_requested_modal_forces(constants):
    """λ_a A_a[:, :r]ᵀ W_a F = F, with minimum-norm voltages (in the row space of A_aᵀ)."""
    for r_ctrl in (3, 2):
        w_a = np.asarray(synthesizer_matrix(constants, r_ctrl))[1]
        a_t = A_A[:, :r_ctrl].T
        np.testing.assert_allclose(LAMBDA_A * a_t @ w_a, np.eye(r_ctrl), atol=1e-9)
        force = np.arange(1.0, r_ctrl + 1.0) * 1e-3
        voltage = w_a @ force
        # Minimum norm: the voltage lies in the span of A_a[:, :r] (orthogonal to the null space).
        coefficients, *_ = np.linalg.lstsq(A_A[:, :r_ctrl], voltage, rcond=None)
        np.testing.assert_allclose(
            A_A[:, :r_ctrl] @ coefficients, voltage, atol=1e-9 * np.abs(voltage).max()
        )


def clock_controller(params, state, measurement):
    """Commands 1000·t volts, to read back the sample time the rollout passes."""
    return jnp.full_like(measurement.v_sensor, 1e3 * measurement.t), state


@pytest.mark.parametrize("period", [1e-4, 3e-4])
def test_measurement_time_is_the_sample_time(period):
    """The controller sees t = n T_c at sample n (T_c = control period), for 1 and 3 substeps."""
    constants = model_constants(PlantParams(control_period=period))
    n_steps = 300
    zeros = jnp.zeros((n_steps, 3, 5))
    drive = Drive(
        dq=zeros, dv=zeros, beta_d_sq=jnp.zeros((n_steps, 3)), since_stop=jnp.arange(n_steps) * 1e-4
    )
    result = rollout_jit(
        constants, drive, clock_controller, initial_state=PlantState.zeros(constants)
    )
    n_samples = int(round(n_steps * 1e-4 / period))
    assert result.recorded.v_act.shape[0] == n_samples
    np.testing.assert_allclose(
        result.recorded.v_act[:, 0, 0], 1e3 * np.arange(n_samples) * period, atol=1e-9
    )
