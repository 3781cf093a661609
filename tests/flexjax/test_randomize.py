"""`flexjax.randomize`: the one plant spread (MODEL.md §5)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from flexjax.randomize import DRAWN_LEAVES, PlantSpread, draw, draw_axes, draw_many

N_DRAWS = 256


@pytest.fixture(scope="module")
def plants(constants):
    return draw_many(jax.random.key(0), constants, N_DRAWS)


def test_defaults_are_model_md_spread():
    spread = PlantSpread()
    assert (spread.frequency, spread.damping, spread.sensor_gain, spread.actuator_gain) == (
        0.05, 0.20, 0.10, 0.10,
    )  # fmt: skip


def test_factors_lie_in_their_bounds_and_use_them(constants, plants):
    """Each drawn leaf is the nominal times 1 + U(−s, s): inside the bound, and the 256
    draws come within 5 % of it at both ends."""
    widths = dict(zip(DRAWN_LEAVES, PlantSpread().widths(), strict=True))
    for name, width in widths.items():
        factor = np.asarray(getattr(plants, name)) / np.asarray(getattr(constants, name))
        assert np.all(np.abs(factor - 1) <= width * (1 + 1e-12)), name
        assert factor.max() > 1 + 0.95 * width and factor.min() < 1 - 0.95 * width, name


def test_one_factor_per_link_and_mode_and_per_patch(constants, plants):
    """Frequencies and damping are drawn per link and mode, the gains per patch: the
    entries of one draw are not tied to each other (their correlation over the draws is
    near 0), and a draw's shape is the nominal leaf's."""
    shapes = {"omega": (3, 5), "zeta": (3, 5), "sensor_gain": (3, 3), "actuator_gain": (3, 3)}
    for name, shape in shapes.items():
        values = np.asarray(getattr(plants, name))
        assert values.shape == (N_DRAWS, *shape), name
        factors = (values / np.asarray(getattr(constants, name))).reshape(N_DRAWS, -1)
        corr = np.corrcoef(factors.T)
        off_diagonal = corr[~np.eye(corr.shape[0], dtype=bool)]
        assert np.abs(off_diagonal).max() < 0.3, name  # 256 draws: |r| ~ 0.06 by chance


def test_other_leaves_are_shared_and_nominal(constants, plants):
    for f in dataclasses.fields(constants):
        if f.metadata.get("static") or f.name in DRAWN_LEAVES:
            continue
        np.testing.assert_array_equal(getattr(plants, f.name), getattr(constants, f.name))
    axes = draw_axes(constants)
    assert {name for name in DRAWN_LEAVES if getattr(axes, name) == 0} == set(DRAWN_LEAVES)
    assert jax.tree.leaves(axes) == [0] * len(DRAWN_LEAVES)


def test_zero_spread_is_the_nominal_plant_and_draws_are_seeded(constants):
    nominal = draw(jax.random.key(3), constants, PlantSpread.none())
    for name in DRAWN_LEAVES:
        np.testing.assert_array_equal(getattr(nominal, name), getattr(constants, name))
    a = draw(jax.random.key(5), constants)
    b = draw(jax.random.key(5), constants)
    c = draw(jax.random.key(6), constants)
    np.testing.assert_array_equal(a.omega, b.omega)
    assert not np.array_equal(a.omega, c.omega)


def test_bad_spreads_raise():
    for bad in ({"frequency": -0.1}, {"damping": 1.0}, {"sensor_gain": float("nan")}):
        with pytest.raises(ValueError, match="plant spread"):
            PlantSpread(**bad)
    with pytest.raises(ValueError, match="cannot spread"):
        PlantSpread.from_mapping({"stiffness": 0.1})
    assert PlantSpread.from_mapping({"frequency": 0.05}) == PlantSpread(0.05, 0.0, 0.0, 0.0)
