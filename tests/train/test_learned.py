"""Two-level statistics of learned controllers (train.learned)."""

import numpy as np
import pytest

from train.benchmark import learned


def test_two_level_interval_matches_a_direct_resampling():
    """The vectorised resampling equals a loop that draws seeds, then members, from the
    same generator stream; one seed of identical members gives a zero-width interval."""
    rng = np.random.default_rng(3)
    values = rng.normal(size=(5, 8))
    mean, low, high = learned.two_level_interval(values, seed=7, n_resamples=400)
    draw = np.random.default_rng(7)
    seeds = draw.integers(0, 5, size=(400, 5))
    members = draw.integers(0, 8, size=(400, 5, 8))
    means = [
        np.mean([values[s, members[r, i]] for i, s in enumerate(seeds[r])]) for r in range(400)
    ]
    assert mean == pytest.approx(values.mean())
    assert (low, high) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))
    assert low < mean < high
    same = learned.two_level_interval(np.full((1, 4), 0.3))
    assert same == pytest.approx((0.3, 0.3, 0.3))


def test_seed_spread_widens_the_interval():
    """Seeds that disagree make the interval wider than members alone would."""
    members = np.linspace(-1, 1, 8)
    agree = np.stack([members] * 5)
    disagree = agree + np.arange(5)[:, None]
    _, lo_a, hi_a = learned.two_level_interval(agree)
    _, lo_d, hi_d = learned.two_level_interval(disagree)
    assert hi_d - lo_d > 1.5 * (hi_a - lo_a)


def test_seed_average_pools_and_keeps_divergence():
    ok = lambda s, v: {"diverged": False, "score": s, "loss_vib": 2 * s, "v_rms": v, "v_peak": v}  # noqa: E731
    bad = {"diverged": True, "diverged_at_s": 1.0, "diverged_reason": "saturated limit cycle"}
    runs = [{"a": [ok(0.2, 3.0), ok(0.5, 1.0)]}, {"a": [ok(0.4, 4.0), bad]}]
    avg = learned.seed_average(runs)["a"]
    assert avg[0]["score"] == pytest.approx(0.3)
    assert avg[0]["v_rms"] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert avg[1]["diverged"] and avg[1]["diverged_reason"] == "saturated limit cycle"
