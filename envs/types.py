"""The pytrees of the FlexPPM environments: `EnvParams` (fixed over an env's life),
`EnvState` (what changes during an episode), the scenario pool and the episode's plant.

Shapes: L simulated links (3, or 1 for FlexPPMLink1-v1), r modes, m patches per link,
H sensor samples in the observation, P trajectories in the pool, N_c env steps per
episode, k plant steps per env step, K quadrature nodes per plant step; `preview` future
samples of ρ̈ in the observation (MODEL.md §6 calls this horizon P; it is not the pool's).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.drive import Drive, ForcingWeights, NodeForcing, drive_of, forcing_weights
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import Plant, PlantState, StepCoefficients, step_coefficients
from flexjax.randomize import DRAWN_LEAVES, PlantSpread, draw

__all__ = [
    "ACCEL_SCALE",
    "MAX_PREVIEW",
    "OBS_BOUND",
    "SENSOR_SCALE_V",
    "EnvParams",
    "EnvState",
    "EpisodePlant",
    "ScenarioPool",
    "observation_layout",
]

SENSOR_SCALE_V = 10.0  # observation = V_s / 10 V (uncontrolled paper circle: peak ≈ 1.6)
ACCEL_SCALE = 10.0  # observation = ρ̈ / 10 m/s² (paper circle ≈ 1.2, random smooth ≲ 3)
OBS_BOUND = 100.0  # sensor and acceleration channels are clipped to ±100 (an ADC's range)
MAX_PREVIEW = 1000  # largest `preview` (future samples of ρ̈): 1 s ahead at the default 1 ms


@pytree_dataclass
class ScenarioPool:
    """The P trajectories an episode may follow, sampled for the plant.

    Env step n of trajectory p reads row [p, n] of the forcing: `drive` (the nominal
    plant's increments) when the plant is not randomised, else `nodes` (the plant-free
    ingredients, which each episode integrates with its own plant, `flexjax.drive`).
    """

    drive: Drive | None  # leaves (P, N_c, k, ...)
    nodes: NodeForcing | None  # leaves (P, N_c, k, ...)
    rho_dd: Array  # (P, N_c + 1, 3) commanded slider accelerations at the samples, m/s²
    since_stop: Array  # (P, N_c + 1) time since the stop at the samples, s

    @property
    def n_scenarios(self) -> int:
        return self.rho_dd.shape[0]

    def preview(self, scenario: Array, step: Array, horizon: int) -> Array:
        """ρ̈ of trajectory `scenario` at samples `step` + 1 … `step` + `horizon`,
        (horizon, 3), m/s²: the observation's "preview". Samples past the end of the run
        (N_c) repeat its last (the platform has stopped), as in `flexjax.drive.preview`."""
        last = self.rho_dd.shape[1] - 1
        rows = jnp.minimum(step + jnp.arange(1, horizon + 1, dtype=jnp.int32), last)
        return self.rho_dd[scenario, rows]

    def forcing(
        self, plant: Plant, weights: ForcingWeights | None, scenario: Array, step: Array
    ) -> Drive | Callable[[Array], Drive]:
        """The forcing of env step `step` of trajectory `scenario`, as
        `flexjax.loop.control_step` takes it: a function of the plant step j (nominal
        pool) or the period's `Drive` (k, ...), integrated for `plant` (randomised)."""
        if self.drive is not None:
            # Read inside the plant loop, one plant step at a time: a batch of
            # environments then reads the table where the step uses it instead of
            # gathering a (B, k, ...) block first.
            return lambda j: jax.tree.map(lambda x: x[scenario, step, j], self.drive)
        nodes = jax.tree.map(lambda x: x[scenario, step], self.nodes)
        return drive_of(nodes, plant.constants, weights)


@pytree_dataclass
class EpisodePlant:
    """The leaves of an episode's drawn plant (`flexjax.randomize.DRAWN_LEAVES`) and what
    follows from them; the rest of the constants is `EnvParams.constants`, shared."""

    omega: Array  # (L, r) natural frequencies, rad/s
    zeta: Array  # (L, r) damping ratios
    sensor_gain: Array  # (L, m)
    actuator_gain: Array  # (L, m)
    coefficients: StepCoefficients  # (L, r) exact transition over one plant step
    weights: ForcingWeights  # (K, L, r) of the rigid forcing

    @classmethod
    def of(cls, constants: ModelConstants) -> EpisodePlant:
        """The episode plant of `constants` (a drawn or given plant of the env's links)."""
        return cls(
            **{name: getattr(constants, name) for name in DRAWN_LEAVES},
            coefficients=step_coefficients(constants),
            weights=forcing_weights(constants),
        )

    @classmethod
    def draw(cls, key: Array, shared: ModelConstants, spread: PlantSpread) -> EpisodePlant:
        """A plant drawn around `shared` (`flexjax.randomize.draw`)."""
        return cls.of(draw(key, shared, spread))

    def plant(self, shared: ModelConstants) -> Plant:
        constants = shared.replace(**{name: getattr(self, name) for name in DRAWN_LEAVES})
        return Plant(constants=constants, coefficients=self.coefficients)


@pytree_dataclass
class EnvParams:
    """Configuration of an environment (fixed over its life)."""

    constants: ModelConstants  # nominal plant of the env's links (L, ...)
    plant: Plant  # the nominal plant with its step coefficients
    pool: ScenarioPool
    action_scale: Array  # () volts per unit action
    noise_sigma: Array  # () sensor noise σ, V
    spread: PlantSpread = static_field(default=PlantSpread.none())
    weights: ObjectiveWeights = static_field(default=DEFAULT_WEIGHTS)
    n_steps: int = static_field(default=1)  # env steps per episode (N_c)
    max_steps: int = static_field(default=1)  # truncation step (≤ n_steps)
    history: int = static_field(default=3)  # H, sensor samples in the observation
    rest_s: float = static_field(default=0.0)  # time from the stop to the end of the run, s
    noisy: bool = static_field(default=False)  # sensor noise on (noise_sigma > 0)
    preview: int = static_field(default=0)  # future samples of ρ̈ in the observation

    @property
    def randomized(self) -> bool:
        return not self.spread.is_zero

    @property
    def n_links(self) -> int:
        return self.constants.omega.shape[0]

    @property
    def n_patches(self) -> int:
        return self.constants.n_patches

    @property
    def n_actions(self) -> int:
        return self.n_links * self.n_patches

    @property
    def n_obs(self) -> int:
        return self.history * self.n_actions + 2 + 3 + 3 * self.preview

    @property
    def period(self) -> float:
        """Control period T = k × dt (s)."""
        return self.constants.dt * self.constants.substeps


@pytree_dataclass
class EnvState:
    """Everything that changes during an episode."""

    plant_state: PlantState  # (L, r) modal coordinates at the current sample
    sensors: Array  # (H, L, m) measured sensor voltages, newest first, V
    step: Array  # () int32 env steps taken
    scenario: Array  # () int32 index in the pool
    plant: EpisodePlant | None  # the episode's drawn plant; None: the nominal one
    key: Array  # the episode's PRNG key


def observation_layout(params: EnvParams) -> dict[str, slice]:
    """Where each part of the observation vector lies.

    - "sensors": (H, L, m) sensor voltages V_s / `SENSOR_SCALE_V`, newest first
      (sample n, n − 1, …; samples before t = 0 read 0), clipped to ±`OBS_BOUND`;
    - "phase": (2,) progress n / N_c in [0, 1], and 1 while the platform moves, 0 at rest;
    - "accel": (3,) commanded slider accelerations ρ̈ / `ACCEL_SCALE` at sample n
      (all three sliders), clipped to ±`OBS_BOUND`;
    - "preview" (only where `params.preview` = P_v > 0): (P_v, 3) the same at samples
      n + 1 … n + P_v, sample-major (sample n + 1's three sliders first); samples past the
      end of the run (N_c) repeat its last, as `flexjax.drive.preview` does.

    With `preview` = 0 (the default) the layout is `-v1`'s: the first three entries only.
    """
    n_sensor = params.history * params.n_actions
    layout = {
        "sensors": slice(0, n_sensor),
        "phase": slice(n_sensor, n_sensor + 2),
        "accel": slice(n_sensor + 2, n_sensor + 5),
    }
    if params.preview > 0:
        layout["preview"] = slice(n_sensor + 5, n_sensor + 5 + 3 * params.preview)
    return layout
