"""Joint tuning of a FIR feedforward and EMC's gains (`train.tune_ff`).

One quick-profile problem (0.3 s members of the training and validation splits, the
benchmark's 1 ms period, estimated velocity, 5 mV noise, preview 2) serves every test, so
its loss compiles once: (b) its gradient against central differences, then (d) the quick
tuning end to end through the candidate builder and its artefact, read back, run by the
harness, whose full objective on one member equals the tuning loss there.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import PointToPoint
from flexjax.control import emc_gains, modal_feedback
from flexjax.control.fir import FIR, fir_features, fir_with_feedback, taps_from_relative
from flexjax.geometry import HOME_POSE
from flexjax.loop import SensorNoise
from flexjax.plant import PlantState
from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
from flexjax.tuning import RobustBatch, controller_losses
from train.harness import make_member_set, noise_keys, run_classical
from train.harness.suite import _broadcast_plants
from train.learners import fir_emc as tune_ff

PREVIEW = 2


@pytest.fixture(scope="module")
def quick():
    suite = tune_ff.tuning_suite()
    r_ctrl = suite.config.controlled_modes(suite.nominal)
    start = emc_gains(
        suite.nominal, jnp.asarray(PAPER_RATIOS)[:, :r_ctrl], SIMULATION_WEIGHTING,
        velocity="estimated", cutoff_hz=suite.config.velocity_cutoff_hz(),
    )  # fmt: skip
    cache = tune_ff.TuningCache(start=start)
    problem = cache.problem(suite, "quick", PREVIEW)
    return suite, cache, problem


def _directions(tree, n: int, seed: int):
    rng = np.random.default_rng(seed)
    leaves, treedef = jax.tree.flatten(tree)
    for _ in range(n):
        d = [jnp.asarray(rng.normal(size=np.shape(x))) for x in leaves]
        norm = np.sqrt(sum(float(jnp.sum(x**2)) for x in d))
        yield jax.tree.unflatten(treedef, [x / norm for x in d])


def test_gradient_matches_central_differences(quick):
    """Three random unit directions in (θ, log EMC gains) at a point off the start (taps
    at every lag): the directional derivative of the jitted value-and-grad agrees with
    (L(p + h d) − L(p − h d)) / 2h, h = 1e−4, to a relative 1e−6 (float64; the loss is
    smooth there: no voltage reaches the amplifier's limit)."""
    _, _, problem = quick
    data = problem.sets.data["train"]
    effort = jnp.asarray(30.0)
    p0 = problem.tuning.init(problem.base, 0.7)
    rng = np.random.default_rng(0)
    p0 = p0.replace(relative=p0.relative + jnp.asarray(0.3 * rng.normal(size=p0.relative.shape)))
    value, grad = problem.value_and_grad(p0, data, effort)
    assert np.isfinite(float(value)) and float(value) > 0
    h = 1e-4
    for d in _directions(p0, 3, seed=1):
        analytic = sum(float(jnp.vdot(g, x)) for g, x in zip(jax.tree.leaves(grad),
                                                            jax.tree.leaves(d), strict=True))  # fmt: skip
        plus = problem.forward(jax.tree.map(lambda p, x: p + h * x, p0, d), data, effort)
        minus = problem.forward(jax.tree.map(lambda p, x: p - h * x, p0, d), data, effort)
        numeric = (float(plus) - float(minus)) / (2 * h)
        assert abs(analytic) > 1e-6 * float(value)  # a direction that changes the loss
        assert abs(analytic - numeric) <= 1e-6 * abs(numeric), (analytic, numeric)


def test_split_effort_sum_equals_the_kernels_objective(quick):
    """The FIR + EMC loss with the effort term added outside the kernel (effort ·
    T_c · Σ mean((V_a/V_ref)²), so that one compilation serves every effort) equals
    `flexjax.tuning.controller_losses` with the kernel summing the whole objective on the
    plant grid, member by member, at two efforts (float64 round-off)."""
    _, _, problem = quick
    data = problem.sets.data["train"]
    p0 = problem.tuning.init(problem.base, 0.7)
    fir, gains = problem.tuning.controller_params(p0, problem.canceller, problem.base,
                                                  data.features)  # fmt: skip
    axes = (FIR(taps=None, features=0, history=problem.tuning.history,
                preview=problem.tuning.preview), None)  # fmt: skip
    for effort in (0.1, 30.0):
        weights = dataclasses.replace(problem.weights, effort=effort)
        split = tune_ff.ff_emc_losses(p0, problem.tuning, problem.canceller, problem.base,
                                      data, weights)  # fmt: skip
        whole = controller_losses(
            fir_with_feedback(modal_feedback), (fir, gains), (fir.init_state(), gains.init_state()),
            data.batch, weights, controller_axes=axes, noise=data.noise,
        )  # fmt: skip
        assert np.all(np.asarray(whole) > 0)
        np.testing.assert_allclose(np.asarray(split), np.asarray(whole), rtol=1e-12, atol=0)


def _tiny_suite(suite):
    """`suite` with one set: a 0.3 s move on the nominal plant (a candidate's run)."""
    home = np.asarray(HOME_POSE)
    move = PointToPoint(start=jnp.asarray(home), end=jnp.asarray(home + [0.01, 0.0, 0.02]),
                        move_time=0.2, rest=0.1)  # fmt: skip
    plants = _broadcast_plants(suite.nominal, 1)
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    members, drive = make_member_set("tiny", [move], plants, suite.params, False, keys)
    return dataclasses.replace(suite, sets=[members], drives={"tiny": drive})


def test_quick_tuning_end_to_end(quick, tmp_path, monkeypatch):
    suite, cache, problem = quick
    artefact = tmp_path / "tuned_ff_emc.json"
    suite = _tiny_suite(suite)
    family = tune_ff.tuned_ff_emc_candidates(
        suite, PREVIEW, (30.0,), profile="quick", artefact=artefact, log=lambda *a: None,
        cache=cache,
    )  # fmt: skip
    stored = json.loads(artefact.read_text())
    assert stored["format"] == "flexjax-tuned-ff-emc"
    entry = tune_ff.load_artefact(artefact)[str(PREVIEW)]["30.0"]
    summary = entry["tuning"]
    assert summary["final_train_loss"] < 0.99 * summary["initial_train_loss"], summary
    assert summary["steps_done"] == tune_ff.PROFILES["quick"].steps
    assert summary["env_steps"] > 0 and summary["seconds"] > 0
    assert np.shape(entry["relative_taps"]) == (tune_ff.FIR_HISTORY + PREVIEW + 1, 3, 3, 3)
    assert np.shape(entry["g_q"]) == np.shape(entry["g_v"]) == (3, 2)
    assert set(summary["trajectory_hashes"]) == {"train", "validation"}

    # Read back, not retuned: the same parameters in the candidate's member inputs.
    def refuse(*args, **kwargs):
        raise AssertionError("the artefact should have been read, not retuned")

    monkeypatch.setattr(tune_ff, "tune_ff_emc", refuse)
    again = tune_ff.tuned_ff_emc_candidates(suite, PREVIEW, (30.0,), profile="quick",
                                            artefact=artefact)  # fmt: skip
    s = suite.set("tiny")
    (fir, gains), (index, _) = again[30.0].member_inputs(suite, s)
    assert isinstance(fir, FIR) and (fir.history, fir.preview) == (tune_ff.FIR_HISTORY, PREVIEW)
    taps = taps_from_relative(problem.canceller, jnp.asarray(entry["relative_taps"]))
    np.testing.assert_array_equal(fir.taps[0], taps)
    np.testing.assert_array_equal(gains.g_q[0], np.asarray(entry["g_q"]))
    expected = fir_features(suite.nominal, _motion(suite, s.trajectories[0]), tune_ff.R_FF)
    np.testing.assert_array_equal(fir.features[0], expected)
    assert index.shape == (1,)
    first = family[30.0].member_inputs(suite, s)
    np.testing.assert_array_equal(first[0][0].taps, fir.taps)

    # The harness runs it, and its feedforward acts: with the taps zeroed (the same
    # compiled rollout) the move vibrates more and the voltage is EMC's alone.
    candidate = again[30.0]
    records = run_classical(suite, "tiny", candidate)
    assert np.isfinite(records.cost).all()

    def without_taps(suite_, s_):
        (fir_, gains_), state_ = candidate.member_inputs(suite_, s_)
        return (fir_.replace(taps=jnp.zeros_like(fir_.taps)), gains_), state_

    feedback = run_classical(
        suite, "tiny", dataclasses.replace(candidate, member_inputs=without_taps)
    )
    assert records.cost_vib.sum() < 0.8 * feedback.cost_vib.sum()
    assert np.sqrt(np.mean(records.v_act**2)) > 2 * np.sqrt(np.mean(feedback.v_act**2))

    # The tuning loss is the harness's objective: on the same member (plant, plan, noise
    # draw), at effort 30, the loss of the tuned parameters equals the harness's full loss
    # (its kernel's vibration part plus its own voltage terms, `Records.cost`).
    effort = 30.0
    weights = dataclasses.replace(suite.config.weights, effort=effort)
    priced = dataclasses.replace(suite, config=dataclasses.replace(suite.config, weights=weights))
    harness_loss = float(run_classical(priced, "tiny", candidate).cost.sum())
    tuning = problem.tuning
    params = tune_ff.FFEMCParams(
        relative=jnp.asarray(entry["relative_taps"]) / tuning.tap_unit,
        emc=tuning.emc.init(gains.replace(g_q=gains.g_q[0], g_v=gains.g_v[0])),
    )
    at_rest = jax.tree.map(lambda x: x[None], PlantState.zeros(suite.nominal))  # (1, 3, r)
    data = tune_ff.TuningData(
        batch=RobustBatch(constants=s.constants, drive=suite.drives["tiny"], initial_state=at_rest),
        features=fir.features,
        noise=SensorNoise(sigma=jnp.full((1,), suite.config.sensor_noise), key=noise_keys(s)),
    )
    tuning_loss = float(problem.forward(params, data, jnp.asarray(effort)))
    print(f"tuning loss {tuning_loss!r}, harness loss {harness_loss!r}")
    assert tuning_loss == pytest.approx(harness_loss, rel=1e-9)
    assert tuning_loss > float(problem.forward(params, data, jnp.asarray(0.0))) * 1.01


def _motion(suite, trajectory):
    from flexjax import sample_motion

    p = suite.params
    return sample_motion(trajectory, p.geometry, p.dt, p.substeps)


def test_bad_arguments_are_refused(quick):
    suite, cache, problem = quick
    with pytest.raises(ValueError, match="preview"):
        tune_ff.build_problem(suite, -1, "quick", start=cache.start, sets=problem.sets)
    with pytest.raises(ValueError, match="profile"):
        tune_ff.build_problem(suite, 0, "default", start=cache.start, sets=problem.sets)
    with pytest.raises(ValueError, match="effort"):
        tune_ff.tune_ff_emc(suite, PREVIEW, -1.0, "quick", problem=problem)
