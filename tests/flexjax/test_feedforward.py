"""Model-based feedforward (MODEL.md §6 "Feedforward and preview", §7 `qs_share`).

Expected values are computed here with NumPy from the constants' arrays, independently of
the controller: the rigid forcing f_j = (−ρ̈ sin(α − β) g0_j − β̈ g1_j)/m_j, the modal
forces u = λ_a A_aᵀ V of the patch voltages, and the cancelling voltages from
`np.linalg.solve`.

The closed-form check runs a slow rest-to-rest move, `MOVE`: a quintic point-to-point
of 15 mm, 10 mm and 2° over 1 s. Its acceleration is a smooth pulse whose spectrum lies
below a few Hz, against mode 1 at 92.5 Hz, so the response is quasi-static: q_j =
(f_j + u_j/m_j)/ω_j² for every mode (no control: qs_share = 0.99986, asserted).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import Drive, PlantParams, PointToPoint, model_constants, rigid_drive, sample_motion
from flexjax.control import (
    feedforward,
    feedforward_params,
    imsc_gains,
    modal_feedback,
    no_control,
    with_feedback,
)
from flexjax.geometry import HOME_POSE
from flexjax.loop import measure
from flexjax.plant import PlantState
from tests.flexjax._reference import rollout_jit

HOME = np.asarray(HOME_POSE)
MOVE = PointToPoint(
    start=jnp.asarray(HOME),
    end=jnp.asarray(HOME + [0.015, 0.010, np.radians(2.0)]),
    move_time=1.0,
    rest=0.05,
)
STILL = PointToPoint(start=jnp.asarray(HOME), end=jnp.asarray(HOME), move_time=0.01, rest=0.01)


def _scenario(control_period: float, trajectory=MOVE):
    params = PlantParams(control_period=control_period)
    constants = model_constants(params)
    motion = sample_motion(trajectory, params.geometry, params.dt, params.substeps)
    return constants, motion


def _forcing(constants, motion) -> np.ndarray:
    """f_j (N_c + 1, 3, r) per unit modal mass at the control samples (NumPy)."""
    s = motion.samples
    slider = np.asarray(s.rho_dd) * np.sin(np.asarray(constants.guide_angle) - np.asarray(s.beta))
    g0, g1, m = (np.asarray(x) for x in (constants.g0, constants.g1, constants.modal_mass))
    return -(slider[..., None] * g0 + np.asarray(s.beta_dd)[..., None] * g1) / m


def _forces_of(constants, volts) -> np.ndarray:
    """u = λ_a A_aᵀ V, (..., 3, r), of voltages (..., 3, m) (nominal patch gains)."""
    b = np.asarray(constants.actuator_constant)[:, None, None] * np.asarray(
        constants.actuator_matrix
    )
    return np.einsum("lmr,...lm->...lr", b, volts)


def _cancelling_volts(constants, f: np.ndarray, r_ff: int) -> np.ndarray:
    """V (..., 3, m) with u_j = −m_j f_j on modes j < r_ff: the solve when r_ff = m, the
    minimum-norm solution Bᵀ (B Bᵀ)⁻¹ F when r_ff < m (B = λ_a A_a[:, :r_ff]ᵀ)."""
    m = np.asarray(constants.modal_mass)[:, :r_ff]
    volts = []
    for link in range(3):
        b = float(constants.actuator_constant[link]) * np.asarray(constants.actuator_matrix[link])
        b = b[:, :r_ff].T  # (r_ff, m)
        target = (-m[link] * f[..., link, :r_ff]).T  # (r_ff, N)
        if b.shape[0] == b.shape[1]:
            volts.append(np.linalg.solve(b, target).T)
        else:
            volts.append((b.T @ np.linalg.solve(b @ b.T, target)).T)
    return np.stack(volts, axis=-2)


def _tip(constants, q) -> np.ndarray:
    return np.einsum("...lr,lr->...l", np.asarray(q), np.asarray(constants.tip_shapes))


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.mark.parametrize("control_period", [1e-4, 1e-3])
def test_canceller_matches_the_quasi_static_closed_form(control_period):
    """Reduction of the RMS tip deflection during the motion, simulated against the closed
    form w = Σ_j Y_j(L) (f_j + u_j/m_j)/ω_j², zero on the cancelled modes and the
    spillover of u = λ_a A_aᵀ V on the others.

    The hold: V_n is held over the period while f rises, so mode j sees f(t) − f(t_n),
    whose slow part is a half-sample lag, q_j ≈ ḟ_j T_c/(2ω_j²). By the triangle
    inequality its tip RMS bounds what it can move the reduction: 0.036 pp at the
    default 0.1 ms, which the 0.05 pp tolerance covers, but 0.36 pp at the benchmark's
    1 ms (measured: −0.18 pp for r_ff = 3). At 1 ms the closed form therefore carries the
    lag term, and agrees to 0.01 pp (measured 0.006 pp); without it, it must not.
    """
    constants, motion = _scenario(control_period)
    drive = rigid_drive(motion, constants)
    moving = np.asarray(motion.since_stop_samples)[:-1] < 0
    omega, y = np.asarray(constants.omega), np.asarray(constants.tip_shapes)
    f = _forcing(constants, motion)[:-1]  # the rollout's samples n < N_c
    q_qs = f / omega**2
    none = rollout_jit(constants, drive, no_control)
    w_none = _tip(constants, none.recorded.q)[moving]
    assert _rms(_tip(constants, q_qs)[moving]) / _rms(w_none) > 0.999  # quasi-static
    reductions = {}
    for r_ff in (3, 2):
        ff = feedforward_params(constants, motion, r_ff)
        run = rollout_jit(constants, drive, feedforward, ff, ff.init_state())
        simulated = 1 - _rms(_tip(constants, run.recorded.q)[moving]) / _rms(w_none)
        u = _forces_of(constants, _cancelling_volts(constants, f, r_ff))
        q_cf = (f + u / np.asarray(constants.modal_mass)) / omega**2
        q_cf[..., :r_ff] = 0.0  # u cancels f there exactly (checked in the next test)
        closed = 1 - _rms(_tip(constants, q_cf)[moving]) / _rms(_tip(constants, q_qs)[moving])
        lagged = q_cf.copy()
        lagged[..., :r_ff] = np.gradient(f, control_period, axis=0)[..., :r_ff] * (
            control_period / (2 * omega[:, :r_ff] ** 2)
        )
        with_lag = 1 - _rms(np.einsum("nlr,lr->nl", lagged, y)[moving]) / _rms(
            _tip(constants, q_qs)[moving]
        )
        reductions[r_ff] = (100 * simulated, 100 * closed, 100 * with_lag)
        hold = _rms(np.einsum("nlr,lr->nl", lagged - q_cf, y)[moving]) / _rms(w_none)
        if control_period <= 1e-4:
            assert hold < 5e-4  # the triangle-inequality bound the tolerance rests on
            assert abs(simulated - closed) < 5e-4, reductions
        else:
            assert abs(simulated - with_lag) < 1e-4, reductions
    print(f"T_c = {control_period:g} s: reduction % (simulated, closed form, with lag)", reductions)
    # The prototype's figures (99.8 % and 99.0 %) are the closed form's, to 0.05 pp.
    assert abs(reductions[3][1] - 99.8) < 0.05 and abs(reductions[2][1] - 99.0) < 0.05
    if control_period > 1e-4:  # the 1 ms hold costs mode 1–3 cancellation a visible share
        assert reductions[3][1] - reductions[3][0] > 0.1


@pytest.mark.parametrize("r_ff", [1, 2, 3])
def test_voltages_give_minus_m_f_on_the_cancelled_modes(r_ff):
    constants, motion = _scenario(1e-3)
    ff = feedforward_params(constants, motion, r_ff)
    f = _forcing(constants, motion)
    state = ff.init_state()
    m = np.asarray(constants.modal_mass)
    reading = measure(constants, PlantState.zeros(constants), jnp.zeros(()))
    for n in (0, 137, 500, 863):
        state = jnp.asarray(n, jnp.int32)
        volts, after = feedforward(ff, state, reading)
        assert int(after) == n + 1
        want = -m[:, :r_ff] * f[n, :, :r_ff]
        got = _forces_of(constants, np.asarray(volts))[:, :r_ff]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
        if r_ff == 3:  # m = r_ff: the unique voltages
            np.testing.assert_allclose(volts, _cancelling_volts(constants, f[n], 3), rtol=1e-10)


def test_canceller_is_silent_at_rest():
    constants, motion = _scenario(1e-3, STILL)
    ff = feedforward_params(constants, motion, 3)
    n_c = motion.t_samples.shape[0] - 1
    run = rollout_jit(
        constants, Drive.at_rest(n_c * constants.substeps, constants), feedforward, ff,
        ff.init_state(),
    )  # fmt: skip
    assert not np.any(np.asarray(run.recorded.v_act))
    assert not np.any(np.asarray(run.state.q)) and int(run.controller_state) == n_c


def test_with_feedback_adds_the_voltages():
    constants, motion = _scenario(1e-3)
    ff = feedforward_params(constants, motion, 3)
    fb = imsc_gains(constants, 3, 3.39e-3)
    combined = with_feedback(modal_feedback)
    assert with_feedback(modal_feedback) is combined  # one function: jit compiles once
    q = jnp.asarray(np.random.default_rng(0).normal(size=(3, 5)) * 1e-5)
    reading = measure(constants, PlantState(q=q, q_dot=100 * q), jnp.asarray(0.3))
    volts, (n, fb_state) = combined((ff, fb), (jnp.asarray(300, jnp.int32), None), reading)
    v_ff, _ = feedforward(ff, jnp.asarray(300, jnp.int32), reading)
    v_fb, _ = modal_feedback(fb, None, reading)
    np.testing.assert_allclose(volts, v_ff + v_fb, rtol=1e-14)
    assert int(n) == 301 and fb_state is None


def test_params_are_checked():
    constants, motion = _scenario(1e-3)
    with pytest.raises(ValueError, match="r_ff=4"):
        feedforward_params(constants, motion, 4)  # more modes than the m = 3 patches
    with pytest.raises(ValueError, match="control period"):
        feedforward_params(model_constants(PlantParams()), motion, 3)
