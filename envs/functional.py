"""The functional core of the FlexPPM environments: pure `reset` and `step` on pytrees.

In the style of gymnax:

    obs, state = reset(key, params)
    obs, state, reward, terminated, truncated, info = step(key, state, action, params)

are pure JAX (jit, vmap and grad them). An env step is `flexjax.loop.control_step` —
the kernel that `flexjax.rollout` scans — with the action as the controller's command,
plus an observation and a reward: the reward is minus the period's cost (the objective
summed on the plant grid), so an episode's return is minus the rollout's loss of the
same voltages. One env step is one control period T (default 1 ms = 10 plant steps).

Sensor noise: `reset` draws sample 0's from fold_in(episode key, 0), and `step` draws
the new sample's from its `key`. The Gymnasium classes pass fold_in(state.key, n + 1),
so an episode's noise is `flexjax.loop.SensorNoise(σ, state.key)`'s, as in a rollout.

Dtypes: observations and actions are float32; the plant runs in JAX's default float type
(float64 where the user has enabled x64, else float32). Nothing here changes JAX's
configuration.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax.control.open_loop import constant_voltage
from flexjax.divergence import DIVERGENCE_CODES, DIVERGENCE_DEFLECTION_M, sample_divergence
from flexjax.loop import LoopState, control_step, measure, white_noise
from flexjax.plant import Plant, PlantState, patch_deflection

from .config import RANDOMIZABLE, SCENARIOS, EnvConfig, build_pool, select_links
from .types import (
    ACCEL_SCALE,
    MAX_PREVIEW,
    OBS_BOUND,
    SENSOR_SCALE_V,
    EnvParams,
    EnvState,
    EpisodePlant,
    ScenarioPool,
    observation_layout,
)

__all__ = [
    "ACCEL_SCALE",
    "DIVERGENCE_CODES",
    "INFO_KEYS",
    "MAX_PREVIEW",
    "OBS_BOUND",
    "RANDOMIZABLE",
    "SCENARIOS",
    "SENSOR_SCALE_V",
    "EnvConfig",
    "EnvParams",
    "EnvState",
    "EpisodePlant",
    "ScenarioPool",
    "build_pool",
    "cost_cap",
    "divergence",
    "episode_key",
    "episode_plant",
    "observation",
    "observation_bounds",
    "observation_layout",
    "reset",
    "select_links",
    "step",
]

# info of every step, in this order (see `step`).
INFO_KEYS = (
    "t",
    "since_stop",
    "cost",
    "vib_energy",
    "w_patch_max",
    "divergence",
    "action_nonfinite",
    "w_probe",
    "v_act",
)


def episode_plant(state: EnvState, params: EnvParams) -> Plant:
    """The plant of the episode: its drawn plant, or the nominal one."""
    return params.plant if state.plant is None else state.plant.plant(params.constants)


def observation(
    params: EnvParams,
    sensors: Array,
    step_index: Array,
    since_stop: Array,
    rho_dd: Array,
    preview: Array | None = None,
) -> Array:
    """The float32 observation (n_obs,) of `observation_layout`. `preview`: the ρ̈ of
    samples n + 1 … n + P_v, (P_v, 3) m/s² (`ScenarioPool.preview`), needed where
    `params.preview` = P_v > 0 and ignored otherwise."""
    dtype = sensors.dtype
    progress = jnp.clip(step_index.astype(dtype) / params.n_steps, 0.0, 1.0)
    moving = (since_stop < 0).astype(dtype)
    parts = [
        _bounded(sensors.reshape(-1) / SENSOR_SCALE_V),
        jnp.stack([progress, moving]),
        _bounded(rho_dd / ACCEL_SCALE),
    ]
    if params.preview > 0:
        shape = (params.preview, 3)
        if preview is None or jnp.shape(preview) != shape:
            got = None if preview is None else jnp.shape(preview)
            raise ValueError(f"preview must have shape {shape} (params.preview), got {got}")
        parts.append(_bounded(jnp.reshape(preview, -1) / ACCEL_SCALE))
    return jnp.concatenate(parts).astype(jnp.float32)


def _observe(
    params: EnvParams, sensors: Array, scenario: Array, step_index: Array, since_stop: Array
) -> Array:
    """The observation of sample `step_index` of trajectory `scenario` (reset and step)."""
    pool = params.pool
    rho_dd = pool.rho_dd[scenario, step_index]
    ahead = pool.preview(scenario, step_index, params.preview) if params.preview else None
    return observation(params, sensors, step_index, since_stop, rho_dd, ahead)


def observation_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """Low and high bounds (float32) of the observation: ±`OBS_BOUND` for "sensors",
    "accel" and "preview" (where present), [0, 1] for "phase"."""
    layout = observation_layout(params)
    low = np.full(params.n_obs, -OBS_BOUND, np.float32)
    high = np.full(params.n_obs, OBS_BOUND, np.float32)
    low[layout["phase"]], high[layout["phase"]] = 0.0, 1.0
    return low, high


def _bounded(x: Array) -> Array:
    x = jnp.nan_to_num(x, nan=0.0, posinf=OBS_BOUND, neginf=-OBS_BOUND)
    return jnp.clip(x, -OBS_BOUND, OBS_BOUND)


def _sensors(params: EnvParams, plant: Plant, state: PlantState, key: Array) -> Array:
    """The measured sensor voltages (L, m) of `state`, with the noise drawn from `key`."""
    constants = plant.constants
    shape = constants.sensor_matrix.shape[:2]
    noise = params.noise_sigma * white_noise(key, shape, constants.omega.dtype)
    return measure(constants, state, jnp.zeros(()), noise if params.noisy else None).v_sensor


def divergence(plant: Plant, state: PlantState) -> tuple[Array, Array]:
    """MODEL.md §7's divergence at a sample (`flexjax.divergence.sample_divergence` of the
    patch deflections and q, q̇): the largest patch deflection |w| (m; inf where
    non-finite) and the code of `DIVERGENCE_CODES` (int32)."""
    return sample_divergence(patch_deflection(plant.constants, state.q), state.q, state.q_dot)


def cost_cap(params: EnvParams) -> float:
    """The cost that stands for a non-finite one (possible only on a diverging step): every
    point of the objective at the 5 mm divergence deflection over the step, at the
    largest phase weight."""
    w = params.weights
    phase_max = max(w.motion, w.residual * (1 + w.settling * params.rest_s / w.settling_time_s))
    return phase_max * (DIVERGENCE_DEFLECTION_M / w.deflection_ref_m) ** 2 * params.period


def episode_key(key: Array) -> Array:
    """The key of the episode that `reset(key, …)` starts (`EnvState.key`): the episode's
    sensor noise of sample n is drawn from fold_in(episode key, n)."""
    return jax.random.split(key, 3)[2]


def reset(
    key: Array, params: EnvParams, scenario: Array | int | None = None
) -> tuple[Array, EnvState]:
    """Start an episode at rest: pick a trajectory of the pool (uniformly, or `scenario`
    where it is given and ≥ 0) and, when randomised, draw the plant. Returns the
    observation of sample 0 and the state."""
    k_scenario, k_plant, k_episode = jax.random.split(key, 3)  # k_episode: episode_key(key)
    pool = params.pool
    index = jax.random.randint(k_scenario, (), 0, pool.n_scenarios, dtype=jnp.int32)
    if scenario is not None:
        given = jnp.asarray(scenario, jnp.int32)
        index = jnp.where(given >= 0, jnp.minimum(given, pool.n_scenarios - 1), index)
    drawn = (
        EpisodePlant.draw(k_plant, params.constants, params.spread) if params.randomized else None
    )
    state = EnvState(
        plant_state=PlantState.zeros(params.constants),
        sensors=jnp.zeros((params.history, *params.constants.sensor_matrix.shape[:2])),
        step=jnp.zeros((), jnp.int32),
        scenario=index,
        plant=drawn,
        key=k_episode,
    )
    plant = episode_plant(state, params)
    v0 = _sensors(params, plant, state.plant_state, jax.random.fold_in(k_episode, 0))
    sensors = state.sensors.astype(v0.dtype).at[0].set(v0)
    obs = _observe(params, sensors, index, state.step, pool.since_stop[index, 0])
    return obs, state.replace(sensors=sensors)


def step(
    key: Array, state: EnvState, action: Array, params: EnvParams
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """One env step: hold the voltages `action` (n_act,) × action_scale over the k plant
    steps of the control period (`control_step`), then measure.

    `action` is clipped to [−1, 1] (the Gymnasium classes raise on non-finite entries;
    here they propagate into the state, which then terminates, and
    `info["action_nonfinite"]` is set). `key` draws the new sample's sensor noise.

    Returns (obs, state, reward, terminated, truncated, info): reward = −(the period's
    cost; a non-finite one reads as `cost_cap`), terminated on divergence at the new
    sample, truncated at `params.max_steps`. `info` (INFO_KEYS), for the new sample: t (s),
    since_stop (s, < 0 while moving), cost (= −reward before the non-finite guard),
    vib_energy (∫ Σ (ω² q² + q̇²) dt over the step), w_patch_max (m), divergence (code),
    action_nonfinite, w_probe (L,) deflection at 3L/4 (m), v_act (n_act,) the applied
    voltages (V).
    """
    plant = episode_plant(state, params)
    weights = None if state.plant is None else state.plant.weights
    forcing = params.pool.forcing(plant, weights, state.scenario, state.step)
    action = jnp.asarray(action).astype(plant.constants.omega.dtype)
    v_cmd = (jnp.clip(action, -1.0, 1.0) * params.action_scale).reshape(state.sensors.shape[1:])
    t = state.step.astype(v_cmd.dtype) * params.period
    loop = LoopState(plant=state.plant_state, controller=None)
    loop, sample = control_step(
        plant, constant_voltage, v_cmd, loop, forcing, t, weights=params.weights
    )
    new = loop.plant
    sensors = jnp.concatenate([_sensors(params, plant, new, key)[None], state.sensors[:-1]])
    next_step = state.step + 1
    since_stop = params.pool.since_stop[state.scenario, next_step]
    obs = _observe(params, sensors, state.scenario, next_step, since_stop)
    w_max, code = divergence(plant, new)
    terminated = code > 0
    truncated = (next_step >= params.max_steps) & ~terminated
    reward = -jnp.where(jnp.isfinite(sample.cost), sample.cost, cost_cap(params))
    info = {
        "t": next_step.astype(t.dtype) * params.period,
        "since_stop": since_stop,
        "cost": sample.cost,
        "vib_energy": sample.vib_energy,
        "w_patch_max": w_max,
        "divergence": code,
        "action_nonfinite": ~jnp.all(jnp.isfinite(action)),
        "w_probe": jnp.sum(plant.constants.probe_shapes * new.q, axis=-1),
        "v_act": sample.v_act.reshape(-1),
    }
    state = state.replace(plant_state=new, sensors=sensors, step=next_step)
    return obs, state, reward, terminated, truncated, info
