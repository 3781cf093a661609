"""train.score, the public entry point, on the quick profile: no control scores exactly 1,
paper EMC's table equals the harness's own evaluation recomputed without train.score, bad
candidates are refused by name, and the CLI prints valid JSON."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexjax.control import no_control
from flexjax.metrics import bound_fraction, pooled_v_rms, summarize
from flexjax.presets import SIMULATION_WEIGHTING
from train.benchmark import floor, testset
from train.benchmark.score import score
from train.harness import Classical, HarnessConfig, evaluate, lambda_candidate, profiles
from train.score import main

QUICK = profiles.suite_sizes(profiles.QUICK)

SETS = ("paper_circle", "random_smooth", "point_to_point", "perturbed")
ROOT = Path(__file__).resolve().parents[2]


def zeros(obs: np.ndarray) -> np.ndarray:
    """A callable policy: no voltage."""
    return np.zeros((obs.shape[0], 9), np.float32)


def short(obs: np.ndarray) -> np.ndarray:
    """A callable policy with too few actions."""
    return np.zeros((obs.shape[0], 3), np.float32)


def suite_factory(suite):
    """A --policy factory given the suite."""
    return Classical(no_control)


def raising(obs: np.ndarray) -> np.ndarray:
    """A callable policy whose own code fails."""
    raise RuntimeError("boom\nand a second line")


def raising_factory(suite):
    """A --policy factory whose own code fails."""
    raise KeyError("no gains")


@pytest.fixture(scope="module")
def zero_table():
    return score(zeros, quick=True, name="zeros")


def test_a_zero_policy_scores_exactly_one_with_no_bound_fraction(zero_table):
    assert [r.set_name for r in zero_table.rows] == list(SETS)
    assert [r.n for r in zero_table.rows] == [1, 2, 2, 2]
    for row in (*zero_table.rows, zero_table.nominal):
        assert row.diverged is None and row.n_diverged == 0
        assert abs(row.score - 1) < 1e-9 and abs(row.ci_low - 1) < 1e-9
        assert abs(row.ci_high - 1) < 1e-9
        assert np.allclose(row.scores, 1, rtol=0, atol=1e-9)
        assert row.v_rms == 0 and row.v_peak == 0
    for row in zero_table.rows:
        assert row.bound_fraction == 0 and row.member_bound_fractions == (0.0,) * row.n
    assert zero_table.nominal.n == 5 and zero_table.nominal.bound_fraction is None
    assert zero_table.checked_runs == 7 and zero_table.version == testset.CURRENT
    json.dumps(zero_table.to_dict(), allow_nan=False)
    assert "| random_smooth | 2 | 0 | 1 [1, 1] | 0 | 0 | 0.000 |" in zero_table.to_markdown()


def test_paper_emc_equals_the_harness_own_evaluation(quick_reference):
    # An independent path: the harness's evaluate and summarize, the floor, on the
    # session's quick suite (tests/train/conftest.py: the one score() uses, built once).
    suite, reference, _ = quick_reference
    assert suite.config == HarnessConfig(**QUICK)
    emc = lambda_candidate(suite, "paper_emc", SIMULATION_WEIGHTING)
    table = score(emc, quick=True, name="paper_emc")
    evaluation = evaluate(suite, {"emc": emc}, reference=reference)
    none = reference.runs["none"]
    losses = {k: np.asarray([m["loss_vib"] for m in v]) for k, v in none.items()}
    bounds = floor.suite_bounds(suite, losses, floor.cache_path(testset.CURRENT))
    for row in table.rows:
        runs = evaluation.runs["emc"][row.set_name]
        want = summarize(runs)
        assert row.n == want["n_runs"] and row.n_diverged == want["n_diverged"] == 0
        for got, key in [(row.score, "score"), (row.ci_low, "score.ci_low"),
                         (row.ci_high, "score.ci_high"), (row.v_rms, "v_rms.pooled")]:  # fmt: skip
            assert got == pytest.approx(want[key], rel=1e-12, abs=1e-12), (row.set_name, key)
        assert row.v_peak == pytest.approx(max(m["v_peak"] for m in runs), rel=1e-12)
        set_floor = bounds[row.set_name][0]
        budget = pooled_v_rms([m["v_rms"] for m in runs])
        fraction = bound_fraction(want["score"], set_floor.floor_at(budget), budget)
        assert row.bound_fraction == pytest.approx(fraction, rel=1e-12)
        assert 0 < row.bound_fraction < 1
    want = evaluation.summary("emc")  # the nominal sets
    assert table.nominal.score == pytest.approx(want["score"], rel=1e-12)
    assert table.nominal.v_rms == pytest.approx(want["v_rms.pooled"], rel=1e-12)
    # MODEL.md §7's measured value: paper EMC scores 0.74 on the paper circle at 0.27 V.
    assert table.rows[0].score == pytest.approx(0.74, abs=0.01)


def test_a_diverged_set_is_reported_whole_without_numbers(quick_suite):
    suite = quick_suite
    # IMSC at λ = 1e−5 is a saturated limit cycle on the paper circle (MODEL.md §7).
    table = score(lambda_candidate(suite, "imsc", 1e-5), quick=True, name="imsc")
    circle = table.rows[0]
    assert circle.n_diverged == 1 and "member 0 at" in circle.diverged
    assert circle.score is None and circle.v_rms is None and circle.bound_fraction is None
    assert table.nominal.score is None and table.nominal.diverged.startswith("paper_circle ")
    assert "| paper_circle | 1 | 1 | diverged (member 0 at" in table.to_markdown()
    json.dumps(table.to_dict(), allow_nan=False)


def test_bad_candidates_are_refused_by_name(capsys):
    with pytest.raises(ValueError, match=r"'short'.*shape \(1, 3\), expected \(1, 9\)"):
        score(short, quick=True, name="short")
    with pytest.raises(TypeError, match="got int: 3"):
        score(3, quick=True)
    for spec, message in [("no_such_module_xyz:act", "cannot import module 'no_such_module_xyz'"),
                          ("numpy", "must be module:function, got 'numpy'"),
                          ("numpy:no_such_attr", "has no attribute 'no_such_attr'"),
                          ("numpy:pi", "is a float, not callable")]:  # fmt: skip
        assert main(["--policy", spec, "--quick"]) == 2
        assert message in capsys.readouterr().err
    assert main(["--policy", f"{__name__}:short", "--quick"]) == 2
    assert "shape (1, 3), expected (1, 9)" in capsys.readouterr().err
    # the real entry point: a bad name fails before the suite is built (run from the
    # checkout's top, where `train` is importable: the installed name is flexjax.train)
    out = subprocess.run([sys.executable, "-m", "train.score", "--policy", "nope_xyz:act"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 2 and "cannot import module 'nope_xyz'" in out.stderr


def test_a_candidate_that_raises_is_refused_in_one_line_by_name(capsys):
    with pytest.raises(ValueError) as caught:
        score(raising, quick=True, name="raising")
    assert str(caught.value) == "candidate 'raising' raised while being scored: RuntimeError: boom"
    assert isinstance(caught.value.__cause__, RuntimeError)
    for spec, message in [
        (f"{__name__}:raising", f"candidate '{__name__}:raising' raised while being scored: "
                                "RuntimeError: boom"),
        (f"{__name__}:raising_factory", f"--policy '{__name__}:raising_factory': the factory "
                                        "raised KeyError: 'no gains'"),
    ]:  # fmt: skip
        assert main(["--policy", spec, "--quick"]) == 2
        assert capsys.readouterr().err.splitlines()[-1] == f"error: {message}"


def test_cli_prints_valid_json_with_score_one(capsys):
    assert main(["--builtin", "none", "--quick", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["name"] == "none" and out["quick"] and out["sensor_noise"] == 0.005
    assert [r["set_name"] for r in out["rows"]] == list(SETS)
    for row in [*out["rows"], out["nominal"]]:
        assert row["score"] == pytest.approx(1, abs=1e-9) and row["diverged"] is None
    # a factory given the suite, by module:name
    assert main(["--policy", f"{__name__}:suite_factory", "--quick"]) == 0
    assert "| paper_circle | 1 | 0 | 1 [1, 1] |" in capsys.readouterr().out
