"""python -m train.benchmark end to end (quick profile), and a saved agent reproducing
the numbers the benchmark wrote."""

from __future__ import annotations

import csv
import dataclasses
import json

import pytest

from train import harness as H
from train.benchmark import __main__ as benchmark
from train.benchmark import candidates
from train.benchmark import report as report_module
from train.learners.sb3 import load_policy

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


def _loss(row: dict) -> float | None:
    """A table.csv row's mean loss (None when the row diverged: an empty cell)."""
    return float(row["loss"]) if row["loss"] else None


def test_quick_benchmark_writes_every_output(quick_benchmark):
    out = quick_benchmark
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


def test_the_verdict_follows_the_tables_losses(quick_benchmark):
    """The report's RL-vs-EMC verdicts are the table's: "beats" iff the agent's mean loss
    (table.csv, as in results.json) is below paper EMC's, for the agent and for its row
    clipped to paper EMC's peak voltage; the losses it quotes are the table's."""
    out = quick_benchmark
    rows = {r["controller"]: r for r in csv.DictReader((out / "table.csv").open())}
    table = json.loads((out / "results.json").read_text())["table"]
    emc = _loss(rows["paper_emc"])
    assert emc == pytest.approx(table["paper_emc"]["loss"], rel=1e-15)
    lines = (out / "report.md").read_text().splitlines()
    for name, prefix in (("ppo", "- **ppo "), ("ppo_clipped", "  - held to paper EMC's peak")):
        agent = _loss(rows[name])
        expected = "beats" if agent is not None and agent < emc else "does not beat"
        (line,) = [line for line in lines if line.startswith(prefix)]
        said = "does not beat" if "does not beat" in line else "beats" if "beats" in line else None
        assert said == expected, (name, agent, emc, line)
        if name == "ppo" and agent is not None:  # "(agent vs emc)", 4 significant digits
            quoted = line.split("on the loss** (")[1].split(")")[0].split(" vs ")
            assert [float(q) for q in quoted] == pytest.approx([agent, emc], rel=5e-4)


def test_saved_agent_reproduces_the_benchmarks_numbers(quick_benchmark, quick_ppo, quick_reference):
    """Load the agent afresh, score it on the session's quick suite (and its no-control
    reference), whose configuration is the one the benchmark recorded: the same numbers
    as in results.json."""
    suite, none, _ = quick_reference
    results = json.loads((quick_benchmark / "results.json").read_text())
    config = json.loads(json.dumps(benchmark._json_ready(dataclasses.asdict(suite.config))))
    assert results["harness"] == config  # the same members, noise and weights
    loaded = load_policy(quick_ppo)
    policy = H.Policy(act=loaded.act, env_kwargs=loaded.env_kwargs)
    evaluation = H.evaluate(suite, {"ppo": policy}, reference=none)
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
