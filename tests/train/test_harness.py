"""The evaluation harness: one test for every controller, both paths agree, and
MODEL.md §7's metrics (tip deflection, losses, score, qs_share, the limit cycle) against
direct flexjax rollouts and closed forms."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from envs.functional import EnvConfig, episode_key
from envs.types import SENSOR_SCALE_V
from flexjax.control import modal_feedback, no_control
from flexjax.control.emc import imsc_gains
from flexjax.loop import SensorNoise
from flexjax.metrics import DIVERGENCE_REASONS, NO_CONTROL_KEYS, bootstrap_interval, metric_keys
from flexjax.plant import sensor_voltages
from flexjax.randomize import DRAWN_LEAVES, PlantSpread
from flexjax.trajectories import PaperCircle, check_disjoint, trajectory_hash
from tests.flexjax._reference import (
    circle_joint_motion,
    layout,
    measured_omega,
    modal_integrals_closed_form,
    mode_shape,
    pinned_free_roots,
)
from train import harness as H
from train.benchmark import __main__ as benchmark
from train.benchmark.candidates import classical_candidates
from train.harness.suite import _residual_periods
from train.learners import emc as tune
from train.learners import sb3 as rl
from train.learners.emc import TUNING_SEED

ROOT = Path(__file__).resolve().parents[2]
SMALL = dict(n_random_smooth=1, n_point_to_point=1, n_perturbed=1)
QUIET = dict(SMALL, sensor_noise=0.0)  # noise-free (MODEL.md §7's default is 5 mV)
SIGMA = 5e-3  # MODEL.md §7's default sensor noise for comparisons, V
LOW_LAMBDA = 1e-5  # IMSC's weighting that limit-cycles at the rail (MODEL.md §7)
# MODEL.md §5's plant spread (relative half-widths), per drawn leaf.
SPREAD = {"omega": 0.05, "zeta": 0.20, "sensor_gain": 0.10, "actuator_gain": 0.10}


@pytest.fixture(scope="module")
def suite():
    """Noise-free members."""
    return H.make_suite(H.HarnessConfig(**QUIET))


@pytest.fixture(scope="module")
def noisy():
    """The same members, read with the default sensor noise: MODEL.md §7's σ = 5 mV."""
    config = H.HarnessConfig(**SMALL)
    assert config.sensor_noise == SIGMA
    return H.make_suite(config)


@pytest.fixture(scope="module")
def classical(suite):
    return classical_candidates(suite)


def _imsc_low_lambda(suite) -> H.Classical:
    c = suite.nominal
    r_ctrl = suite.config.controlled_modes(c)
    gains = imsc_gains(c, r_ctrl, LOW_LAMBDA, "estimated", suite.config.velocity_cutoff_hz())
    return H.Classical(modal_feedback, gains, gains.init_state())


@pytest.fixture(scope="module")
def evaluation(suite, classical):
    """none, paper EMC and IMSC at λ = 1e−5 on every set (noise-free), records kept."""
    candidates = {"paper_emc": classical["paper_emc"], "imsc_low": _imsc_low_lambda(suite)}
    return H.evaluate(suite, candidates, keep_records=True)


def _numbers(run: dict) -> dict[str, float]:
    """The float metrics of a run, without the keys that only no control carries."""
    return {
        k: v
        for k, v in run.items()
        if isinstance(v, float) and k.split(".")[0] not in NO_CONTROL_KEYS
    }


def _worst_relative_difference(evaluation: H.Evaluation, a: str, b: str) -> float:
    """The largest relative difference between the metrics of candidates a and b over
    every member of every set (exact equality required where a value is 0 or inf)."""
    worst = 0.0
    for name in evaluation.runs[a]:
        for x, y in zip(evaluation.runs[a][name], evaluation.runs[b][name], strict=True):
            x, y = _numbers(x), _numbers(y)
            assert x.keys() == y.keys() and len(x) > 20
            for key, value in x.items():
                if "_pct" in key:  # 100 (1 − A / A_ref): compare A / A_ref
                    worst = max(worst, abs(y[key] - value) / 100)
                elif math.isfinite(value) and value != 0:
                    worst = max(worst, abs(y[key] - value) / abs(value))
                else:
                    assert y[key] == value, key
    return worst


def test_zero_policy_through_the_env_scores_as_no_control(suite):
    """A policy of zeros, stepped through envs.functional, and "none" on rollout_batch:
    every metric and the loss agree to round-off on every set (perturbed plants too). The
    score of no control is exactly 1 (its loss_vib over itself), the zero policy's is 1 to
    round-off."""
    evaluation = H.evaluate(suite, {"zero": H.zero_policy()})
    assert _worst_relative_difference(evaluation, "none", "zero") <= 1e-9
    for name in evaluation.runs["none"]:
        for none, zero in zip(evaluation.runs["none"][name], evaluation.runs["zero"][name],
                              strict=True):  # fmt: skip
            assert none["score"] == 1.0 and none["loss"] == none["loss_vib"]
            assert zero["score"] == pytest.approx(1.0, rel=0, abs=1e-10)
            assert "qs_share" in none and "qs_share" not in zero


def test_zero_policy_scores_as_no_control_with_sensor_noise(noisy):
    """With σ = 5 mV sensor noise the two paths still agree to round-off (metrics, loss
    and records, every set); the noise the policy observes is flexjax.loop's
    SensorNoise(σ, episode key of the member's reset key) on top of the member's
    noise-free sensor voltages, as the classical path draws it."""
    seen: dict[str, list[np.ndarray]] = {}
    order = iter(s.name for s in noisy.sets)  # evaluate runs the sets in this order
    current: list[str] = []

    def reset():
        current[:] = [next(order)]
        seen[current[0]] = []

    def act(obs):
        seen[current[0]].append(obs.copy())
        return np.zeros((obs.shape[0], 9), np.float32)

    zero = H.Policy(act=act, reset=reset)
    evaluation = H.evaluate(noisy, {"zero": zero}, keep_records=True)
    assert _worst_relative_difference(evaluation, "none", "zero") <= 1e-9
    shape = noisy.nominal.sensor_matrix.shape[:2]  # (3, m)
    for s in noisy.sets:
        a, b = evaluation.records["none"][s.name], evaluation.records["zero"][s.name]
        for x, y in ((a.q, b.q), (a.q_dot, b.q_dot), (a.cost, b.cost)):
            np.testing.assert_allclose(y, x, rtol=1e-10, atol=1e-12 * np.abs(x).max())
        assert not np.any(a.v_act) and not np.any(b.v_act)

        obs = np.stack(seen[s.name], axis=1)  # (B, N_c, n_obs)
        assert obs.shape[:2] == (s.size, s.n_samples)
        for member in range(s.size):
            plant = s.member(member)
            clean = jax.vmap(lambda q, c=plant: sensor_voltages(c, q))(jnp.asarray(a.q[member]))
            clean = np.asarray(clean).reshape(s.n_samples, -1)
            noise = SensorNoise(sigma=jnp.asarray(SIGMA), key=episode_key(s.reset_keys[member]))
            draws = jax.vmap(lambda n, z=noise: z.draw(n, shape, jnp.float64))(
                jnp.arange(s.n_samples)
            )
            expected = clean + np.asarray(draws).reshape(s.n_samples, -1)
            observed = obs[member, :, :9].astype(np.float64) * SENSOR_SCALE_V
            # float32 observations: a few ulp of |V_s| (volts), far below σ.
            np.testing.assert_allclose(observed, expected, rtol=0, atol=1e-6)
            assert np.std(observed - clean) == pytest.approx(SIGMA, rel=0.1)


def sensor_feedback(gain, state, measurement):
    """V_a = gain · V_s on every collocated pair: a law that reads only the (noisy)
    sensors, so its voltages carry the noise (stable for gain = 2)."""
    return gain * measurement.v_sensor, state


def test_both_paths_draw_the_same_sensor_noise(noisy):
    """One sensor-feedback law as a Classical candidate and as a Policy (obs = V_s / 10 V,
    action = V / 20 V): the same voltages and states to float32 round-off of the
    observations, a difference a thousand times below what the noise does to them."""
    gain = 2.0
    scale = EnvConfig().action_scale
    classical = H.Classical(sensor_feedback, jnp.asarray(gain))
    policy = H.Policy(act=lambda obs: gain * SENSOR_SCALE_V * obs[:, :9] / scale)
    name = "point_to_point"
    a = H.run_classical(noisy, name, classical)
    b = H.run_policy(noisy, name, policy)
    quiet = dataclasses.replace(noisy, config=dataclasses.replace(noisy.config, sensor_noise=0.0))
    c = H.run_classical(quiet, name, classical)
    assert np.abs(a.v_act).max() < scale  # the policy's actions are not clipped
    noise_effect = np.abs(a.v_act - c.v_act).max()
    assert noise_effect > gain * SIGMA  # the noise reaches the voltages (peaks of ≈ 4 σ)
    difference = np.abs(a.v_act - b.v_act).max()
    assert difference <= 1e-6 * np.abs(a.v_act).max()
    assert difference <= 1e-3 * noise_effect
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-6 * np.abs(a.q).max())
    np.testing.assert_allclose(b.cost, a.cost, rtol=1e-6)


def test_identical_seeds_give_identical_numbers_and_members(suite, classical):
    candidates = {"paper_emc": classical["paper_emc"], "zero": H.zero_policy()}
    first = H.evaluate(suite, candidates)
    again = H.evaluate(H.make_suite(H.HarnessConfig(**QUIET)), candidates)
    assert first.runs == again.runs
    assert first.member_ids == again.member_ids
    other = H.make_suite(H.HarnessConfig(**QUIET, seed=10))
    ids = {s.name: s.member_ids() for s in other.sets}
    assert ids["random_smooth"] != first.member_ids["random_smooth"]
    assert ids["perturbed"] != first.member_ids["perturbed"]


def test_every_controller_sees_the_same_members(suite, classical):
    evaluation = H.evaluate(suite, {**classical, "zero": H.zero_policy()})
    expected = {s.name: s.size for s in suite.sets}
    assert set(expected) == set(H.SET_NAMES)
    for name, by_set in evaluation.runs.items():
        assert {s: len(r) for s, r in by_set.items()} == expected, name
    # The perturbed members' plants differ from the nominal plant within MODEL.md §5's
    # spread, per link and mode (ω, ζ) and per patch (the gains); the nominal sets' do not.
    for leaf, width in SPREAD.items():
        nominal = np.asarray(getattr(suite.nominal, leaf))
        perturbed = np.asarray(getattr(suite.set("perturbed").constants, leaf))
        assert perturbed.shape == (1, *nominal.shape), leaf
        assert np.all(np.abs(perturbed / nominal - 1) <= width + 1e-12), leaf
        assert np.any(np.abs(perturbed / nominal - 1) > 1e-3 * width), leaf
        for s in suite.sets:
            if not s.perturbed:
                np.testing.assert_array_equal(
                    np.asarray(getattr(s.constants, leaf)),
                    np.broadcast_to(nominal, (s.size, *nominal.shape)),
                )
    assert set(SPREAD) == set(DRAWN_LEAVES) and H.HarnessConfig().spread == PlantSpread()


def test_test_members_are_disjoint_from_training_and_validation():
    """Training and tuning never see a test member (MODEL.md §7), checked on content
    (`check_disjoint`): the harness's members (the benchmark's default and quick sizes)
    against every training and every validation trajectory of train.tune (both profiles,
    the benchmark's tuning seed) and train.rl (the pools of every profile); training and
    validation are disjoint too. The paper circle is a test member."""
    quick = H.HarnessConfig(n_random_smooth=2, n_point_to_point=2, n_perturbed=2)
    sets: dict[str, list] = {"test": [], "train": [], "validation": []}
    for config in (H.HarnessConfig(), quick):
        for trajectories in H.member_trajectories(config).values():
            sets["test"] += trajectories
    for profile in tune.PROFILES.values():
        split = tune.split_trajectories(profile, TUNING_SEED)
        sets["train"] += split["train"]
        sets["validation"] += split["validation"]
    for profile in rl.PROFILES.values():
        for pool, size in (
            (rl.TRAIN_POOL, profile.train_pool),
            (rl.VALIDATION_POOL, profile.eval_pool),
        ):
            sets[pool[0]] += EnvConfig(**rl.env_kwargs_for(size, pool)).trajectories()
    hashes = check_disjoint(sets)  # raises naming the sets that share a trajectory
    assert trajectory_hash(PaperCircle()) in hashes["test"]
    n_rl = rl.PROFILES["ppo", "default"].train_pool
    assert len(set(hashes["train"])) >= n_rl and len(set(hashes["validation"])) > 0
    # The check is on content: the same trajectory under two names is refused.
    with pytest.raises(ValueError, match="disjoint"):
        check_disjoint({"test": [PaperCircle()], "train": [PaperCircle()]})


def _record(constants, sample):
    return sample.state.q, sample.v_act, sample.cost


@pytest.mark.parametrize("which", ["quiet", "noisy"])
def test_classical_records_equal_a_single_flexjax_rollout(which, suite, noisy):
    """The batched path is flexjax.rollout member by member: q, the applied voltages and
    the period costs of the random smooth member (nominal plant) and of the perturbed
    member (its own plant and forcing); with noise, the rollout draws SensorNoise(σ,
    episode key of the member's reset key). The records' full period cost (the kernel's
    vibration part plus the voltage terms from the recorded voltages) is the cost of a
    rollout with the full weights; the vibration part that of one with
    `vibration_only()`."""
    suite = {"quiet": suite, "noisy": noisy}[which]
    candidate = classical_candidates(suite)["paper_emc"]
    p = suite.params
    static = ("controller", "record", "weights", "unroll")
    run = jax.jit(fj.rollout, static_argnames=static)
    for name in ("random_smooth", "perturbed"):
        records = H.run_classical(suite, name, candidate)
        s = suite.set(name)
        plant = suite.nominal if name == "random_smooth" else s.member(0)
        motion = fj.sample_motion(s.trajectories[0], p.geometry, p.dt, p.substeps)
        drive = fj.rigid_drive(motion, plant)
        noise = None
        if which == "noisy":
            noise = SensorNoise(sigma=jnp.asarray(SIGMA), key=episode_key(s.reset_keys[0]))
        q, v_act, cost = run(
            plant, drive, modal_feedback, candidate.params, candidate.state, record=_record,
            weights=fj.ObjectiveWeights(), noise=noise,
        ).recorded  # fmt: skip
        np.testing.assert_allclose(records.q[0], q, rtol=1e-10, atol=1e-20)
        np.testing.assert_allclose(records.v_act[0], v_act, rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(records.cost[0], cost, rtol=1e-10, atol=0)
        assert np.all(records.cost[0] > 0) and records.cost_voltage[0, 1:].min() > 0
        if name == "perturbed":
            vib = run(
                plant, drive, modal_feedback, candidate.params, candidate.state,
                record=_record, weights=fj.ObjectiveWeights().vibration_only(), noise=noise,
            ).recorded[2]  # fmt: skip
            np.testing.assert_allclose(records.cost_vib[0], vib, rtol=1e-10, atol=0)


def _tip_shapes(suite) -> np.ndarray:
    """Y_j(L) (r,) of eq. (2), written out independently of the library."""
    link = suite.params.link
    r = suite.nominal.omega.shape[1]
    return mode_shape(pinned_free_roots(r), [link.length], link.mass, link.length)[0]


def test_metrics_follow_their_definitions(suite):
    """Tip deflection, control energy and the losses of set_metrics recomputed from
    direct flexjax rollouts of the paper circle (IMSC, no control): w(L) = Σ Y_j(L) q_j
    with Y_j by hand; `loss` = Σ the period costs of a rollout with the full weights and
    `loss_vib` of one with `vibration_only()`; loss_motion + loss_residual = loss_vib,
    split at the stop; score = loss_vib / no control's."""
    imsc = classical_candidates(suite)["imsc"]
    records = H.run_classical(suite, "paper_circle", imsc)
    reference = H.run_classical(suite, "paper_circle", H.Classical(no_control))
    m = H.set_metrics(suite, "paper_circle", records, reference)[0]
    unc = H.set_metrics(suite, "paper_circle", reference)[0]
    T = suite.params.control_period
    t = np.arange(records.q.shape[1]) * T
    stop = float(suite.set("paper_circle").motion_end_s[0])
    residual = t >= stop
    w = np.einsum("nlr,r->nl", records.q[0], _tip_shapes(suite))
    expected = 1e3 * np.sqrt(np.mean(w[residual] ** 2, axis=0)).mean()
    assert m["rms_residual_mm"] == pytest.approx(expected, rel=1e-10)
    assert m["rms_motion_mm"] == pytest.approx(
        1e3 * np.sqrt(np.mean(w[~residual] ** 2, axis=0)).mean(), rel=1e-10
    )
    w_unc = np.einsum("nlr,r->nl", reference.q[0], _tip_shapes(suite))
    assert m["peak_residual_mm"] == pytest.approx(1e3 * np.abs(w[residual]).max(), rel=1e-10)
    threshold = 0.05 * np.abs(w_unc[residual]).max(axis=0)
    last = max(np.flatnonzero((np.abs(w[residual]) > threshold).any(axis=1)))
    assert m["settling_s"] == pytest.approx(t[residual][last] - stop, abs=1e-9)
    # Every record row is a whole period's held voltage, the last one too (the bound's
    # budget): ∫V² dt = Σ_n V_n² T, and v_rms the RMS over all rows and patches.
    energy = np.sum(records.v_act[0] ** 2) * T
    assert m["control_energy"] == pytest.approx(energy, rel=1e-12)
    assert m["v_rms"] == pytest.approx(np.sqrt(np.mean(records.v_act[0] ** 2)), rel=1e-12)
    assert m["reduction_mode1_pct"] > 5  # IMSC damps mode 1 of the uncontrolled peak
    assert unc["reduction_mode1_pct"] == 0 and unc["v_peak"] == 0

    p = suite.params
    plant = suite.nominal
    drive = fj.rigid_drive(fj.sample_motion(PaperCircle(), p.geometry, p.dt, p.substeps), plant)
    run = jax.jit(fj.rollout, static_argnames=("controller", "record", "weights", "unroll"))
    weights = suite.config.weights
    costs = {}
    for label, (law, params, state) in {
        "imsc": (modal_feedback, imsc.params, imsc.state),
        "none": (no_control, None, None),
    }.items():
        for kind, w8 in (("full", weights), ("vib", weights.vibration_only())):
            out = run(plant, drive, law, params, state, record=_record, weights=w8)
            costs[label, kind] = np.asarray(out.recorded[2])
    assert m["loss"] == pytest.approx(costs["imsc", "full"].sum(), rel=1e-12)
    assert m["loss_vib"] == pytest.approx(costs["imsc", "vib"].sum(), rel=1e-12)
    assert m["loss"] > m["loss_vib"]  # IMSC's voltages cost effort
    assert m["loss_motion"] == pytest.approx(costs["imsc", "vib"][~residual].sum(), rel=1e-12)
    assert m["loss_residual"] == pytest.approx(costs["imsc", "vib"][residual].sum(), rel=1e-12)
    assert m["loss_motion"] + m["loss_residual"] == pytest.approx(m["loss_vib"], rel=1e-13)
    assert unc["loss"] == pytest.approx(costs["none", "full"].sum(), rel=1e-12)
    assert unc["score"] == 1.0
    assert m["score"] == pytest.approx(m["loss_vib"] / unc["loss_vib"], rel=1e-14)
    assert m["score"] == pytest.approx(costs["imsc", "vib"].sum() / costs["none", "vib"].sum())
    assert 0.5 < m["score"] < 0.9


def test_every_benchmark_stop_falls_on_a_control_sample():
    """The losses split at the stop by the kernel's phase (since_stop ≥ 0 at a period's
    first plant step); on the benchmark's members (default sizes) the stop falls on a
    control sample, so no period straddles it and the split agrees with t_n ≥ stop."""
    suite = H.make_suite(H.HarnessConfig(n_random_smooth=2, n_point_to_point=2, n_perturbed=2))
    k = suite.params.substeps
    for s in suite.sets:
        since = np.asarray(suite.drives[s.name].since_stop).reshape(s.size, s.n_samples, k)
        assert np.all((since >= 0).all(axis=2) == (since >= 0).any(axis=2)), s.name
        t = np.arange(s.n_samples) * suite.params.control_period
        by_grid = t[None, :] >= s.motion_end_s[:, None]
        np.testing.assert_array_equal(_residual_periods(suite, s), by_grid)
        samples = s.motion_end_s / suite.params.control_period
        np.testing.assert_allclose(samples, np.round(samples), rtol=0, atol=1e-9)


def test_qs_share_of_the_circle_and_of_a_slow_move(suite, evaluation):
    """qs_share (no control only): RMS over the motion of w_qs(L) = Σ Y_j(L) f_j / ω_j²
    over RMS of w(L). The paper circle's, recomputed from its closed-form joint motion
    and closed-form modal integrals, is well below 1 (the 1 ms ramp's transients); a
    0.2 s point-to-point move's is close to 1 (the deflection follows the forcing)."""
    none = evaluation.runs["none"]
    assert all("qs_share" not in m for m in evaluation.runs["paper_emc"]["paper_circle"])
    circle = none["paper_circle"][0]
    p = suite.params
    r = suite.nominal.omega.shape[1]
    theta = pinned_free_roots(r)
    integrals = modal_integrals_closed_form(theta, p.link.mass, p.link.length)
    omega = measured_omega(theta)
    s = suite.set("paper_circle")
    t = np.arange(s.n_samples) * p.control_period
    _, _, rho_dd, beta, _, beta_dd = circle_joint_motion(t)
    _, _, alpha, _ = layout()
    slider = rho_dd * np.sin(alpha - beta)  # (N, 3)
    force = -(slider[..., None] * integrals["g0"] + beta_dd[..., None] * integrals["g1"])
    q_qs = force / integrals["modal_mass"] / omega**2  # (N, 3, r)
    shapes = _tip_shapes(suite)
    w_qs = q_qs @ shapes
    w = evaluation.records["none"]["paper_circle"].q[0] @ shapes
    motion = t < float(s.motion_end_s[0])
    share = np.sqrt(np.sum(w_qs[motion] ** 2) / np.sum(w[motion] ** 2))
    assert circle["qs_share"] == pytest.approx(share, rel=1e-6)
    per_link = np.sqrt(np.sum(w_qs[motion] ** 2, axis=0) / np.sum(w[motion] ** 2, axis=0))
    for i in range(3):
        assert circle[f"qs_share.link{i + 1}"] == pytest.approx(per_link[i], rel=1e-6)
    assert 0.3 < circle["qs_share"] < 0.6  # 0.44
    assert none["point_to_point"][0]["qs_share"] > 0.99  # 0.996
    assert none["random_smooth"][0]["qs_share"] > 0.85  # 0.92


def test_imsc_at_low_lambda_is_a_saturated_limit_cycle(suite, evaluation):
    """IMSC at λ = 1e−5 on the paper circle (1 ms, estimated velocity): its voltage sits
    at ±150 V on some patch for far more than 10 % of the residual samples, at about
    70 V RMS, while every patch deflection stays under 5 mm: diverged, as a saturated
    limit cycle, with every metric None. Paper EMC is flagged nowhere."""
    run = evaluation.runs["imsc_low"]["paper_circle"][0]
    assert run["diverged"] is True and run["diverged_reason"] == DIVERGENCE_REASONS[2]
    assert all(run[k] is None for k in metric_keys())
    rec = evaluation.records["imsc_low"]["paper_circle"]
    s = suite.set("paper_circle")
    t = np.arange(s.n_samples) * suite.params.control_period
    stop = float(s.motion_end_s[0])
    residual = t >= stop
    pinned = np.abs(rec.v_act[0]) >= 150.0 * (1 - 1e-12)
    assert pinned[residual].mean(axis=0).max() > 0.3
    assert 60 < np.sqrt(np.mean(rec.v_act[0] ** 2)) < 80  # ≈ 70 V RMS
    w_patch = np.einsum("nlr,lkr->nlk", rec.q[0], np.asarray(suite.nominal.patch_shapes))
    assert np.abs(w_patch).max() < 5e-3
    counts = np.cumsum(pinned[residual].reshape(residual.sum(), -1), axis=0)
    crossing = np.flatnonzero((counts > 0.1 * residual.sum()).any(axis=1))[0]
    assert run["diverged_at_s"] == pytest.approx(t[residual][crossing])
    for name, runs in evaluation.runs["paper_emc"].items():
        for m in runs:
            assert m["diverged"] is False and m["diverged_reason"] is None, name


def test_set_summary_interval_and_pooled_budget(evaluation):
    """A set's score: the mean over its members with a seeded 95 % bootstrap interval
    (the same on every call) that contains it; its budget the pooled v_rms."""
    sets = ("paper_circle", "random_smooth", "point_to_point", "perturbed")
    summary = evaluation.summary("paper_emc", sets)
    runs = [m for name in sets for m in evaluation.runs["paper_emc"][name]]
    scores = [m["score"] for m in runs]
    assert summary["score"] == pytest.approx(np.mean(scores))
    assert (summary["score.ci_low"], summary["score.ci_high"]) == bootstrap_interval(scores)
    assert summary["score.ci_low"] < summary["score"] < summary["score.ci_high"]
    assert evaluation.summary("paper_emc", sets) == summary
    v = np.array([m["v_rms"] for m in runs])
    assert summary["v_rms.pooled"] == pytest.approx(np.sqrt(np.mean(v**2)))
    assert evaluation.summary("none", sets)["score.ci_high"] == 1.0


def test_default_sensor_noise_is_5_mV_and_0_stays_available():
    assert H.HarnessConfig().sensor_noise == SIGMA
    assert benchmark.build_parser().parse_args([]).noise == SIGMA
    assert benchmark.build_parser().parse_args(["--noise", "0"]).noise == 0.0
    assert H.HarnessConfig(sensor_noise=0.0).sensor_noise == 0.0


def test_voltage_limits_hold_on_both_paths(suite, classical):
    limit = 0.5
    emc = classical["paper_emc"]
    limited = H.run_classical(
        suite,
        "paper_circle",
        H.Classical(emc.controller, emc.params, emc.state, voltage_limit=limit),
    )
    free = H.run_classical(suite, "paper_circle", emc)
    assert np.abs(free.v_act).max() > limit  # the limit binds
    assert np.abs(limited.v_act).max() <= limit + 1e-12

    rng = np.random.default_rng(0)
    loud = H.Policy(act=lambda obs: rng.uniform(-1, 1, (obs.shape[0], 9)), voltage_limit=limit)
    rec = H.run_policy(suite, "point_to_point", loud)
    assert np.abs(rec.v_act).max() <= limit * (1 + 1e-6)
    assert np.abs(rec.v_cmd).max() > 5 * limit  # what the policy asked for is kept

    # Per-member limits (as the benchmark's equal-voltage rows use them).
    per_member = {"point_to_point": np.asarray([0.25])}
    rec = H.run_policy(suite, "point_to_point", H.Policy(act=loud.act, voltage_limit=per_member))
    assert np.abs(rec.v_act).max() <= 0.25 * (1 + 1e-6)
    capped = H.Classical(
        emc.controller, emc.params, emc.state, voltage_limit={"paper_circle": [0.3]}
    )
    assert np.abs(H.run_classical(suite, "paper_circle", capped).v_act).max() <= 0.3 + 1e-12
    with pytest.raises(ValueError, match="voltage limits"):
        H.run_classical(
            suite,
            "paper_circle",
            H.Classical(no_control, voltage_limit={"paper_circle": [1.0, 2.0]}),
        )


def test_bad_policies_and_configs_raise(suite):
    wrong_shape = H.Policy(act=lambda obs: np.zeros((obs.shape[0], 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        H.run_policy(suite, "point_to_point", wrong_shape)
    nan = H.Policy(act=lambda obs: np.full((obs.shape[0], 9), np.nan, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        H.run_policy(suite, "point_to_point", nan)
    other_period = H.Policy(act=H.zero_policy().act, env_kwargs={"control_period": 5e-4})
    with pytest.raises(ValueError, match="control period"):
        H.run_policy(suite, "point_to_point", other_period)
    with pytest.raises(ValueError, match="seed must be an integer"):
        H.HarnessConfig(seed=1.5)
    with pytest.raises(ValueError, match="sensor_noise"):
        H.HarnessConfig(sensor_noise=-SIGMA)
    # The perturbed set's spread is flexjax.randomize's, nothing else.
    with pytest.raises(ValueError, match="PlantSpread"):
        H.HarnessConfig(spread={"mass": 0.1})
    with pytest.raises(ValueError, match="plant spread frequency"):
        H.HarnessConfig(spread=PlantSpread(frequency=1.5))
    with pytest.raises(KeyError, match="no set"):
        suite.set("moon")


def test_sensor_noise_reaches_both_paths(noisy):
    emc = classical_candidates(noisy)["paper_emc"]
    quiet = H.Classical(emc.controller, emc.params, emc.state)
    a = H.run_classical(noisy, "point_to_point", quiet)
    # Noise alone drives a modal controller: voltages before the move starts are non-zero.
    assert np.abs(a.v_act[0, :5]).max() > 0

    seen = []

    def act(obs):
        seen.append(obs.copy())
        return np.zeros((obs.shape[0], 9), np.float32)

    H.run_policy(noisy, "point_to_point", H.Policy(act=act))
    sensors = np.stack(seen)[:, 0, :9]
    assert np.std(sensors[1:5]) > 0.1 * SIGMA / SENSOR_SCALE_V  # obs = V / 10 V


def test_sharded_classical_path_equals_unsharded():
    """On 2 forced host devices, a mesh gives the same records (odd set sizes padded)."""
    script = textwrap.dedent(
        """
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from train import harness as H
        from train.benchmark.candidates import classical_candidates
        assert len(jax.devices()) == 2
        config = H.HarnessConfig(
            n_random_smooth=0, n_point_to_point=3, n_perturbed=3, sensor_noise=0.0
        )  # noise-free: the tolerances below are the sharding's round-off alone
        suite = H.make_suite(config)
        emc = classical_candidates(suite)["paper_emc"]
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
        for name in ("point_to_point", "perturbed"):  # shared plant; a plant per member
            a = H.run_classical(suite, name, emc, mesh=mesh)
            b = H.run_classical(suite, name, emc)
            assert a.q.shape[0] == 3
            for x, y in ((a.q, b.q), (a.v_act, b.v_act), (a.cost, b.cost)):
                # Per-member plants: round-off of the scale near the voltages' zeros.
                atol = 1e-20 if name == "point_to_point" else 1e-12 * np.abs(y).max()
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=atol)
        print("ok")
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_records_are_float64_under_x64(suite):
    rec = H.run_policy(suite, "point_to_point", H.zero_policy())
    assert rec.q.dtype == np.float64 and jnp.result_type(float) == jnp.float64
