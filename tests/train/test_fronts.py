"""The benchmark's fronts against the bound (train.floor, train.fronts, train.compare).

The strong check of MODEL.md §7: no controller, causal or not, scores below the bound's
certified floor at its own budget. The bound's own optimum, replayed through the harness
(noise, records, metrics and all), lands on its front: the two computations meet.
"""

import dataclasses
import math

import jax
import numpy as np
import pytest

from flexjax.bound import bound_front, voltage_schedule
from train.benchmark import compare, families, floor, fronts
from train.harness import (
    Classical,
    HarnessConfig,
    Policy,
    evaluate,
    lambda_candidate,
    make_suite,
    zero_policy,
)

MULTIPLIERS = np.logspace(-3.0, 3.0, 13)


def _only(suite, name):
    return dataclasses.replace(suite, sets=[suite.set(name)], drives={name: suite.drives[name]})


@pytest.fixture(scope="module")
def small():
    """Two point-to-point members (0.5 s) with 5 mV noise, their bound and "none"."""
    suite = _only(make_suite(HarnessConfig(n_random_smooth=0, n_point_to_point=2, n_perturbed=0)),
                  "point_to_point")  # fmt: skip
    base = evaluate(suite, {}, keep_records=True)
    none = np.asarray([m["loss_vib"] for m in base.runs["none"]["point_to_point"]])
    set_floor, member_fronts = floor.set_bounds(suite, "point_to_point", none, None, MULTIPLIERS)
    bounds = {"point_to_point": floor.SetBound(set_floor, member_fronts, none)}
    return suite, base, bounds


def _random_policy(seed: int, scale: float) -> Policy:
    rng = np.random.default_rng(seed)
    return Policy(act=lambda obs: scale * rng.uniform(-1, 1, (obs.shape[0], 9)))


def test_no_run_scores_below_the_floor(small):
    suite, base, bounds = small
    candidates = {
        **{f"emc@{lam:g}": lambda_candidate(suite, "paper_emc", lam)
           for lam in (1e-2, 1e-4, 1e-6)},
        "imsc@1e-4": lambda_candidate(suite, "imsc", 1e-4),
        "random_small": _random_policy(0, 0.01),
        "random_large": _random_policy(1, 1.0),
    }  # fmt: skip
    runs = evaluate(suite, candidates, reference=base).runs
    set_floor, member_fronts, none = bounds["point_to_point"]
    checked = 0
    for name, per_set in runs.items():
        checked += compare.check_above_floor(per_set, bounds, name)
        members = per_set["point_to_point"]
        for b, m in enumerate(members):
            if not m["diverged"]:
                assert m["loss_vib"] >= member_fronts[b].floor_at(m["v_rms"]) - 1e-9 * none[b]
        (point,) = fronts.points_of(name, 0.0, per_set, bounds)
        if not point.diverged:
            assert point.score >= set_floor.floor_at(point.budget) - 1e-9
            assert point.set_bound_fraction <= 1 + 1e-9
    assert checked >= 10
    # The check can fail: a run moved below its floor is refused.
    m = runs["emc@1e-06"]["point_to_point"][0]
    assert not m["diverged"]
    least = member_fronts[0].floor_at(1e-3)
    assert least > 0.5 * none[0]
    fake = {"point_to_point": [{**m, "v_rms": 1e-3, "loss_vib": 0.99 * least}]}
    with pytest.raises(ValueError, match="below the bound's floor"):
        compare.check_above_floor(fake, bounds, "fake")


def test_the_bound_replayed_through_the_harness_lands_on_its_front(small):
    """Member 0's optimal voltages at two efforts, replayed open loop by the harness (with
    its 5 mV sensor noise, which an open-loop schedule ignores): the harness's loss_vib and
    v_rms equal the front's, and the floor there is tight (the supporting line touches)."""
    suite, base, _ = small
    s = suite.set("point_to_point")
    none = base.runs["none"]["point_to_point"][0]["loss_vib"]
    member_drive = jax.tree.map(lambda x: x[0], suite.drives["point_to_point"])
    front = bound_front(s.member(0), member_drive, None, [3e-7, 3e-6], suite.config.weights)
    for k in range(2):
        assert front.n_active[k] == 0  # inside the box: the unconstrained optimum
        schedule = Classical(voltage_schedule, front.voltages[k], np.zeros((), np.int32))
        m = evaluate(suite, {"bound": schedule}, reference=base).runs["bound"]["point_to_point"][0]
        assert m["loss_vib"] == pytest.approx(front.loss_vib[k], rel=1e-9)
        assert m["v_rms"] == pytest.approx(front.v_rms[k], rel=1e-12)
        assert m["score"] == pytest.approx(front.loss_vib[k] / none, rel=1e-9)
        assert front.floor_at(front.v_rms[k]) == pytest.approx(front.loss_vib[k], rel=1e-8)


def test_the_zero_policy_scores_one_with_bound_fraction_zero(small):
    suite, base, bounds = small
    runs = evaluate(suite, {"zero": zero_policy()}, reference=base).runs["zero"]
    (point,) = fronts.points_of("zero", 0.0, runs, bounds)
    assert point.scores == pytest.approx((1.0, 1.0), abs=1e-12)
    assert point.budget == 0.0
    assert point.bound_fractions == (0.0, 0.0) and point.set_bound_fraction == 0.0


def test_the_same_seeds_give_the_same_tables(small):
    suite, base, bounds = small

    def table():
        again = _only(make_suite(HarnessConfig(n_random_smooth=0, n_point_to_point=2,
                                               n_perturbed=0)), "point_to_point")  # fmt: skip
        reference = evaluate(again, {}, keep_records=True)
        result = fronts.sweep(
            "paper_emc", "lambda", (1e-2, 1e-4),
            lambda lam: evaluate(again, {"c": lambda_candidate(again, "paper_emc", lam)},
                                 reference=reference).runs["c"],
            bounds,
        )  # fmt: skip
        return fronts.csv_rows([result])

    first, second = table(), table()
    assert first == second
    assert all(row["score"] is not None and 0 < row["score"] < 1 for row in first)


def test_the_floor_cache_reads_back_and_keys_on_the_conditions(small, tmp_path):
    suite, base, bounds = small
    none = bounds["point_to_point"][2]
    path = tmp_path / "bound.json"
    solved_floor, solved = floor.set_bounds(suite, "point_to_point", none, path, MULTIPLIERS)
    read_floor, read = floor.set_bounds(suite, "point_to_point", none, path, MULTIPLIERS)
    assert not any(f.cached for f in solved) and all(f.cached for f in read)
    np.testing.assert_array_equal(read_floor.lower, solved_floor.lower)
    np.testing.assert_array_equal(read_floor.budget, solved_floor.budget)
    other = MULTIPLIERS[::2]
    _, again = floor.set_bounds(suite, "point_to_point", none, path, other)
    assert not any(f.cached for f in again)  # other conditions: solved, not read


def _point(knob, scores, v_rms, diverged=None):
    return fronts.FrontPoint("f", knob, "s", None if diverged else tuple(scores),
                             None if diverged else tuple(v_rms), 1.0, diverged=diverged)  # fmt: skip


def test_envelope_interpolation_and_paired_differences():
    a = _point(1, (0.9, 0.7), (0.1, 0.1))
    b = _point(2, (0.95, 0.95), (0.2, 0.2))  # dearer and worse: off the envelope
    c = _point(3, (0.5, 0.3), (1.0, 1.0))
    d = _point(4, (), (), diverged="member 0 at 1 s: non-finite state")
    env = fronts.envelope([c, b, d, a])
    assert env == [a, c]
    # Linear in log budget: at the geometric mean of 0.1 and 1 V, the average.
    mid = fronts.interpolate(env, math.sqrt(0.1 * 1.0))
    np.testing.assert_allclose(mid, [0.7, 0.5], rtol=1e-12)
    assert fronts.interpolate(env, 0.05) is None and fronts.interpolate(env, 2.0) is None
    better = _point(5, (0.6, 0.4), (0.316227766, 0.316227766))
    mean, low, high = fronts.paired_difference(better, [a, c])
    assert mean == pytest.approx(-0.1, rel=1e-6) and high < 0
    assert fronts.at_budget(env, 10.0) == (pytest.approx(0.4), 1.0)  # read at its end


def test_best_within_preview_respects_the_declared_preview_and_spends_at_most_the_budget():
    """The headline picks, per budget b, the highest bound_fraction among the families
    whose declared P is within the limit, from each envelope's best point that spends at
    most b (no interpolation), and never counts a privileged (None) or undeclared family.
    Floor: score 0.5 everywhere, so bound_fraction = (1 − score) / 0.5."""

    class Flat:
        def floor_at(self, budget):
            return 0.5

    def family(name, points):
        return fronts.Sweep(name, "k", [dataclasses.replace(_point(i, (sc,), (b,)), family=name)
                                         for i, (sc, b) in enumerate(points)])  # fmt: skip

    sweeps = [
        family("p0", [(0.9, 0.01), (0.8, 1.0)]),
        family("p10", [(0.6, 0.1), (0.55, 10.0)]),
        family("oracle", [(0.5, 0.001), (0.5, 100.0)]),
        family("unknown", [(0.5, 0.001), (0.5, 100.0)]),
    ]
    previews = {"p0": 0, "p10": 10, "oracle": None}
    budgets = (0.005, 0.01, 0.5, 5.0, 20.0)
    p0 = fronts.best_within_preview(sweeps, "s", Flat(), previews, 0, budgets)
    p10 = fronts.best_within_preview(sweeps, "s", Flat(), previews, 10, budgets)
    assert [c and c["family"] for c in p0] == [None, "p0", "p0", "p0", "p0"]
    assert p0[2]["score"] == pytest.approx(0.9)  # not 0.85: the 1 V point costs more
    assert p0[1]["bound_fraction"] == pytest.approx(0.2)
    assert p0[4]["score"] == pytest.approx(0.8) and p0[4]["budget"] == pytest.approx(1.0)
    assert [c and c["family"] for c in p10] == [None, "p0", "p10", "p10", "p10"]
    assert p10[2]["bound_fraction"] == pytest.approx(0.8)
    assert p10[4]["score"] == pytest.approx(0.55)


def test_feedforward_runs_per_member_as_an_independent_rollout(small):
    """ff_emc through the harness (per-member plans, `Classical.member_inputs`) equals, on
    member 1, `flexjax.rollout` of with_feedback(modal_feedback) built by hand from that
    member's own planned motion, with its noise key; and it stays above the floor."""
    import flexjax as fj
    from flexjax.control import feedforward_params, modal_feedback, with_feedback
    from flexjax.loop import SensorNoise
    from flexjax.presets import SIMULATION_WEIGHTING
    from train import harness as H

    suite, base, bounds = small
    candidate = families.feedforward_family(suite)(0.5)
    records = H.run_classical(suite, "point_to_point", candidate)
    s = suite.set("point_to_point")
    p = suite.params
    motion = fj.sample_motion(s.trajectories[1], p.geometry, p.dt, p.substeps)
    ff = feedforward_params(suite.nominal, motion, 3)
    ff = ff.replace(synthesizer=0.5 * ff.synthesizer)
    emc = lambda_candidate(suite, "paper_emc", SIMULATION_WEIGHTING)
    drive = jax.tree.map(lambda x: x[1], suite.drives["point_to_point"])
    noise = SensorNoise(sigma=np.asarray(suite.config.sensor_noise), key=H.noise_keys(s)[1])
    direct = fj.rollout(
        s.member(1), drive, with_feedback(modal_feedback), (ff, emc.params),
        (np.zeros((), np.int32), emc.state), noise=noise,
    ).recorded  # fmt: skip
    np.testing.assert_allclose(records.v_act[1], direct.v_act, rtol=1e-9, atol=1e-12)
    assert np.abs(direct.v_act).max() > 0.01  # the feedforward acts
    runs = evaluate(suite, {"ff": candidate}, reference=base).runs["ff"]
    assert compare.check_above_floor(runs, bounds, "ff_emc") == 2


def test_lqg_family_runs_per_member_as_an_independent_rollout(small):
    """`families.lqg_family` at P = 10 on member 1 (its own plan, the shared gains)
    equals a rollout of `lqg_params` built by hand for that member, with the same noise
    draw; and no run lies below its floor."""
    import flexjax as fj
    from flexjax.control.lqg import lqg, lqg_params
    from flexjax.loop import SensorNoise
    from train import harness as H

    suite, base, bounds = small
    effort = 1e-5
    candidate = families.lqg_family(suite, 10)(effort)
    records = H.run_classical(suite, "point_to_point", candidate)
    s = suite.set("point_to_point")
    p = suite.params
    motion = fj.sample_motion(s.trajectories[1], p.geometry, p.dt, p.substeps)
    params = lqg_params(suite.nominal, motion, effort, preview=10, weights=suite.config.weights,
                        sensor_noise=suite.config.sensor_noise,
                        force_noise=families.LQG_FORCE_NOISE)  # fmt: skip
    drive = jax.tree.map(lambda x: x[1], suite.drives["point_to_point"])
    noise = SensorNoise(sigma=np.asarray(suite.config.sensor_noise), key=H.noise_keys(s)[1])
    direct = fj.rollout(s.member(1), drive, lqg, params, params.init_state(), noise=noise).recorded
    np.testing.assert_allclose(records.v_act[1], direct.v_act, rtol=1e-9, atol=1e-12)
    assert np.abs(direct.v_act).max() > 0.01  # it acts
    runs = evaluate(suite, {"lqg": candidate}, reference=base).runs["lqg"]
    assert compare.check_above_floor(runs, bounds, "lqg_p10") == 2
