"""The one definition of a perturbed plant (MODEL.md §5 "Plant spread").

A drawn plant is the nominal `ModelConstants` with four leaves multiplied by uniform
factors 1 + U(−s, s), independent per entry:

- `omega` (3, r): a frequency factor per link and mode, s = `PlantSpread.frequency`;
- `zeta` (3, r): a damping factor per link and mode, s = `damping`;
- `sensor_gain` (3, m): a sensor gain per patch, s = `sensor_gain`;
- `actuator_gain` (3, m): an actuator gain per patch, s = `actuator_gain`.

Tuning, the environments' domain randomisation and the benchmark's perturbed set all
draw with `draw`, so "the plant spread" means the same thing everywhere.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
from jax import Array

from flexjax.constants import ModelConstants

__all__ = ["DRAWN_LEAVES", "PlantSpread", "draw", "draw_axes", "draw_many"]

DRAWN_LEAVES = ("omega", "zeta", "sensor_gain", "actuator_gain")


@dataclasses.dataclass(frozen=True)
class PlantSpread:
    """Relative half-widths of the uniform plant factors (MODEL.md §5's defaults).
    Hashable; `PlantSpread.none()` draws the nominal plant."""

    frequency: float = 0.05
    damping: float = 0.20
    sensor_gain: float = 0.10
    actuator_gain: float = 0.10

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and 0 <= value < 1):
                raise ValueError(f"plant spread {f.name} must lie in [0, 1), got {value!r}")

    @classmethod
    def none(cls) -> PlantSpread:
        return cls(frequency=0.0, damping=0.0, sensor_gain=0.0, actuator_gain=0.0)

    @classmethod
    def from_mapping(cls, spreads: Mapping[str, float] | None) -> PlantSpread:
        """A spread from {field: half-width}; the fields not given are 0."""
        spreads = dict(spreads or {})
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = set(spreads) - set(names)
        if unknown:
            raise ValueError(f"cannot spread {sorted(unknown)}; choose among {names}")
        return cls(**{name: spreads.get(name, 0.0) for name in names})

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in dataclasses.fields(self))

    def widths(self) -> tuple[float, float, float, float]:
        """The half-widths in the order of `DRAWN_LEAVES`."""
        return (self.frequency, self.damping, self.sensor_gain, self.actuator_gain)


def draw(
    key: Array, constants: ModelConstants, spread: PlantSpread = PlantSpread()
) -> ModelConstants:
    """One plant drawn around `constants` (pure JAX: jit and vmap it over keys)."""
    keys = jax.random.split(key, len(DRAWN_LEAVES))
    dtype = constants.omega.dtype
    changes = {}
    for k, name, width in zip(keys, DRAWN_LEAVES, spread.widths(), strict=True):
        value = getattr(constants, name)
        u = jax.random.uniform(k, value.shape, dtype, minval=-1.0, maxval=1.0)
        changes[name] = value * (1 + width * u)
    return constants.replace(**changes)


def draw_many(
    key: Array, constants: ModelConstants, n: int, spread: PlantSpread = PlantSpread()
) -> ModelConstants:
    """`n` plants: `draw` of n keys split from `key`. Only the `DRAWN_LEAVES` carry a
    leading axis of n; batch them with `draw_axes()` as `rollout_batch`'s in_axes."""
    keys = jax.random.split(key, n)
    plants = jax.vmap(lambda k: draw(k, constants, spread))(keys)
    return constants.replace(**{name: getattr(plants, name) for name in DRAWN_LEAVES})


def draw_axes(constants: ModelConstants) -> ModelConstants:
    """The in_axes of the plants of `draw_many`: 0 on the drawn leaves, None elsewhere."""
    axes = jax.tree.map(lambda _: None, constants)
    return axes.replace(**{name: 0 for name in DRAWN_LEAVES})
