"""The frozen test set (train.testset): the default suite is the committed v1, smaller
suites are its prefixes, and a drifted member is refused."""

import dataclasses

import pytest

from flexjax.randomize import PlantSpread
from train.benchmark import testset
from train.harness import HarnessConfig, make_suite, profiles

QUICK = profiles.suite_sizes(profiles.QUICK)
# quick_suite: the session's quick suite, HarnessConfig(**QUICK) (tests/train/conftest.py).


def test_quick_suite_is_a_prefix_of_the_frozen_set(quick_suite):
    assert testset.check(quick_suite) == {
        "paper_circle": 1,
        "random_smooth": 2,
        "point_to_point": 2,
        "perturbed": 2,
    }
    frozen = testset.load()["sets"]
    assert [len(frozen[name]) for name in frozen] == [1, 8, 8, 8]


def test_a_drifted_trajectory_is_refused(quick_suite):
    s = quick_suite.set("random_smooth")
    swapped = dataclasses.replace(s, trajectories=s.trajectories[::-1])
    suite = dataclasses.replace(
        quick_suite, sets=[swapped if x.name == s.name else x for x in quick_suite.sets]
    )
    with pytest.raises(ValueError, match="member 0 of set 'random_smooth' drifted"):
        testset.check(suite)


def test_a_drifted_plant_is_refused(quick_suite):
    s = quick_suite.set("perturbed")
    moved = dataclasses.replace(s, constants=s.constants.replace(omega=s.constants.omega * 1.001))
    suite = dataclasses.replace(
        quick_suite, sets=[moved if x.name == s.name else x for x in quick_suite.sets]
    )
    with pytest.raises(ValueError, match="member 0 of set 'perturbed' drifted"):
        testset.check(suite)
    # A configuration that would draw other plants is refused on its face.
    with pytest.raises(ValueError, match="spread=.* differs from the frozen test set"):
        testset.check(make_suite(HarnessConfig(**QUICK, spread=PlantSpread(frequency=0.06))))


def test_another_seed_is_not_the_frozen_set():
    with pytest.raises(ValueError, match="seed=1 differs from the frozen test set"):
        testset.check(make_suite(HarnessConfig(**QUICK, seed=1)))
