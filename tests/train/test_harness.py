"""The evaluation harness: one test for every controller, both paths agree."""

from __future__ import annotations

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
from flexjax.control import modal_feedback, no_control
from flexjax.metrics import probe_deflection
from train import harness as H
from train.benchmark import classical_candidates

ROOT = Path(__file__).resolve().parents[2]
SMALL = dict(n_random_smooth=1, n_point_to_point=1, n_perturbed=1)


@pytest.fixture(scope="module")
def suite():
    return H.make_suite(H.HarnessConfig(**SMALL))


@pytest.fixture(scope="module")
def classical(suite):
    return classical_candidates(suite)


def _numbers(run: dict) -> dict[str, float]:
    return {k: v for k, v in run.items() if isinstance(v, float)}


def test_zero_policy_through_the_env_scores_as_no_control(suite):
    """A policy of zeros, stepped through envs.functional, and "none" on rollout_batch:
    every metric and the loss agree to round-off on every set (perturbed plants too)."""
    evaluation = H.evaluate(suite, {"zero": H.zero_policy()})
    worst = 0.0
    for name in evaluation.runs["none"]:
        for a, b in zip(evaluation.runs["none"][name], evaluation.runs["zero"][name], strict=True):
            a, b = _numbers(a), _numbers(b)
            assert a.keys() == b.keys() and len(a) > 20
            for key, value in a.items():
                if "_pct" in key:  # 100 (1 − A / A_ref): compare A / A_ref
                    worst = max(worst, abs(b[key] - value) / 100)
                elif math.isfinite(value) and value != 0:
                    worst = max(worst, abs(b[key] - value) / abs(value))
                else:
                    assert b[key] == value, key
    assert worst <= 1e-9, worst


def test_identical_seeds_give_identical_numbers_and_scenarios(suite, classical):
    candidates = {"paper_emc": classical["paper_emc"], "zero": H.zero_policy()}
    first = H.evaluate(suite, candidates)
    again = H.evaluate(H.make_suite(H.HarnessConfig(**SMALL)), candidates)
    assert first.runs == again.runs
    assert first.member_ids == again.member_ids
    other = H.make_suite(H.HarnessConfig(**SMALL, seed=H.TEST_SEED + 10))
    ids = {s.name: s.member_ids() for s in other.sets}
    assert ids["random_smooth"] != first.member_ids["random_smooth"]
    assert ids["perturbed"] != first.member_ids["perturbed"]


def test_every_controller_sees_the_same_scenarios(suite, classical):
    evaluation = H.evaluate(suite, {**classical, "zero": H.zero_policy()})
    expected = {s.name: s.size for s in suite.sets}
    assert set(expected) == set(H.SET_NAMES)
    for name, by_set in evaluation.runs.items():
        assert {s: len(r) for s, r in by_set.items()} == expected, name
    # The perturbed members' plants differ from the nominal plant and from each other's sets.
    nominal = np.asarray(suite.nominal.omega)
    perturbed = np.asarray(suite.set("perturbed").constants.omega)
    assert np.all(np.abs(perturbed / nominal - 1) <= 0.05 + 1e-12)
    assert np.any(np.abs(perturbed / nominal - 1) > 1e-3)


def test_classical_records_equal_a_single_flexjax_rollout(suite, classical):
    """The batched path is flexjax.rollout member by member (the random smooth member)."""
    candidate = classical["paper_emc"]
    records = H.run_classical(suite, "random_smooth", candidate)
    s = suite.set("random_smooth")
    p = suite.params
    scenario = fj.sample_motion(s.trajectories[0], p.geometry, p.dt, p.substeps)
    drive = fj.rigid_drive(scenario, suite.nominal)
    run = jax.jit(fj.rollout, static_argnames=("controller", "record", "unroll"))
    single = run(suite.nominal, drive, modal_feedback, candidate.params, candidate.state)
    np.testing.assert_allclose(records.q[0], single.recorded.q, rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(records.v_act[0], single.recorded.v_act, rtol=1e-10, atol=1e-16)


def test_metrics_follow_their_definitions(suite):
    """RMS deflection and control energy of set_metrics recomputed from the records."""
    records = H.run_classical(suite, "paper_circle", classical_candidates(suite)["imsc"])
    reference = H.run_classical(suite, "paper_circle", H.Classical(no_control))
    m = H.set_metrics(suite, "paper_circle", records, reference)[0]
    T = suite.params.control_period
    t = np.arange(records.q.shape[1]) * T
    w = probe_deflection(records.q[0], np.asarray(suite.nominal.probe_shapes))
    residual = t >= float(suite.set("paper_circle").motion_end_s[0])
    expected = 1e3 * np.sqrt(np.mean(w[residual] ** 2, axis=0)).mean()
    assert m["rms_residual_mm"] == pytest.approx(expected, rel=1e-12)
    energy = np.sum(records.v_act[0, :-1] ** 2) * T
    assert m["control_energy"] == pytest.approx(energy, rel=1e-12)
    assert m["reduction_mode1_pct"] > 5  # IMSC damps mode 1 of the uncontrolled peak
    unc = H.set_metrics(suite, "paper_circle", reference)[0]
    assert unc["reduction_mode1_pct"] == 0 and unc["v_peak"] == 0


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
    with pytest.raises(ValueError, match="test seeds"):
        H.HarnessConfig(seed=0)
    with pytest.raises(ValueError, match="cannot perturb"):
        H.make_suite(H.HarnessConfig(**SMALL, perturbation=(("mass", 0.1),)))
    with pytest.raises(KeyError, match="no set"):
        suite.set("moon")


def test_sensor_noise_reaches_both_paths():
    noisy = H.make_suite(
        H.HarnessConfig(n_random_smooth=0, n_point_to_point=1, n_perturbed=0, sensor_noise=0.05)
    )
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
    assert np.std(sensors[1:5]) > 0.1 * 0.05 / 10  # obs = V / 10 V, σ = 0.05 V


def test_sharded_classical_path_equals_unsharded():
    """On 2 forced host devices, a mesh gives the same records (odd set sizes padded)."""
    script = textwrap.dedent(
        """
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from train import harness as H
        from train.benchmark import classical_candidates
        assert len(jax.devices()) == 2
        suite = H.make_suite(H.HarnessConfig(n_random_smooth=0, n_point_to_point=3, n_perturbed=0))
        emc = classical_candidates(suite)["paper_emc"]
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
        a = H.run_classical(suite, "point_to_point", emc, mesh=mesh)
        b = H.run_classical(suite, "point_to_point", emc)
        assert a.q.shape[0] == 3
        for x, y in ((a.q, b.q), (a.v_act, b.v_act)):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-20)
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
