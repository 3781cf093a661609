"""flexjax.tuning and flexjax.gains_file: parametrisations, robust batches, gradients
against finite differences, the optimisation loop (with rejected non-finite steps), and
the gains file (round trip, refusals)."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax.control.emc import emc_gains, imsc_gains
from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.gains_file import GainsFileError, load_gains, save_gains
from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING, paper_experiment_emc
from flexjax.randomize import DRAWN_LEAVES, PlantSpread, draw_many
from flexjax.rollout import record_cost, rollout_batch
from flexjax.tuning import (
    EMCTuning,
    IMSCTuning,
    InitialDisturbance,
    OptimizerConfig,
    RobustBatch,
    WeightingTuning,
    build_batch,
    controller_losses,
    make_loss,
    optimize,
    rollout_losses,
)

pytest.importorskip("optax")

HORIZON_S = 0.06  # 600 control samples: a divisor of 50 for checkpointing
CHECKPOINT = 50


def tiny_trajectories(seed: int) -> list:
    """Two short, strongly exciting moves (a fast point-to-point, a random smooth)."""
    rng = np.random.default_rng(seed)
    home = np.asarray(fj.geometry.HOME_POSE)
    end = home + np.append(rng.uniform(-0.015, 0.015, 2), 0.0)
    return [
        fj.PointToPoint(start=jnp.asarray(home), end=jnp.asarray(end), move_time=0.03, rest=0.03),
        fj.RandomSmooth.sample(jax.random.key(seed), motion_time=0.04, t_window=0.01, rest=0.02),
    ]


def tiny_batch(params, constants, seed: int, n_plants: int = 2):
    plants = draw_many(jax.random.key(seed), constants, n_plants)
    return build_batch(
        params.geometry, constants, tiny_trajectories(seed), plants, seed, HORIZON_S,
        InitialDisturbance(fraction=0.5),
    )  # fmt: skip


@pytest.fixture(scope="module")
def emc(constants):
    return emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)


@pytest.fixture(scope="module")
def batch(params, constants):
    return tiny_batch(params, constants, seed=3)


# --------------------------------------------------------------------------- parametrisations


@pytest.mark.parametrize("positivity", ["log", "softplus"])
def test_emc_round_trip(emc, positivity):
    tuning = EMCTuning(positivity=positivity)
    back = tuning.gains(tuning.init(emc), emc)
    np.testing.assert_allclose(back.g_q, emc.g_q, rtol=1e-12)
    np.testing.assert_allclose(back.g_v, emc.g_v, rtol=1e-12)
    np.testing.assert_array_equal(back.filter, emc.filter)
    described = tuning.describe(tuning.init(emc))
    np.testing.assert_allclose(described["ratios"], PAPER_RATIOS, rtol=1e-12)


@pytest.mark.parametrize("positivity", ["log", "softplus"])
def test_imsc_round_trip(constants, positivity):
    gains = imsc_gains(constants, 3, SIMULATION_WEIGHTING)
    tuning = IMSCTuning(positivity=positivity)
    back = tuning.gains(tuning.init(gains), gains)
    np.testing.assert_allclose(back.g_q, gains.g_q, rtol=1e-12)
    np.testing.assert_allclose(back.g_v, gains.g_v, rtol=1e-12)


@pytest.mark.parametrize("with_ratios", [False, True])
def test_weighting_round_trip(constants, with_ratios):
    weighting = 2.1e-3
    if with_ratios:
        gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=weighting)
        tuning = WeightingTuning(ratios=PAPER_RATIOS)
    else:
        gains = imsc_gains(constants, 3, weighting)
        tuning = WeightingTuning()
    params = tuning.init(gains)
    np.testing.assert_allclose(float(tuning.weighting(params)), weighting, rtol=1e-10)
    back = tuning.gains(params, gains)
    np.testing.assert_allclose(back.g_q, gains.g_q, rtol=1e-10)
    np.testing.assert_allclose(back.g_v, gains.g_v, rtol=1e-10)


@pytest.mark.parametrize(
    "tuning", [EMCTuning(), EMCTuning(positivity="softplus"), IMSCTuning(), WeightingTuning()]
)
def test_any_parameters_give_positive_gains(emc, tuning):
    params = tuning.init(emc if not isinstance(tuning, WeightingTuning) else imsc_like(emc))
    rng = np.random.default_rng(0)
    for _ in range(5):
        shaken = jax.tree.map(lambda x: x + rng.normal(scale=4.0, size=np.shape(x)), params)
        gains = tuning.gains(shaken, emc)
        assert np.all(np.asarray(gains.g_q) > 0) and np.all(np.asarray(gains.g_v) > 0)
        assert np.all(np.isfinite(gains.g_q)) and np.all(np.isfinite(gains.g_v))


def imsc_like(emc: ModalGains) -> ModalGains:
    g_q, g_v = fj.control.lqr_gains(emc.omega, SIMULATION_WEIGHTING)
    return emc.replace(g_q=g_q, g_v=g_v)


def test_init_refuses_gains_it_cannot_represent(constants, emc):
    with pytest.raises(ValueError, match="mode-1 g_q"):
        EMCTuning().init(paper_experiment_emc(constants))  # links 2, 3 have zero gains
    with pytest.raises(ValueError, match="not EMC-shaped"):
        EMCTuning().init(imsc_gains(constants, 3, SIMULATION_WEIGHTING))
    with pytest.raises(ValueError, match="LQR"):
        WeightingTuning().init(emc.replace(g_v=emc.g_v * 2))
    with pytest.raises(ValueError, match="positivity"):
        EMCTuning(positivity="square")


# --------------------------------------------------------------------------- batches


def test_batch_members_use_their_own_plant(params, constants, batch):
    robust, members = batch
    assert robust.size == 4 and robust.n_samples == round(HORIZON_S / params.control_period)
    plants = draw_many(jax.random.key(3), constants, 2)
    trajectories = tiny_trajectories(3)
    for b, m in enumerate(members):
        assert (m.trajectory, m.plant) == (b // 2, b % 2)
        for name in DRAWN_LEAVES:
            drawn = getattr(plants, name)[m.plant]
            np.testing.assert_array_equal(getattr(robust.constants, name)[b], drawn)
    np.testing.assert_array_equal(robust.constants.sensor_matrix, constants.sensor_matrix)
    motion = fj.sample_motion(
        trajectories[1], params.geometry, params.dt, params.substeps, duration=HORIZON_S
    )
    plant = plants.replace(**{name: getattr(plants, name)[1] for name in DRAWN_LEAVES})
    np.testing.assert_allclose(robust.drive.dq[3], fj.rigid_drive(motion, plant).dq, rtol=1e-12)
    disturbed = np.abs(np.asarray(robust.initial_state.q_dot)).max(axis=(1, 2)) > 0
    assert disturbed.tolist() == [m.disturbed for m in members]


# --------------------------------------------------------------------------- gradients


def _fd_gradient(f, params, h: float):
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    grad = np.zeros(flat.shape)
    for i in range(flat.size):
        e = np.zeros(flat.shape)
        e[i] = h
        grad[i] = (float(f(unravel(flat + e))) - float(f(unravel(flat - e)))) / (2 * h)
    return grad


@pytest.mark.parametrize("name", ["emc", "imsc", "weighting"])
def test_gradient_matches_central_differences(emc, batch, name):
    robust, _ = batch
    if name == "emc":
        tuning, start = EMCTuning(), emc
    elif name == "imsc":
        tuning, start = IMSCTuning(), emc
    else:
        tuning, start = WeightingTuning(ratios=PAPER_RATIOS), emc
    params = tuning.init(start)
    # Stronger gains than the paper's, so that every parameter matters.
    params = jax.tree.map(lambda x: x + 0.7, params)
    loss = jax.jit(make_loss(tuning, start, checkpoint_every=CHECKPOINT))
    value, grad = jax.jit(
        jax.value_and_grad(make_loss(tuning, start, checkpoint_every=CHECKPOINT))
    )(params, robust)
    assert math.isfinite(float(value)) and float(value) > 0
    fd = _fd_gradient(lambda p: loss(p, robust), params, h=1e-4)
    ad = np.asarray(jax.flatten_util.ravel_pytree(grad)[0])
    error = np.linalg.norm(ad - fd) / np.linalg.norm(fd)
    assert error <= 1e-5, (error, ad, fd)
    assert np.all(ad != 0)


def test_checkpointed_and_plain_gradients_agree(emc, batch):
    robust, _ = batch
    tuning = EMCTuning()
    params = tuning.init(emc)
    grads = [
        jax.jit(jax.grad(make_loss(tuning, emc, checkpoint_every=c)))(params, robust)
        for c in (None, 10, CHECKPOINT)
    ]
    flat = [np.asarray(jax.flatten_util.ravel_pytree(g)[0]) for g in grads]
    for other in flat[1:]:
        np.testing.assert_allclose(other, flat[0], rtol=1e-11, atol=0)


def _every_leaf_losses(gains, robust: RobustBatch):
    """The members' losses with every leaf of the constants batched (B copies of the
    shared ones): the slow, obvious way."""
    stacked = robust.constants.replace(
        **{
            f.name: jnp.broadcast_to(getattr(robust.constants, f.name),
                                     (robust.size, *jnp.shape(getattr(robust.constants, f.name))))
            for f in dataclasses.fields(robust.constants)
            if not f.metadata.get("static") and f.name not in DRAWN_LEAVES
        }
    )  # fmt: skip
    result = rollout_batch(
        stacked, robust.drive, modal_feedback, gains, gains.init_state(), robust.initial_state,
        record_cost, in_axes={"constants": 0, "drive": 0, "initial_state": 0},
    )  # fmt: skip
    return jnp.sum(result.recorded, axis=-1)


def test_drawn_leaves_batch_equals_every_leaf_batched(emc, batch):
    """`rollout_losses` (only the drawn leaves batched, the rest shared) equals the same
    rollouts with every constants leaf batched: same losses, same gradients."""
    robust, _ = batch
    tuning = EMCTuning()
    params = jax.tree.map(lambda x: x + 0.5, tuning.init(emc))

    def slow(p):
        return jnp.mean(_every_leaf_losses(tuning.gains(p, emc), robust))

    fast = jax.jit(jax.value_and_grad(make_loss(tuning, emc)))(params, robust)
    reference = jax.jit(jax.value_and_grad(slow))(params)
    np.testing.assert_allclose(fast[0], reference[0], rtol=1e-13)
    for a, b in zip(jax.tree.leaves(fast[1]), jax.tree.leaves(reference[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-17)


def test_drawn_leaves_batch_with_substeps(params, emc):
    """Two plant steps per control period: still equal to every leaf batched."""
    slow_control = params.replace(control_period=2 * params.dt)
    constants = fj.model_constants(slow_control)
    robust, _ = tiny_batch(slow_control, constants, seed=5)
    assert robust.n_samples == round(HORIZON_S / slow_control.control_period)
    gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)
    np.testing.assert_allclose(
        jax.jit(rollout_losses)(gains, robust),
        jax.jit(_every_leaf_losses)(gains, robust),
        rtol=1e-13,
    )


def test_shared_drive_batch(params, constants, emc):
    motion = fj.sample_motion(
        tiny_trajectories(0)[0], params.geometry, params.dt, params.substeps, duration=HORIZON_S
    )
    drive = fj.rigid_drive(motion, constants)
    plants = draw_many(jax.random.key(1), constants, 3, PlantSpread.none())
    state = fj.PlantState(q=jnp.zeros((3, 3, 5)), q_dot=jnp.zeros((3, 3, 5)))
    shared = RobustBatch(constants=plants, drive=drive, initial_state=state, shared_drive=True)
    losses = jax.jit(rollout_losses)(emc, shared)
    own = RobustBatch(
        constants=plants,
        drive=jax.tree.map(lambda x: jnp.broadcast_to(x, (3, *x.shape)), drive),
        initial_state=state,
    )
    np.testing.assert_allclose(losses, jax.jit(rollout_losses)(emc, own), rtol=1e-13)
    np.testing.assert_allclose(losses, losses[0], rtol=1e-13)  # zero tolerances: one plant


def test_rollout_losses_is_the_summed_record_cost(emc, batch):
    """The modal-feedback case of `controller_losses` (no effort given: the kernel's own
    sum of the objective) is the sum of `record_cost` of one `rollout_batch`."""
    robust, _ = batch
    run = rollout_batch(robust.constants, robust.drive, modal_feedback, emc, emc.init_state(),
                        robust.initial_state, record_cost, in_axes=robust.in_axes)  # fmt: skip
    want = np.asarray(run.recorded).sum(-1)  # NumPy's summation order: to round-off
    for got in (
        rollout_losses(emc, robust),
        controller_losses(modal_feedback, emc, emc.init_state(), robust),
    ):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-14, atol=0)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(jnp.sum(run.recorded, -1)))


# --------------------------------------------------------------------------- the loop


def test_tuning_lowers_training_and_held_out_loss(params, constants, emc, batch):
    robust, _ = batch
    validation, _ = tiny_batch(params, constants, seed=11)
    held_out, _ = tiny_batch(params, constants, seed=23)
    tuning = EMCTuning()
    loss = make_loss(tuning, emc, checkpoint_every=CHECKPOINT)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    forward = jax.jit(loss)
    params0 = tuning.init(emc)
    result = optimize(
        lambda p: value_and_grad(p, robust),
        params0,
        OptimizerConfig(steps=8, learning_rate=0.1, eval_every=2, patience=3),
        validate=lambda p: forward(p, validation),
    )
    assert result.final_loss < 0.95 * result.initial_loss
    assert result.best_validation < result.initial_validation
    assert result.best_step > 0 and not result.rejected
    assert float(forward(result.params, held_out)) < float(forward(params0, held_out))


def _quadratic_with_nan(limit: float, where: str):
    """Loss Σ (x − 3)², NaN in the loss (or only in the gradient) once any x > limit."""

    def value_and_grad(x):
        bad = jnp.any(x > limit)
        loss = jnp.sum((x - 3.0) ** 2)
        grad = 2 * (x - 3.0)
        if where == "loss":
            loss = jnp.where(bad, jnp.nan, loss)
        else:
            grad = jnp.where(bad, jnp.nan, grad)
        return loss, grad

    return value_and_grad


@pytest.mark.parametrize("where", ["loss", "gradient"])
def test_non_finite_steps_are_rejected(where):
    seen = []
    config = OptimizerConfig(
        steps=30, learning_rate=0.8, schedule="constant", clip_norm=None, max_rejections=30
    )
    result = optimize(_quadratic_with_nan(2.5, where), jnp.zeros(2), config, callback=seen.append)
    assert result.rejected, "a step past x = 2.5 must have been tried"
    reasons = {r.reason for r in result.rejected}
    assert reasons == {f"non-finite {where}"}
    assert [r.step for r in seen] == [r.step for r in result.history]
    assert np.all(np.asarray(result.params) <= 2.5)  # never written into the result
    assert all(math.isfinite(r.loss) for r in result.history if r.accepted)
    scales = [r.step_scale for r in result.history]
    assert min(scales) < 1.0  # retried with a smaller update
    assert result.final_loss < result.initial_loss


def test_too_many_rejections_stop_the_loop():
    config = OptimizerConfig(steps=50, learning_rate=5.0, schedule="constant", clip_norm=None,
                             max_rejections=3, backtrack=0.9)  # fmt: skip
    result = optimize(_quadratic_with_nan(0.5, "loss"), jnp.zeros(1), config)
    assert result.stopped == "rejections" and len(result.rejected) == 3
    assert float(result.params[0]) == 0.0


def test_non_finite_start_is_an_error():
    with pytest.raises(ValueError, match="starting parameters"):
        optimize(_quadratic_with_nan(-1.0, "loss"), jnp.zeros(1), OptimizerConfig(steps=2))


def test_early_stopping_returns_the_best_parameters():
    value_and_grad = _quadratic_with_nan(10.0, "loss")
    calls = []

    def validate(x):  # gets worse as training proceeds
        calls.append(float(x[0]))
        return 1.0 + float(x[0])

    config = OptimizerConfig(steps=40, learning_rate=0.1, eval_every=2, patience=2)
    result = optimize(value_and_grad, jnp.zeros(1), config, validate=validate)
    assert result.stopped == "early stopping"
    assert result.best_step == 0 and float(result.params[0]) == 0.0
    assert len(result.history) == 4 and len(calls) == 3


@pytest.mark.parametrize("schedule", ["constant", "cosine", "exponential", "warmup_cosine"])
def test_schedules_and_clipping(schedule):
    config = OptimizerConfig(steps=60, learning_rate=0.2, schedule=schedule, warmup_steps=5,
                             clip_norm=0.5)  # fmt: skip
    result = optimize(_quadratic_with_nan(10.0, "loss"), jnp.zeros(2), config)
    assert result.final_loss < 0.5 * result.initial_loss


def test_optimizer_config_is_validated():
    for bad in ({"steps": -1}, {"learning_rate": 0.0}, {"clip_norm": -1.0}, {"schedule": "x"}):
        with pytest.raises(ValueError):
            OptimizerConfig(**bad)


# --------------------------------------------------------------------------- gains file


def test_gains_file_round_trips_exactly(tmp_path, constants, emc):
    tuned = EMCTuning().gains(jax.tree.map(lambda x: x + 0.123456789, EMCTuning().init(emc)), emc)
    path = save_gains(
        tmp_path / "g" / "gains.json",
        tuned,
        constants,
        parametrisation={"name": "emc"},
        configuration={"seed": 1, "settling": math.inf},
    )
    loaded = load_gains(path, constants, r_ctrl=3)
    np.testing.assert_array_equal(loaded.g_q, np.asarray(tuned.g_q))
    np.testing.assert_array_equal(loaded.g_v, np.asarray(tuned.g_v))
    rebuilt = loaded.modal_gains(constants)
    for a, b in zip(jax.tree.leaves(rebuilt), jax.tree.leaves(tuned), strict=True):
        np.testing.assert_array_equal(a, b)
    assert rebuilt.velocity == tuned.velocity == "ideal"
    assert loaded.library_version == fj.__version__
    assert loaded.configuration == {"seed": 1, "settling": "inf"}
    assert [p.name for p in path.parent.iterdir()] == ["gains.json"]  # no temp file left
    save_gains(path, emc, constants)  # overwrite in place
    np.testing.assert_array_equal(load_gains(path).g_q, np.asarray(emc.g_q))


def test_failed_write_keeps_the_old_file(tmp_path, constants, emc):
    path = save_gains(tmp_path / "gains.json", emc, constants)
    before = path.read_text()
    with pytest.raises(GainsFileError, match="non-finite"):
        save_gains(path, emc.replace(g_q=emc.g_q.at[0, 0].set(jnp.nan)), constants)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["gains.json"]


def _edited(tmp_path, source, edit) -> str:
    payload = json.loads(source.read_text())
    edit(payload)
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(payload))
    return path


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda p: p.update(format_version=2), "format_version 2 is not supported"),
        (lambda p: p.update(format_version="1"), "format_version '1'"),
        (lambda p: p.update(format="other"), "format 'other'"),
        (lambda p: p.update(library_version="one"), "library_version 'one'"),
        (lambda p: p.pop("library_version"), "library_version None"),
        (lambda p: p["plant"].update(n_links=2), "2 links"),
        (lambda p: p["controller"].update(g_q=[[1.0, 2.0]] * 3), r"g_q has shape \(3, 2\)"),
        (lambda p: p["controller"]["g_v"][0].__setitem__(0, -1.0), "g_v must be finite and ≥ 0"),
    ],
)
def test_bad_gains_files_are_refused(tmp_path, constants, emc, edit, match):
    good = save_gains(tmp_path / "gains.json", emc, constants)
    with pytest.raises(GainsFileError, match=match):
        load_gains(_edited(tmp_path, good, edit), constants)


def test_gains_for_another_plant_are_refused(tmp_path, params, constants, emc):
    path = save_gains(tmp_path / "gains.json", emc, constants)
    fewer_modes = fj.model_constants(params.replace(modal=fj.ModalParams(r_sim=4, r_ctrl=3)))
    with pytest.raises(
        GainsFileError, match=r"5 simulated modes per link \(r_sim\), this plant has 4"
    ):
        load_gains(path, fewer_modes)
    two_patches = fj.model_constants(params.replace(patches=fj.PatchParams(centers=(0.05, 0.15))))
    with pytest.raises(
        GainsFileError, match="3 sensor/actuator patches per link, this plant has 2"
    ):
        load_gains(path, two_patches)
    with pytest.raises(GainsFileError, match="control 3 modes per link, this controller 2"):
        load_gains(path, constants, r_ctrl=2)
    with pytest.raises(GainsFileError, match="r_sim"):
        load_gains(path).modal_gains(fewer_modes)
    with pytest.raises(GainsFileError, match="cannot be read"):
        load_gains(tmp_path / "missing.json")
