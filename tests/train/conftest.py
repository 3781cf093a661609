"""Shared runs of the orchestration tests (x64 is on: tests/conftest.py; the quick PPO
run and the quick reproduction are there too, the notebooks read them).

Each fixture below is made once per session and only read by the tests that use it.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def quick_reference():
    """(suite, "none"'s evaluation, every set's bound) of the quick profile (sizes
    `testset.QUICK`, a prefix of the frozen set, σ = 5 mV), checked against the frozen set.

    It is `train.benchmark.score`'s own per-process cache of the three, so `score(...,
    quick=True)` reuses them too instead of building a second suite. Read by
    tests/train/test_score.py, test_testset.py and test_benchmark.py (the saved agent
    scored again)."""
    from train.benchmark import score

    return score._reference(True, 0.005)


@pytest.fixture(scope="session")
def quick_suite(quick_reference):
    """The quick profile's suite (`quick_reference`'s)."""
    return quick_reference[0]


@pytest.fixture(scope="session")
def quick_benchmark(quick_ppo):
    """The session's one quick benchmark, `python -m train.benchmark --quick` on the
    session's quick PPO agent (`--agents` is the folder holding `quick_ppo`); returns its
    --out folder (<tmp>/benchmark, beside <tmp>/agents). Read by
    tests/train/test_benchmark.py; CI runs it nowhere else."""
    from train.benchmark import __main__ as benchmark

    out = quick_ppo.parent.parent / "benchmark"
    args = ["--quick", "--out", str(out), "--agents", str(quick_ppo.parent)]
    assert benchmark.main(args) == 0
    return out
