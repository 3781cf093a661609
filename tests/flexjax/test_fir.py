"""FIR feedforward of the planned forcing (`flexjax.control.fir`, MODEL.md §6).

(a) Initialised as the model-based canceller, its closed-loop rollout equals
`flexjax.control.feedforward`'s to round-off, alone and with EMC feedback (estimated
velocity, sensor noise), whatever its history and preview. (c) Its windows read samples
n − H … n + P, sample 0 before the start and the last sample past the end: checked on a
plan whose every entry names its sample, link and mode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import PlantParams, PointToPoint, model_constants, rigid_drive, sample_motion
from flexjax.control import (
    emc_gains,
    feedforward,
    feedforward_params,
    modal_feedback,
    with_feedback,
)
from flexjax.control.fir import (
    FIR,
    canceller_matrix,
    canceller_taps,
    fir_features,
    fir_feedforward,
    fir_params,
    fir_window,
    fir_with_feedback,
    taps_from_relative,
)
from flexjax.geometry import HOME_POSE
from flexjax.loop import SensorNoise, measure
from flexjax.plant import PlantState
from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
from tests.flexjax._reference import rollout_jit

HOME = np.asarray(HOME_POSE)
# A brisk 0.15 s move of 10 mm, 8 mm and 2°, then 0.05 s of rest: forcing of volts.
MOVE = PointToPoint(
    start=jnp.asarray(HOME),
    end=jnp.asarray(HOME + [0.010, -0.008, np.radians(2.0)]),
    move_time=0.15,
    rest=0.05,
)


@pytest.fixture(scope="module")
def scenario():
    params = PlantParams(control_period=1e-3)
    constants = model_constants(params)
    motion = sample_motion(MOVE, params.geometry, params.dt, params.substeps)
    return constants, motion, rigid_drive(motion, constants)


def _reading(constants):
    return measure(constants, PlantState.zeros(constants), jnp.zeros(()))


def test_canceller_initialisation_equals_feedforward(scenario):
    """Alone, and with EMC's feedback (estimated velocity) under 5 mV sensor noise (the
    same draw), a canceller-initialised FIR of history 2 and preview 4 gives the
    canceller's rollout to round-off."""
    constants, motion, drive = scenario
    ff = feedforward_params(constants, motion, 3)
    fir = fir_params(constants, motion, 3, history=2, preview=4)
    reference = rollout_jit(constants, drive, feedforward, ff, ff.init_state())
    v_ref = np.asarray(reference.recorded.v_act)
    assert np.sqrt(np.mean(v_ref**2)) > 0.5  # the move is forced: volts, not zeros
    run = rollout_jit(constants, drive, fir_feedforward, fir, fir.init_state())
    np.testing.assert_allclose(run.recorded.v_act, v_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(run.recorded.q, reference.recorded.q, rtol=1e-10, atol=1e-18)
    assert int(run.controller_state) == int(reference.controller_state)

    gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS)[:, :2], SIMULATION_WEIGHTING,
                      velocity="estimated", cutoff_hz=400.0)  # fmt: skip
    noise = SensorNoise(sigma=jnp.asarray(0.005), key=jax.random.PRNGKey(3))
    both = rollout_jit(
        constants, drive, with_feedback(modal_feedback), (ff, gains),
        (ff.init_state(), gains.init_state()), noise=noise,
    )  # fmt: skip
    assert fir_with_feedback(modal_feedback) is fir_with_feedback(modal_feedback)
    run = rollout_jit(
        constants, drive, fir_with_feedback(modal_feedback), (fir, gains),
        (fir.init_state(), gains.init_state()), noise=noise,
    )  # fmt: skip
    v_both = np.asarray(both.recorded.v_act)
    np.testing.assert_allclose(run.recorded.v_act, v_both, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(run.recorded.q, both.recorded.q, rtol=1e-9, atol=1e-18)
    assert np.max(np.abs(v_both - v_ref)) > 1e-3  # the feedback and the noise act


def test_relative_taps_of_identity_are_the_canceller(scenario):
    constants = scenario[0]
    relative = jnp.zeros((6, 3, 3, 3)).at[2].set(jnp.eye(3))
    taps = taps_from_relative(canceller_matrix(constants, 3), relative)
    np.testing.assert_allclose(taps, canceller_taps(constants, 3, 2, 3), rtol=1e-14)
    # u = −Θ f through the synthesizer: the modal forces λ_a A_aᵀ V of Θ = 0.5 I are −m f / 2.
    f = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)))
    volts = jnp.einsum("lmj,lj->lm", taps_from_relative(canceller_matrix(constants, 3),
                                                        0.5 * relative)[2], f)  # fmt: skip
    b = constants.actuator_constant[:, None, None] * constants.actuator_matrix  # (3, m, r)
    forces = jnp.einsum("lmr,lm->lr", b, volts)[:, :3]
    np.testing.assert_allclose(forces, -0.5 * constants.modal_mass[:, :3] * f, rtol=1e-10)


def _pattern(n_rows: int, r_ff: int = 3) -> jnp.ndarray:
    """features[n, l, j] = 1000 n + 10 l + j + 1: each entry names its sample."""
    n, link, j = np.meshgrid(np.arange(n_rows), np.arange(3), np.arange(r_ff), indexing="ij")
    return jnp.asarray(1000.0 * n + 10.0 * link + j + 1.0)


@pytest.mark.parametrize(("history", "preview"), [(0, 0), (0, 3), (2, 0), (2, 3)])
def test_windows_read_the_declared_samples(scenario, history, preview):
    constants = scenario[0]
    rows = 20  # N_c = 19
    features = _pattern(rows)
    k = history + preview + 1
    fir = FIR(taps=jnp.zeros((k, 3, 3, 3)), features=features, history=history, preview=preview)
    for n in (0, 1, 2, 7, 16, 18, 19, 30):
        expected = np.clip(np.arange(n - history, n + preview + 1), 0, rows - 1)
        read = np.asarray(fir_window(fir, jnp.asarray(n)))
        np.testing.assert_array_equal(read, np.asarray(features)[expected])
    # Explicit rows: at n = 1 with H = 2, P = 3 the window is 0, 0, 1, 2, 3, 4; at n = 18, 16 … 19, 19.
    if (history, preview) == (2, 3):
        np.testing.assert_array_equal(np.asarray(fir_window(fir, jnp.asarray(1)))[:, 0, 0] // 1000,
                                      [0, 0, 1, 2, 3, 4])  # fmt: skip
        np.testing.assert_array_equal(
            np.asarray(fir_window(fir, jnp.asarray(18)))[:, 0, 0] // 1000, [16, 17, 18, 19, 19, 19]
        )
    # Through the controller, sample after sample: a one-hot tap at window slot s (patch 0,
    # mode 0) outputs the feature of sample n − H + s on patch 0 of each link, 0 elsewhere.
    reading = _reading(constants)
    step = jax.jit(fir_feedforward)
    for slot in range(k):
        taps = jnp.zeros((k, 3, 3, 3)).at[slot, :, 0, 0].set(1.0)
        fir_s = fir.replace(taps=taps)
        state = fir_s.init_state()
        for n in range(rows + 2):
            volts, state = step(fir_s, state, reading)
            row = min(max(n - history + slot, 0), rows - 1)
            np.testing.assert_array_equal(np.asarray(volts)[:, 0], np.asarray(features)[row, :, 0])
            assert not np.any(np.asarray(volts)[:, 1:])
        assert int(state) == rows + 2


def test_preview_zero_never_reads_ahead(scenario):
    """Changing the plan after sample n changes V_n only when P ≥ 1; changing it before
    n − H never does."""
    constants = scenario[0]
    features = _pattern(20)
    reading = _reading(constants)
    n = 9
    ahead = features.at[n + 1 :].add(7.0)
    behind = features.at[: n - 2].add(7.0)
    rng = np.random.default_rng(2)
    for history, preview in ((0, 0), (2, 0), (2, 1)):
        k = history + preview + 1
        taps = jnp.asarray(rng.normal(size=(k, 3, 3, 3)))
        fir = FIR(taps=taps, features=features, history=history, preview=preview)
        v = fir_feedforward(fir, jnp.asarray(n), reading)[0]
        v_ahead = fir_feedforward(fir.replace(features=ahead), jnp.asarray(n), reading)[0]
        v_behind = fir_feedforward(fir.replace(features=behind), jnp.asarray(n), reading)[0]
        assert np.array_equal(np.asarray(v), np.asarray(v_ahead)) == (preview == 0)
        np.testing.assert_array_equal(v, v_behind)  # n − 3 and earlier: outside H = 2


def test_features_are_the_cancellers_forcing(scenario):
    constants, motion, _ = scenario
    from flexjax.control.feedforward import feedforward_forces

    ff = feedforward_params(constants, motion, 3)
    features = fir_features(constants, motion, 3)
    assert features.shape == (motion.t_samples.shape[0], 3, 3)
    for n in (0, 40, 120, features.shape[0] - 1):
        np.testing.assert_allclose(features[n], feedforward_forces(ff, jnp.asarray(n))[:, :3],
                                   rtol=1e-14, atol=0)  # fmt: skip
    assert float(jnp.max(jnp.abs(features[0]))) == 0.0  # at rest before the move


def test_params_are_checked(scenario):
    constants, motion, _ = scenario
    with pytest.raises(ValueError, match="r_ff=4"):
        fir_params(constants, motion, 4)
    with pytest.raises(ValueError, match="preview"):
        fir_params(constants, motion, 3, 0, -1)
    with pytest.raises(ValueError, match="taps have shape"):
        fir_params(constants, motion, 3, 1, 1, taps=jnp.zeros((2, 3, 3, 3)))
