"""`EnvConfig`: the constructor arguments of the FlexPPM environments, validated, and the
`EnvParams` they build (the plant of the env's links, the scenario pool)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.constants import ModelConstants, model_constants
from flexjax.drive import node_forcing, rigid_drive, sample_motion
from flexjax.geometry import HOME_POSE
from flexjax.objective import ObjectiveWeights
from flexjax.params import PlantParams
from flexjax.plant import Plant
from flexjax.randomize import PlantSpread
from flexjax.trajectories import (
    SPLITS,
    PaperCircle,
    PointToPoint,
    RandomSmooth,
    TrajectoryMix,
    sample_trajectories,
)

from .types import MAX_PREVIEW, EnvParams, ScenarioPool

__all__ = ["RANDOMIZABLE", "SCENARIOS", "EnvConfig", "build_pool", "select_links"]

SCENARIOS = ("paper-circle", "point-to-point", "random-smooth")
RANDOMIZABLE = tuple(f.name for f in dataclasses.fields(PlantSpread))
# `scenario_options` of "random-smooth" (RandomSmooth.sample's names) → TrajectoryMix fields.
_SMOOTH_OPTIONS = {
    "n_harmonics": "smooth_harmonics",
    "max_offset": "smooth_offset_m",
    "max_rotation": "smooth_rotation_rad",
    "frequency_range_hz": "smooth_frequency_hz",
    "t_window": "smooth_window_s",
}


def select_links(constants: ModelConstants, links: Sequence[int]) -> ModelConstants:
    """The constants of `links` only (per-link arrays keep a leading axis of len(links)).

    The links are decoupled under KED (MODEL.md §4), so simulating a subset is exact.
    """
    index = np.asarray(tuple(links), dtype=int)
    changes = {}
    for f in dataclasses.fields(constants):
        if f.metadata.get("static", False) or f.name == "v_saturation":
            continue
        value = getattr(constants, f.name)
        if jnp.ndim(value) >= 1 and jnp.shape(value)[0] == 3:
            changes[f.name] = jnp.asarray(value)[index]
    return dataclasses.replace(constants, **changes)


def _as_weights(value: ObjectiveWeights | Mapping[str, Any] | None) -> ObjectiveWeights:
    if value is None:
        return ObjectiveWeights()
    if isinstance(value, ObjectiveWeights):
        return value
    if isinstance(value, Mapping):
        return ObjectiveWeights(**value)
    raise ValueError(f"reward_weights must be an ObjectiveWeights or a dict, got {value!r}")


def _finite(name: str, value: Any, low: float, high: float, closed_low: bool = True) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok:
        v = float(value)
        ok = math.isfinite(v) and (v >= low if closed_low else v > low) and v <= high
    if not ok:
        bracket = "[" if closed_low else "("
        raise ValueError(f"{name} must be a number in {bracket}{low:g}, {high:g}], got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The constructor arguments of the FlexPPM environments, validated at construction.

    - `links`: 0-based links whose three PZT pairs are observed and actuated (the others
      are not simulated: links are decoupled under KED). (0, 1, 2) for FlexPPM-v1,
      (0,) for FlexPPMLink1-v1.
    - `scenario`: which trajectories episodes follow: "paper-circle", "point-to-point",
      "random-smooth", a trajectory (`flexjax.PaperCircle`, `PointToPoint`,
      `RandomSmooth`) or a sequence of trajectories of one duration (the pool).
    - `scenario_options`: keyword arguments of the family (`PaperCircle(**o)`,
      `PointToPoint(**o)`, or for "random-smooth" those of `RandomSmooth.sample`:
      n_harmonics, max_offset, max_rotation, frequency_range_hz, t_window, motion_time,
      rest).
    - `scenario_pool`, `scenario_seed`, `scenario_split`: random-smooth episodes draw
      from a pool of `scenario_pool` trajectories of `flexjax.trajectories`'
      sampler, split `scenario_split` ("train", "validation" or "test") and seed
      `scenario_seed`; each reset picks one at random.
    - `control_period`: env step in s, a whole multiple of `dt` (default 1 ms); `dt`:
      plant step (default 0.1 ms, MODEL.md §9).
    - `r_sim`: simulated modes per link; `saturation`: amplifier limit (V);
      `action_scale`: volts per unit action (≤ saturation); `sensor_noise`: σ (V).
    - `randomize`: relative half-widths of the plant spread drawn at each reset, keys of
      `RANDOMIZABLE` (`flexjax.randomize.PlantSpread`'s fields, e.g. {"frequency": 0.05}).
    - `reward_weights`: `flexjax.objective.ObjectiveWeights` (or a dict of its fields).
    - `history`: sensor samples in the observation (current and history − 1 past).
    - `preview`: future samples of the planned motion in the observation (MODEL.md §6's
      P, 0 … `MAX_PREVIEW`): the commanded slider accelerations ρ̈ of samples n + 1 … n +
      preview, scaled as the current ρ̈ (`envs.types.observation_layout`, "preview").
      0 (the default) leaves the `-v1` observation as it was.
    """

    links: tuple[int, ...] = (0, 1, 2)
    scenario: Any = "paper-circle"
    scenario_options: Mapping[str, Any] | None = None
    scenario_pool: int = 16
    scenario_seed: int = 0
    scenario_split: str = "train"
    control_period: float = 1e-3
    dt: float = 1e-4
    r_sim: int = 5
    saturation: float = 150.0
    action_scale: float = 20.0
    sensor_noise: float = 0.0
    randomize: Mapping[str, float] | None = None
    reward_weights: Any = None
    history: int = 3
    preview: int = 0

    def __post_init__(self) -> None:
        links = tuple(self.links)
        if (
            not links
            or len(set(links)) != len(links)
            or any(not isinstance(i, (int, np.integer)) or not 0 <= int(i) < 3 for i in links)
        ):
            raise ValueError(
                f"links must be distinct 0-based link indices in 0 … 2, got {self.links!r}"
            )
        object.__setattr__(self, "links", tuple(sorted(int(i) for i in links)))
        if isinstance(self.scenario, str) and self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose one of {SCENARIOS}")
        for name in ("scenario_pool", "history"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name} must be an integer ≥ 1, got {value!r}")
        preview = self.preview
        if (
            not isinstance(preview, (int, np.integer))
            or isinstance(preview, bool)
            or not 0 <= preview <= MAX_PREVIEW
        ):
            raise ValueError(
                f"preview must be an integer in 0 … {MAX_PREVIEW} (future samples of the "
                f"commanded accelerations in the observation), got {preview!r}"
            )
        object.__setattr__(self, "preview", int(preview))
        if not isinstance(self.scenario_seed, (int, np.integer)):
            raise ValueError(f"scenario_seed must be an integer, got {self.scenario_seed!r}")
        if self.scenario_split not in SPLITS:
            raise ValueError(f"scenario_split must be one of {SPLITS}, got {self.scenario_split!r}")
        _finite("dt", self.dt, 0.0, 1.0, closed_low=False)
        _finite("control_period", self.control_period, 0.0, 10.0, closed_low=False)
        _finite("saturation", self.saturation, 0.0, 1e4, closed_low=False)
        _finite("action_scale", self.action_scale, 0.0, self.saturation, closed_low=False)
        _finite("sensor_noise", self.sensor_noise, 0.0, 1e3)
        spreads = dict(self.randomize or {})
        unknown = set(spreads) - set(RANDOMIZABLE)
        if unknown:
            raise ValueError(f"cannot randomise {sorted(unknown)}; choose among {RANDOMIZABLE}")
        for name, value in spreads.items():
            _finite(f"randomize[{name!r}]", value, 0.0, 0.5)
        object.__setattr__(self, "reward_weights", _as_weights(self.reward_weights))
        if self.scenario_options is not None and not isinstance(self.scenario_options, Mapping):
            raise ValueError(f"scenario_options must be a dict, got {self.scenario_options!r}")
        # Validates dt, control_period (whole multiple), r_sim and saturation.
        self.plant_params()

    def plant_params(self) -> PlantParams:
        """The flexjax plant (all three links) at the env's control period."""
        return PlantParams.timed(self.r_sim, self.dt, self.control_period, self.saturation)

    def spread(self) -> PlantSpread:
        """The plant spread drawn at each reset (zero: the nominal plant)."""
        return PlantSpread.from_mapping(self.randomize)

    def trajectories(self, dtype=None) -> list:
        """The trajectories of the pool."""
        options = dict(self.scenario_options or {})
        scenario = self.scenario
        try:
            if scenario == "paper-circle":
                return [PaperCircle(**options)]
            if scenario == "point-to-point":
                home = np.asarray(HOME_POSE)
                options.setdefault("start", home)
                options.setdefault("end", home + np.asarray([0.015, 0.010, math.radians(2.0)]))
                options["start"] = jnp.asarray(options["start"], dtype=dtype)
                options["end"] = jnp.asarray(options["end"], dtype=dtype)
                return [PointToPoint(**options)]
            if scenario == "random-smooth":
                return self._random_smooth(options, dtype)
        except TypeError as error:
            raise ValueError(f"bad scenario_options for {scenario!r}: {error}") from error
        if isinstance(scenario, (PaperCircle, PointToPoint, RandomSmooth)):
            return [scenario]
        if (
            isinstance(scenario, Sequence)
            and scenario
            and all(isinstance(s, (PaperCircle, PointToPoint, RandomSmooth)) for s in scenario)
        ):
            return list(scenario)
        raise ValueError(
            f"scenario must be one of {SCENARIOS}, a flexjax trajectory or a sequence of them, "
            f"got {scenario!r}"
        )

    def _random_smooth(self, options: dict[str, Any], dtype) -> list:
        motion = float(options.pop("motion_time", 1.0))
        rest = float(options.pop("rest", 0.3))
        unknown = set(options) - set(_SMOOTH_OPTIONS)
        if unknown:
            raise TypeError(f"unknown random-smooth options {sorted(unknown)}")
        fields = {_SMOOTH_OPTIONS[k]: v for k, v in options.items()}
        if "smooth_frequency_hz" in fields:
            fields["smooth_frequency_hz"] = tuple(fields["smooth_frequency_hz"])
        mix = TrajectoryMix.only("random_smooth", rest_s=rest, **fields)
        return sample_trajectories(
            self.scenario_split, int(self.scenario_seed), self.scenario_pool, motion + rest,
            mix, dtype=dtype,
        )  # fmt: skip

    def episode_steps(self) -> int:
        """Env steps of one episode (N_c of the pool's duration)."""
        duration = float(self.trajectories()[0].duration)
        return int(round(duration / self.control_period))

    def build(self) -> tuple[EnvParams, list]:
        """EnvParams (JAX default float dtype) and the pool's trajectories."""
        dtype = jnp.result_type(float)
        plant = self.plant_params()
        full = model_constants(plant, dtype=dtype)
        constants = select_links(full, self.links)
        trajectories = self.trajectories(dtype)
        spread = self.spread()
        pool, rest_s = build_pool(
            trajectories, plant, full, self.links, randomized=not spread.is_zero
        )
        n_steps = pool.rho_dd.shape[1] - 1
        params = EnvParams(
            constants=constants,
            plant=Plant.of(constants),
            pool=pool,
            action_scale=jnp.asarray(self.action_scale, dtype),
            noise_sigma=jnp.asarray(self.sensor_noise, dtype),
            spread=spread,
            weights=self.reward_weights,
            n_steps=n_steps,
            max_steps=n_steps,
            history=self.history,
            rest_s=rest_s,
            noisy=self.sensor_noise > 0,
            preview=self.preview,
        )
        return params, trajectories


def build_pool(
    trajectories: Sequence[Any],
    plant: PlantParams,
    full: ModelConstants,
    links: Sequence[int],
    randomized: bool,
) -> tuple[ScenarioPool, float]:
    """The pool of `trajectories` (all of one duration; unreachable poses raise) for the
    env's `links` of the three-link plant `full`, and the longest rest after a stop (s).
    With `randomized` the pool holds the plant-free forcing ingredients (each episode
    integrates them with its own plant), else the nominal plant's increments."""
    k = plant.substeps
    index = np.asarray(tuple(links))
    dtype = full.omega.dtype
    motions = [sample_motion(t, plant.geometry, plant.dt, k, dtype=dtype) for t in trajectories]
    lengths = {m.since_stop.shape[0] for m in motions}
    if len(lengths) != 1:
        durations = sorted({float(t.duration) for t in trajectories})
        raise ValueError(f"the trajectories of a pool must share one duration, got {durations} s")
    n_c = lengths.pop() // k

    def per_step(x, link_axis=None):  # (N, ...) → (N_c, k, ...), the env's links only
        x = jnp.asarray(x)
        if link_axis is not None:
            x = jnp.take(x, index, axis=link_axis)
        return x.reshape(n_c, k, *x.shape[1:])

    drives, nodes = [], []
    for motion in motions:
        if randomized:
            forcing, out = node_forcing(motion, full.guide_angle), nodes
            link_axes = {"slider": -1, "beta_dd": -1, "beta_d_sq": -1}
        else:
            forcing, out = rigid_drive(motion, full), drives
            link_axes = {"dq": 1, "dv": 1, "beta_d_sq": 1}
        fields = [f.name for f in dataclasses.fields(forcing)]
        out.append(
            forcing.replace(**{f: per_step(getattr(forcing, f), link_axes.get(f)) for f in fields})
        )
    stack = lambda xs: None if not xs else jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    pool = ScenarioPool(
        drive=stack(drives),
        nodes=stack(nodes),
        rho_dd=jnp.stack([m.samples.rho_dd for m in motions]),
        since_stop=jnp.stack([m.since_stop_samples for m in motions]),
    )
    rest_s = max(float(t.duration) - float(t.motion_time) for t in trajectories)
    return pool, rest_s
