"""LQG with preview (`flexjax.control.lqg`): the Riccati gains against SciPy, closed-loop
stability, the period model against the kernel, and the closed loop in `flexjax.rollout`.

Independent truth: `scipy.linalg.solve_discrete_are` for the LQ and Kalman Riccati
equations; rollouts of the kernel (`flexjax.rollout`) for the model A, B, w. A short
member as in tests/flexjax/test_bound.py (1 ms period, 10 plant steps, r_sim = 5, one
20 Hz revolution then 50 ms at rest: N_c = 101) keeps the file fast.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from flexjax import (
    ObjectiveWeights,
    PaperCircle,
    PlantParams,
    PlantState,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.bound import bound_front, voltage_schedule
from flexjax.control import no_control
from flexjax.control.lqg import (
    kalman_gain,
    lq_gain,
    lqg,
    lqg_model,
    lqg_params,
    period_forcing,
)
from flexjax.drive import Drive
from tests.flexjax._reference import rollout_jit

PARAMS = PlantParams.timed(5, 1e-4, 1e-3, 150.0)
WEIGHTS = ObjectiveWeights()
CIRCLE = PaperCircle(frequency_hz=20.0, n_rev=1, rest=0.05)
EFFORTS = (3e-7, 1e-5, 1e-3)  # 1/V² per period and patch; 3e-7 is test_bound's EFFORT


def _relative(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _record_state(constants, sample):
    return sample.state.q, sample.state.q_dot


@pytest.fixture(scope="module")
def constants():
    return model_constants(PARAMS)


@pytest.fixture(scope="module")
def motion():
    return sample_motion(CIRCLE, PARAMS.geometry, PARAMS.dt, PARAMS.substeps)


@pytest.fixture(scope="module")
def model(constants):
    return lqg_model(constants, weights=WEIGHTS)


@pytest.mark.parametrize("effort", EFFORTS)
def test_lq_gain_matches_scipy(model, effort):
    """K and S of every link against SciPy's DARE with the cross term (relative Frobenius
    norm ≤ 1e−8); the closed loop A − B K is stable, and faster than the open loop."""
    k, s = lq_gain(model, effort)
    m = model.b.shape[-1]
    for link in range(3):
        a, b, n = model.a[link], model.b[link], model.n[link]
        r = model.r_vib[link] + effort * np.eye(m)
        s_ref = scipy.linalg.solve_discrete_are(a, b, model.q[link], r, s=n)
        k_ref = np.linalg.solve(r + b.T @ s_ref @ b, b.T @ s_ref @ a + n.T)
        assert _relative(s[link], s_ref) < 1e-8
        assert _relative(k[link], k_ref) < 1e-8
        radius = np.max(np.abs(np.linalg.eigvals(a - b @ k[link])))
        assert radius < np.max(np.abs(np.linalg.eigvals(a))) < 1


def test_lq_gain_of_reduced_model_matches_scipy(constants):
    """The r_ctrl = 3 model: the leading block of the full one, and its gain against SciPy."""
    full, small = lqg_model(constants), lqg_model(constants, modes=3)
    idx = np.r_[0:3, 5:8]
    np.testing.assert_array_equal(small.a, full.a[:, idx][:, :, idx])
    np.testing.assert_array_equal(small.b, full.b[:, idx])
    k, _ = lq_gain(small, 1e-5)
    r = small.r_vib[0] + 1e-5 * np.eye(3)
    s_ref = scipy.linalg.solve_discrete_are(small.a[0], small.b[0], small.q[0], r, s=small.n[0])
    k_ref = np.linalg.solve(r + small.b[0].T @ s_ref @ small.b[0],
                            small.b[0].T @ s_ref @ small.a[0] + small.n[0].T)  # fmt: skip
    assert _relative(k[0], k_ref) < 1e-8


@pytest.mark.parametrize("sensor_noise, force_noise", [(5e-3, 1.0), (1e-3, 10.0)])
def test_kalman_gain_matches_scipy(model, sensor_noise, force_noise):
    """L and P against SciPy's DARE of the dual problem; A (I − L C) is stable."""
    l, p = kalman_gain(model, sensor_noise, force_noise)  # noqa: E741
    v = sensor_noise**2 * np.eye(model.c.shape[-2])
    for link in range(3):
        a, c, g = model.a[link], model.c[link], model.gamma[link]
        p_ref = scipy.linalg.solve_discrete_are(a.T, c.T, force_noise**2 * g @ g.T, v)
        l_ref = p_ref @ c.T @ np.linalg.inv(c @ p_ref @ c.T + v)
        assert _relative(p[link], p_ref) < 1e-8
        assert _relative(l[link], l_ref) < 1e-8
        assert np.max(np.abs(np.linalg.eigvals(a @ (np.eye(len(a)) - l[link] @ c)))) < 1


def test_model_is_the_kernel(constants, model, motion):
    """A, B: one period of a rollout with constant voltages from a nonzero state, at rest;
    w: every period of the circle (β̇² zeroed, the term the model leaves out) with random
    held voltages, x_{n+1} = A x_n + B V_n + w_n. Both to 1e−10 relative."""
    rng = np.random.default_rng(1)
    q0, v0 = rng.normal(size=(3, 5)) * 1e-6, rng.normal(size=(3, 5)) * 1e-3
    volts = rng.uniform(-50, 50, size=(1, 3, 3))
    rest = Drive.at_rest(PARAMS.substeps, constants)
    state = PlantState(q=jnp.asarray(q0), q_dot=jnp.asarray(v0))
    run = rollout_jit(constants, rest, voltage_schedule, jnp.asarray(volts),
                      jnp.zeros((), jnp.int32), state)  # fmt: skip
    x0 = np.concatenate([q0, v0], -1)
    want = np.concatenate([run.state.q, run.state.q_dot], -1)
    got = np.einsum("lst,lt->ls", model.a, x0) + np.einsum("lsm,lm->ls", model.b, volts[0])
    assert _relative(got, want) < 1e-10

    drive = rigid_drive(motion, constants)
    drive = drive.replace(beta_d_sq=jnp.zeros_like(drive.beta_d_sq))
    n_c = drive.dq.shape[0] // PARAMS.substeps
    volts = rng.uniform(-50, 50, size=(n_c, 3, 3))
    run = rollout_jit(constants, drive, voltage_schedule, jnp.asarray(volts),
                      jnp.zeros((), jnp.int32), state, record=_record_state)  # fmt: skip
    q, q_dot = (np.asarray(x) for x in run.recorded)
    x = np.concatenate([q, q_dot], -1)  # (N_c, 3, 2r) at the samples
    x = np.concatenate([x, np.concatenate([run.state.q, run.state.q_dot], -1)[None]])
    w = np.asarray(period_forcing(constants, drive))
    pred = np.einsum("lst,nlt->nls", model.a, x[:-1])
    pred += np.einsum("lsm,nlm->nls", model.b, volts) + w
    assert _relative(pred, x[1:]) < 1e-10
    assert np.linalg.norm(w) > 0.1 * np.linalg.norm(x[1:])  # the forcing matters here


def _record_cost_volts(constants, sample):
    return sample.cost, sample.v_act


def _objective(constants, drive, effort, controller, params=None, state=None):
    """(loss_vib, J_e = loss_vib + e ΣV²) of a noise-free rollout (V the applied voltages)."""
    run = rollout_jit(constants, drive, controller, params, state, record=_record_cost_volts,
                      weights=WEIGHTS.vibration_only())  # fmt: skip
    cost, volts = (np.asarray(x) for x in run.recorded)
    return float(cost.sum()), float(cost.sum() + effort * np.sum(volts**2))


def test_lqg_reduces_loss_vib_and_approaches_the_bound(constants, motion):
    """Noise-free on the circle at e = 1e−5: LQG without preview reduces loss_vib against
    no control and against LQG without feedforward; J_e = loss_vib + e ΣV² falls with the
    preview P and, at P = 100 (past the whole motion), lies within 1 % above the bound's
    certified lower bound of min J_e (the bound is never beaten: its `lower` is a lower
    bound for every voltage sequence in the box).

    Measured: loss_vib / none 0.1798 (feedback only), 0.1481 (P = 0: the held forcing of
    the current sample), 0.0840 (P = 5), 0.0862 (P = 100; it buys its J_e with less voltage);
    J_e / lower 1.0041 at P = 100 (the stationary cost has no settling ramp and the
    model no β̇² term)."""
    effort = 1e-5
    drive = rigid_drive(motion, constants)
    none, _ = _objective(constants, drive, effort, no_control)
    feedback = lqg_params(constants, None, effort, weights=WEIGHTS)
    loss_fb, _ = _objective(constants, drive, effort, lqg, feedback, feedback.init_state())
    loss, objective = {}, {}
    for preview in (0, 5, 100):
        params = lqg_params(constants, motion, effort, preview=preview, weights=WEIGHTS)
        loss[preview], objective[preview] = _objective(
            constants, drive, effort, lqg, params, params.init_state()
        )
    lower = bound_front(constants, drive, None, [effort], WEIGHTS, box=False).lower[0]
    print(f"loss_vib / none: fb {loss_fb / none:.4f}, "
          + ", ".join(f"P={p} {v / none:.4f}" for p, v in loss.items())
          + f"; J_e / lower at P=100: {objective[100] / lower:.5f}")  # fmt: skip
    assert loss[0] < loss_fb < 0.2 * none
    assert objective[100] < objective[5] < objective[0]
    assert lower <= objective[100] < 1.01 * lower
