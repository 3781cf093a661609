"""python -m train.benchmark end to end (quick profile), and a saved agent reproducing
the numbers the benchmark wrote."""

from __future__ import annotations

import csv
import json

import pytest

from train import harness as H
from train.benchmark import __main__ as benchmark
from train.benchmark import candidates
from train.benchmark import report as report_module
from train.learners.sb3 import load_policy, train

EXPECTED = {
    "none",
    "imsc",
    "paper_emc",
    "paper_emc_ideal",
    "tuned_emc",
    "ppo",
    "ppo_clipped",
    "tuned_emc_clipped",
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A quick PPO agent (train.rl's quick profile) and the quick benchmark on it."""
    root = tmp_path_factory.mktemp("bench")
    train("ppo", root / "agents" / "ppo", quick=True)
    out = root / "out"
    assert benchmark.main(["--quick", "--out", str(out), "--agents", str(root / "agents")]) == 0
    return root, out


def test_quick_benchmark_writes_every_output(run):
    _, out = run
    for name in ("table.md", "table.csv", "table_perturbed.csv", "report.md", "results.json"):
        assert (out / name).stat().st_size > 0, name
    for name in ("metrics.png", "time_response.png", "spectra.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert {r["controller"] for r in rows} == EXPECTED
    for key in report_module.TABLE_KEYS:
        assert key in rows[0] and f"{key}.std" in rows[0]
    privileged = {r["controller"] for r in rows if r["privileged"] == "1"}
    assert privileged == {"paper_emc_ideal"}
    by_name = {r["controller"]: r for r in rows}
    assert float(by_name["none"]["v_peak"]) == 0.0
    # Equal-voltage rows stay within paper EMC's peak voltage on every member, so on the
    # mean too.
    limit = float(by_name["paper_emc"]["v_peak"])
    assert float(by_name["ppo_clipped"]["v_peak"]) <= limit * (1 + 1e-6)
    assert float(by_name["tuned_emc_clipped"]["v_peak"]) <= limit * (1 + 1e-9)
    report = (out / "report.md").read_text()
    assert "ppo" in report and ("does not beat" in report or "beats" in report)
    # The fronts: every family on every set, the floor check stated, the figures written.
    for name in ("fronts.png", "learning_curves.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    fronts = list(csv.DictReader((out / "fronts.csv").open()))
    sets = {"paper_circle", "random_smooth", "point_to_point", "perturbed"}
    for family in ("paper_emc", "imsc", "ff_emc", "tuned_emc", "ppo", "lqg_p0", "lqg_p10",
                   "tuned_ff_emc_p0", "tuned_ff_emc_p10", "replay_emc", "lqg_full",
                   "lqg_p10_allocated"):  # fmt: skip
        assert {r["set"] for r in fronts if r["controller"] == family} == sets, family
    lambdas = [float(r["knob"]) for r in fronts if r["controller"] == "paper_emc"]
    assert len(set(lambdas)) >= 5  # a λ sweep, not one point
    for r in fronts:
        if r["diverged"] == "":
            assert 0 <= float(r["score_ci_low"]) <= float(r["score"]) <= float(r["score_ci_high"])
    assert "## Fronts across voltage budgets" in report and "runs checked" in report
    assert "## Compute budget" in report
    assert "### Headline by declared preview P" in report and "Target: bound_fraction" in report


def test_saved_agent_reproduces_the_benchmarks_numbers(run):
    """Load the agent afresh, score it on a suite built from the benchmark's recorded
    configuration: the same numbers as in results.json."""
    root, out = run
    results = json.loads((out / "results.json").read_text())
    config = results["harness"]
    sizes = {k: config[k] for k in ("n_random_smooth", "n_point_to_point", "n_perturbed")}
    suite = H.make_suite(H.HarnessConfig(**sizes, seed=config["seed"]))
    loaded = load_policy(root / "agents" / "ppo")
    policy = H.Policy(act=loaded.act, env_kwargs=loaded.env_kwargs)
    evaluation = H.evaluate(suite, {"ppo": policy})
    assert evaluation.member_ids == results["member_ids"]
    summary = evaluation.summary("ppo")
    for key in report_module.TABLE_KEYS:
        expected = results["table"]["ppo"][key]
        if isinstance(expected, str):  # "inf" in JSON
            assert summary[key] == float(expected), key
        else:
            assert summary[key] == pytest.approx(expected, rel=1e-12, abs=1e-15), key


def test_bad_arguments_exit_with_an_error(capsys, tmp_path):
    """The harness's configuration is validated before any work: a negative noise σ is
    refused by name (any seed is valid: the test split is one by its name)."""
    out = tmp_path / "out"
    assert benchmark.main(["--noise", "-0.005", "--no-rl", "--no-tune", "--out", str(out)]) == 2
    assert "sensor_noise" in capsys.readouterr().err
    assert not out.exists()


def test_a_test_member_in_training_is_refused():
    """The benchmark's run-time check: a trajectory of the suite in an agent's pool (by
    content, whatever object carries it) is refused, naming both sets."""
    import dataclasses

    import flexjax as fj
    from train import harness as H
    from train.benchmark.candidates import check_test_members_unseen

    suite = H.make_suite(H.HarnessConfig(n_random_smooth=1, n_point_to_point=1, n_perturbed=0))
    counts = check_test_members_unseen(suite, None, {})
    assert counts["test"] == 3 and counts["training"] == 0
    member = suite.set("random_smooth").trajectories[0]
    copy = dataclasses.replace(member)  # the same motion, another object
    pool = {"scenario": [fj.PaperCircle(radius=0.011), copy]}
    leaked = {"ppo": [{"config": {}}, {"config": {"env_kwargs": pool}}]}  # seed 1's pool
    with pytest.raises(ValueError, match="set 'training' is trajectory 1 of set 'test'"):
        check_test_members_unseen(suite, None, leaked)


def test_a_tuned_artefact_that_saw_a_test_member_is_refused(tmp_path):
    """`check_artefact_unseen` reads the tuned FIR artefact's recorded tuning trajectories
    and refuses one that holds a test member's content hash (here the paper circle's)."""
    from flexjax.trajectories import PaperCircle, trajectory_hash
    from train.benchmark.testset import SETS
    from train.harness import HarnessConfig, make_suite

    suite = make_suite(HarnessConfig(n_random_smooth=0, n_point_to_point=0, n_perturbed=0))

    def artefact(hashes):
        path = tmp_path / "ff.json"
        entry = {"tuning": {"trajectory_hashes": {"train": hashes, "validation": ["0" * 16]}}}
        path.write_text(json.dumps({"previews": {"0": {"1.0": entry}}}))
        return path

    assert candidates.check_artefact_unseen(suite, artefact(["f" * 16])) == 2
    with pytest.raises(ValueError, match="tuned on 1 test members"):
        candidates.check_artefact_unseen(suite, artefact([trajectory_hash(PaperCircle())]))
    # The committed artefact passes against the frozen test set's circle.
    assert candidates.check_artefact_unseen(suite, SETS / "v1_tuned_ff_emc.json") > 0
