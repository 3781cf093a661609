"""The robustness study (`train.robustness`): the noise sweep, the one-sample-delayed
variants against an independent rollout, and the report's and rows' shape."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

import flexjax as fj
from flexjax.control import delayed, delayed_init, modal_feedback, no_control
from flexjax.loop import SensorNoise
from flexjax.presets import SIMULATION_WEIGHTING
from train import harness as H
from train.benchmark import robustness as R
from train.benchmark.fronts import FrontPoint
from train.harness import lambda_candidate

# The paper circle and one point-to-point move: the shortest suite with a feedback-heavy
# member (the circle) and one whose motion is short.
CONFIG = H.HarnessConfig(n_random_smooth=0, n_point_to_point=1, n_perturbed=0)
SIGMAS = (0.0, 0.05)


@pytest.fixture(scope="module")
def suite():
    return H.make_suite(CONFIG)


@pytest.fixture(scope="module")
def emc(suite):
    return lambda_candidate(suite, "paper_emc", SIMULATION_WEIGHTING)


@pytest.fixture(scope="module")
def result(suite, emc):
    return R.run(CONFIG, {"none": H.Classical(no_control), "paper_emc": emc}, SIGMAS, suite=suite)


def test_no_control_scores_one_and_ignores_the_noise(result):
    """No voltage: noise cannot reach the plant, so loss_vib is the same at every σ."""
    assert result.names == ["none", "paper_emc", "paper_emc_delay1"]  # no "none_delay1"
    for set_name in result.set_names:
        base = [m["loss_vib"] for m in result.runs[0.0]["none"][set_name]]
        for sigma in SIGMAS:
            point = result.points[sigma, "none", set_name]
            assert point.scores == (1.0,) * len(base) and point.budget == 0.0
            loss = [m["loss_vib"] for m in result.runs[sigma]["none"][set_name]]
            np.testing.assert_allclose(loss, base, rtol=1e-12, atol=0)


def test_noise_and_delay_reach_the_controller(result):
    """EMC feeds back the noisy sensors, so σ changes its score; the delay changes it too.
    (No direction is asserted: neither is a law.)"""
    for set_name in result.set_names:
        for name in ("paper_emc", "paper_emc_delay1"):
            quiet, loud = (result.points[s, name, set_name] for s in SIGMAS)
            assert not (quiet.diverged or loud.diverged)
            assert quiet.scores != loud.scores and quiet.v_rms != loud.v_rms
        for sigma in SIGMAS:
            plain = result.points[sigma, "paper_emc", set_name].score
            late = result.points[sigma, "paper_emc_delay1", set_name].score
            assert plain != late  # tiny on the move, where EMC spends 0.4 mV RMS


@pytest.mark.parametrize("sigma", [0.0, 0.02])
def test_delayed_variant_matches_an_independent_rollout(suite, emc, sigma):
    """The harness's delayed EMC on the paper circle equals `flexjax.rollout` of
    delayed(modal_feedback) from delayed_init, with the member's noise key; sample 0
    applies exactly 0 V (from rest the undelayed law's is 0 V too without noise, so this
    alone would not tell a delay)."""
    noisy = dataclasses.replace(suite, config=dataclasses.replace(CONFIG, sensor_noise=sigma))
    variant = R.with_delays(suite, {"paper_emc": emc})["paper_emc_delay1"]
    records = H.run_classical(noisy, "paper_circle", variant)
    s = suite.set("paper_circle")
    drive = jax.tree.map(lambda x: x[0], suite.drives["paper_circle"])
    noise = SensorNoise(sigma=np.asarray(sigma), key=H.noise_keys(s)[0]) if sigma else None
    state = delayed_init(emc.params.init_state(), 1, 3, np.float64)
    direct = fj.rollout(
        s.member(0), drive, delayed(modal_feedback), emc.params, state, noise=noise
    ).recorded
    np.testing.assert_allclose(records.v_act[0], direct.v_act, rtol=1e-9, atol=1e-12)
    assert np.all(records.v_act[0, 0] == 0.0) and np.abs(records.v_act[0, 1:]).max() > 0.1
    plain = H.run_classical(noisy, "paper_circle", emc)
    assert np.abs(plain.v_act[0] - records.v_act[0]).max() > 0.01  # the delay matters


def test_delayed_policy_holds_the_previous_action(suite):
    """A policy's delayed variant returns the previous call's action (zeros first, again
    after reset); through the harness a constant policy's v_act is 0 at sample 0 and the
    undelayed one's after."""
    calls = []
    policy = H.Policy(act=lambda obs: obs[:, :2] * 2.0, reset=lambda: calls.append("reset"))
    late = R.with_delays(suite, {"p": policy})["p_delay1"]
    late.reset()
    obs = [np.full((2, 3), k, np.float32) for k in (1, 2, 3)]
    out = [late.act(o) for o in obs]
    assert calls == ["reset"] and np.all(out[0] == 0)
    np.testing.assert_array_equal(out[1], obs[0][:, :2] * 2)
    np.testing.assert_array_equal(out[2], obs[1][:, :2] * 2)
    late.reset()
    assert np.all(late.act(obs[2]) == 0)

    constant = H.Policy(act=lambda obs: np.full((obs.shape[0], 9), 0.01, np.float32))
    both = R.with_delays(suite, {"c": constant})
    plain, held = (H.run_policy(suite, "point_to_point", both[n]) for n in ("c", "c_delay1"))
    assert np.all(held.v_act[:, 0] == 0) and np.abs(plain.v_act[:, 0]).min() > 0
    np.testing.assert_allclose(held.v_act[:, 1:], plain.v_act[:, 1:], rtol=1e-12)


def test_rows_report_and_plot_cover_every_cell(result, tmp_path):
    """One row, one table cell and one plotted point per (σ, candidate, set); a diverged
    cell reads "diverged (...)" with no numbers."""
    rows = R.to_rows(result)
    assert json.loads(json.dumps(rows)) == rows  # JSON-ready as it stands
    keys = {(r["sigma_v"], r["candidate"], r["set"]) for r in rows}
    assert len(rows) == len(keys) == len(SIGMAS) * len(result.names) * len(result.set_names)
    assert all(r["score"] is not None and r["n_diverged"] == 0 for r in rows)
    assert {r["delay_samples"] for r in rows if r["candidate"].endswith("_delay1")} == {1}

    bad = FrontPoint("paper_emc_delay1", 0.05, "paper_circle", None, None, None,
                     diverged="member 0 at 0.5 s: saturated")  # fmt: skip
    broken = dataclasses.replace(result, points={**result.points, bad_key(bad): bad})
    report = R.report_section(broken)
    for set_name in result.set_names:
        section = report.split(f"### {set_name}\n")[1].split("###")[0]
        table = [line for line in section.splitlines() if line.startswith("|")]
        assert len(table) == 2 + len(result.names)  # header, rule, one row per candidate
        assert all(line.count(" | ") == len(SIGMAS) for line in table[2:])
    assert "diverged (member 0 at 0.5 s: saturated" in report
    row = next(
        r for r in R.to_rows(broken) if (r["sigma_v"], r["candidate"], r["set"]) == bad_key(bad)
    )
    assert row["score"] is None and row["v_rms"] is None

    saved = []
    path = R.plot(broken, tmp_path / "robustness.png",
                  lambda fig, p: (fig.savefig(p), saved.append(p)))  # fmt: skip
    assert saved == [path] and path.stat().st_size > 0
    assert math.isclose(R.SIGMAS[1], 0.005)  # MODEL.md §7's default is in the sweep


def bad_key(point: FrontPoint) -> tuple[float, str, str]:
    return point.knob, point.family, point.set_name
