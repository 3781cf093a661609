"""The functional core of the FlexPPM environments: pure `reset` and `step` on pytrees.

In the style of gymnax: the configuration lives in `EnvParams`, everything that changes
during an episode in `EnvState`, and

    obs, state = reset(key, params)
    obs, state, reward, terminated, truncated, info = step(key, state, action, params)

are pure JAX (usable under `jit`, `vmap` and `grad`). The Gymnasium classes wrap them:
`envs.flex_ppm` runs `step`'s pieces (`_voltages`, `_forcing`, `_plant_cost`,
`_plant_step`, `_measure`, `_divergence`, `observation`) as phases of one compiled loop on
packed arrays, `envs.vector` runs `step_batch`, the same step for N environments with the
batch axis last.

The plant is flexjax's (MODEL.md §4–5): `step_coefficients`, `plant_step`,
`sensor_voltages`, `actuator_force`, and the rigid-motion forcing of
`flexjax.drive.rigid_drive`, evaluated here one env step at a time from a precomputed
`ScenarioPool` (so a randomised plant needs no per-episode drive array). The reward is
−`flexjax.objective.sample_cost` summed over the plant steps of the env step: an
episode's return is minus the tuning loss of the same voltages (MODEL.md §7 metrics and
the tuning objective agree by construction).

One env step = one control period T (default 1 ms = 10 plant steps of 0.1 ms): the action
is held (zero-order hold) over its plant steps; the observation is the measurement at
the end of the period.

Dtypes: observations and actions are float32; the plant runs in JAX's default float type
(float64 where the user has enabled x64, else float32). Nothing here changes JAX's
configuration.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants, model_constants
from flexjax.control.base import Measurement
from flexjax.drive import QUADRATURE_POINTS, sample_motion, rigid_drive
from flexjax.geometry import HOME_POSE
from flexjax.metrics import DIVERGENCE_DEFLECTION_M
from flexjax.objective import ObjectiveWeights, sample_cost
from flexjax.params import ModalParams, PlantParams
from flexjax.plant import (
    PlantState,
    StepCoefficients,
    actuator_force,
    impulse_response,
    modal_energy,
    patch_deflection,
    plant_step,
    sensor_voltages,
    step_coefficients,
)
from flexjax.rollout import Sample
from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

__all__ = [
    "ACCEL_SCALE",
    "DIVERGENCE_CODES",
    "OBS_BOUND",
    "RANDOMIZABLE",
    "SCENARIOS",
    "SENSOR_SCALE_V",
    "EnvConfig",
    "EnvParams",
    "EnvState",
    "EpisodePlant",
    "ScenarioPool",
    "INFO_KEYS",
    "episode_plant",
    "integrate",
    "observation",
    "observation_bounds",
    "observation_layout",
    "randomize_constants",
    "reset",
    "select_links",
    "step",
    "step_batch",
    "step_batch_loaded",
    "step_rows",
]

SENSOR_SCALE_V = 10.0  # observation = V_s / 10 V (uncontrolled paper circle: peak ≈ 1.6)
ACCEL_SCALE = 10.0  # observation = ρ̈ / 10 m/s² (paper circle ≈ 1.2, random smooth ≲ 3)
OBS_BOUND = 100.0  # sensor and acceleration channels are clipped to ±100 (an ADC's range)
SCENARIOS = ("paper-circle", "point-to-point", "random-smooth")
RANDOMIZABLE = ("frequency", "damping", "sensor_gain", "actuator_gain")
DIVERGENCE_CODES = {0: "", 1: "non-finite state", 2: "patch deflection above 5 mm"}
N_NODES = QUADRATURE_POINTS  # Gauss–Legendre nodes of the rigid forcing per plant step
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


# ---------------------------------------------------------------------------------------
# pytrees


@pytree_dataclass
class ScenarioPool:
    """P precomputed scenarios of one timing, as one packed row per env step.

    Row n of scenario p holds what the env step from sample n to n + 1 reads (one
    contiguous slice): for its k plant steps, the rigid forcing, β̇² at mid-step and the
    time since the stop; then the commanded slider accelerations ρ̈ (3,) and the time
    since the stop at sample n + 1 (for the observation). `first` holds the latter two
    for sample 0. The rigid forcing is, when `drive_ready`, flexjax's
    `rigid_drive(scenario, constants)` increments dq, dv (k, L, r) of the nominal plant;
    otherwise (randomised plants) the constants-free ingredients ρ̈ sin(α − β) and β̈ at
    the K quadrature nodes (k, K, L), from which each step integrates its own plant's
    forcing.
    """

    rows: Array  # (P, N_c, W)
    first: Array  # (P, 4) ρ̈ and time since the stop at sample 0
    substeps: int = static_field()  # k
    n_links: int = static_field()  # L
    n_modes: int = static_field()  # r
    drive_ready: bool = static_field()

    @property
    def n_scenarios(self) -> int:
        return self.rows.shape[0]

    def layout(self) -> dict[str, tuple[int, ...]]:
        k, nl = self.substeps, self.n_links
        if self.drive_ready:
            drive = {"dq": (k, nl, self.n_modes), "dv": (k, nl, self.n_modes)}
        else:
            drive = {"slider": (k, N_NODES, nl), "beta_dd": (k, N_NODES, nl)}
        return {
            **drive,
            "beta_d_sq": (k, nl),
            "since_stop": (k,),
            "next_rho_dd": (3,),
            "next_since_stop": (1,),
        }

    def slices(self) -> dict[str, slice]:
        """Where each field of `layout` lies in a row."""
        out, start = {}, 0
        for name, shape in self.layout().items():
            out[name] = slice(start, start + math.prod(shape))
            start = out[name].stop
        return out

    def fields(self, row: Array) -> dict[str, Array]:
        """Unpack one row (W,) into named arrays."""
        shapes = self.layout()
        return {name: row[where].reshape(shapes[name]) for name, where in self.slices().items()}


@pytree_dataclass
class EpisodePlant:
    """What differs between the episodes' plants (see `randomize_constants`); the rest of
    the model constants is `EnvParams.constants`, shared."""

    omega: Array  # (L, r) natural frequencies, rad/s
    zeta: Array  # (L, r) damping ratios
    sensor_constant: Array  # (L,) λ_s, V/rad
    actuator_constant: Array  # (L,) λ_a, N·m/V
    coefficients: StepCoefficients  # (L, r) exact transition over one plant step
    drive_q: Array  # (K, L, r) quadrature weights h w_k φ_q(h − s_k) of the rigid forcing
    drive_v: Array  # (K, L, r)

    def constants(self, shared: ModelConstants) -> ModelConstants:
        """The episode's ModelConstants."""
        return shared.replace(
            omega=self.omega,
            zeta=self.zeta,
            sensor_constant=self.sensor_constant,
            actuator_constant=self.actuator_constant,
        )


@pytree_dataclass
class EnvParams:
    """Configuration of an environment (fixed over its life)."""

    constants: ModelConstants  # nominal plant of the env's links (L, ...)
    pool: ScenarioPool
    action_scale: Array  # () volts per unit action
    noise_sigma: Array  # () sensor noise σ, V
    spread: Array  # (4,) relative half-widths of the uniform factors of RANDOMIZABLE
    weights: ObjectiveWeights = static_field(default=ObjectiveWeights())
    n_steps: int = static_field(default=1)  # env steps per episode (N_c)
    max_steps: int = static_field(default=1)  # truncation step (≤ n_steps)
    history: int = static_field(default=3)  # sensor samples in the observation
    rest_s: float = static_field(default=0.0)  # time from the stop to the end of the run, s
    noisy: bool = static_field(default=False)
    randomized: bool = static_field(default=False)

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
        return self.history * self.n_actions + 2 + 3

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
    plant: EpisodePlant
    key: Array  # (2,) uint32 the episode's key


# ---------------------------------------------------------------------------------------
# plant helpers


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


def _quadrature(dtype) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1], as `flexjax.drive` uses them."""
    x, w = np.polynomial.legendre.leggauss(N_NODES)
    return ((x + 1) / 2).astype(dtype), (w / 2).astype(dtype)


def episode_plant(constants: ModelConstants) -> EpisodePlant:
    """Step coefficients and rigid-forcing weights of `constants` (pure JAX)."""
    dtype = constants.omega.dtype
    x01, w01 = _quadrature(dtype)
    dt = constants.dt
    lag = dt * (1 - jnp.asarray(x01, dtype))
    response_q, response_v = impulse_response(constants.omega, constants.zeta, lag[:, None, None])
    weight = dt * jnp.asarray(w01, dtype)[:, None, None]
    return EpisodePlant(
        omega=constants.omega,
        zeta=constants.zeta,
        sensor_constant=constants.sensor_constant,
        actuator_constant=constants.actuator_constant,
        coefficients=step_coefficients(constants),
        drive_q=weight * response_q,
        drive_v=weight * response_v,
    )


def randomize_constants(constants: ModelConstants, key: Array, spread: Array) -> ModelConstants:
    """A plant drawn around `constants`: uniform factors 1 + U(−s, s) on the natural
    frequencies (one per link, all modes together: a stiffer or lighter link), the
    damping ratios (per link and mode), and the sensor and actuator constants λ_s, λ_a
    (per link), with s = `spread` (4,) in the order of `RANDOMIZABLE`."""
    n_links, r = constants.omega.shape
    dtype = constants.omega.dtype
    keys = jax.random.split(key, 4)
    spread = jnp.asarray(spread, dtype)

    def factor(k: Array, s: Array, shape: tuple[int, ...]) -> Array:
        return 1 + s * jax.random.uniform(k, shape, dtype, minval=-1.0, maxval=1.0)

    return constants.replace(
        omega=constants.omega * factor(keys[0], spread[0], (n_links, 1)),
        zeta=constants.zeta * factor(keys[1], spread[1], (n_links, r)),
        sensor_constant=constants.sensor_constant * factor(keys[2], spread[2], (n_links,)),
        actuator_constant=constants.actuator_constant * factor(keys[3], spread[3], (n_links,)),
    )


# ---------------------------------------------------------------------------------------
# observation


def observation_layout(params: EnvParams) -> dict[str, slice]:
    """Where each part of the observation vector lies.

    - "sensors": (H, L, m) sensor voltages V_s / `SENSOR_SCALE_V`, newest first
      (sample n, n − 1, …; samples before t = 0 read 0), clipped to ±`OBS_BOUND`;
    - "phase": (2,) progress n / N_c in [0, 1], and 1 while the platform moves, 0 at rest;
    - "accel": (3,) commanded slider accelerations ρ̈ / `ACCEL_SCALE` at sample n
      (all three sliders), clipped to ±`OBS_BOUND`.
    """
    n_sensor = params.history * params.n_actions
    return {
        "sensors": slice(0, n_sensor),
        "phase": slice(n_sensor, n_sensor + 2),
        "accel": slice(n_sensor + 2, n_sensor + 5),
    }


def observation_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """Low and high bounds (float32) of the observation."""
    layout = observation_layout(params)
    low = np.full(params.n_obs, -OBS_BOUND, np.float32)
    high = np.full(params.n_obs, OBS_BOUND, np.float32)
    low[layout["phase"]], high[layout["phase"]] = 0.0, 1.0
    return low, high


def _bounded(x: Array) -> Array:
    x = jnp.nan_to_num(x, nan=0.0, posinf=OBS_BOUND, neginf=-OBS_BOUND)
    return jnp.clip(x, -OBS_BOUND, OBS_BOUND)


def observation(
    params: EnvParams, sensors: Array, step_index: Array, since_stop: Array, rho_dd: Array
) -> Array:
    """The float32 observation (n_obs,) of `observation_layout`."""
    dtype = sensors.dtype
    progress = step_index.astype(dtype) / params.n_steps
    moving = (since_stop < 0).astype(dtype)
    # [progress, moving] by a select rather than a stack: one operand of the concatenate
    # below instead of two (XLA:CPU fuses concatenates of at most 8 operands).
    phase = jnp.where(jnp.arange(2) == 0, jnp.clip(progress, 0.0, 1.0), moving)
    parts = [
        _bounded(sensors.reshape(-1) / SENSOR_SCALE_V),
        phase,
        _bounded(rho_dd / ACCEL_SCALE),
    ]
    return jnp.concatenate(parts).astype(jnp.float32)


def _push(history: Array, newest: Array) -> Array:
    """The sensor history (H, L, m) with `newest` (L, m) in front and the oldest dropped,
    as one select: a single concatenate operand where it is packed (see `observation`),
    for the single env's step; `_finish` concatenates (better vectorised, for N envs)."""
    older = jnp.roll(history, 1, axis=0)
    first = (jnp.arange(history.shape[0]) == 0)[:, None, None]
    return jnp.where(first, newest[None].astype(history.dtype), older)


def _measure(
    params: EnvParams, constants: ModelConstants, q: Array, key: Array, draw: Array | None = None
) -> Array:
    """The measured sensor voltages (L, m) of modal coordinates q: V_s plus, with sensor
    noise, σ × a standard normal draw from `key` (or `draw`, that draw made already)."""
    v = sensor_voltages(constants, q)
    if params.noisy:
        if draw is None:
            draw = _noise_draw(key, v.shape, v.dtype)
        v = v + params.noise_sigma * draw
    return v


def _noise_draw(key: Array, shape: tuple[int, ...], dtype) -> Array:
    return jax.random.normal(key, shape, dtype)


# ---------------------------------------------------------------------------------------
# reset and step


def _row(params: EnvParams, scenario: Array, index: Array) -> Array:
    """Row `index` of scenario `scenario`, (W,)."""
    rows = params.pool.rows
    start = (scenario, index, jnp.zeros((), index.dtype))
    return jax.lax.dynamic_slice(rows, start, (1, 1, rows.shape[-1]))[0, 0]


def reset(
    key: Array, params: EnvParams, scenario: Array | int | None = None
) -> tuple[Array, EnvState]:
    """Start an episode: pick a scenario of the pool (uniformly, or `scenario` where it is
    given and ≥ 0), draw the plant (when randomised), start at rest. Returns the
    observation of sample 0 and the state."""
    k_scenario, k_plant, k_episode, k_noise = jax.random.split(key, 4)
    drawn = jax.random.randint(k_scenario, (), 0, params.pool.n_scenarios, dtype=jnp.int32)
    if scenario is not None:
        chosen = jnp.asarray(scenario, jnp.int32)
        drawn = jnp.where(chosen >= 0, jnp.minimum(chosen, params.pool.n_scenarios - 1), drawn)
    scenario = drawn
    constants = params.constants
    if params.randomized:
        constants = randomize_constants(constants, k_plant, params.spread)
    plant = episode_plant(constants)
    plant_state = PlantState.zeros(constants)
    v0 = _measure(params, constants, plant_state.q, k_noise)
    sensors = jnp.zeros((params.history, *v0.shape), v0.dtype).at[0].set(v0)
    step0 = jnp.zeros((), jnp.int32)
    first = params.pool.first[scenario]
    obs = observation(params, sensors, step0, first[3], first[:3])
    state = EnvState(
        plant_state=plant_state,
        sensors=sensors,
        step=step0,
        scenario=scenario,
        plant=plant,
        key=k_episode,
    )
    return obs, state


@pytree_dataclass
class _Held:
    """What an env step holds over its plant steps (from `_prepare`)."""

    v_cmd: Array  # (L, m) commanded voltages
    v_act: Array  # (L, m) after saturation
    force_per_mass: Array  # (L, r) actuator force / m_j
    dq: Array  # (k, L, r) rigid-forcing increments of each plant step
    dv: Array  # (k, L, r)
    beta_d_sq: Array  # (k, L)
    action_nonfinite: Array  # ()


_NOT_PER_SUBSTEP = ("next_rho_dd", "next_since_stop")  # row fields of the env step's end


def _prepare(state: EnvState, action: Array, params: EnvParams, rows: Array) -> _Held:
    """Voltages and forcing of one env step (before its plant steps)."""
    return _prepare_at(state, action, params, rows, None)


def _prepare_at(
    state: EnvState, action: Array, params: EnvParams, rows: Array, substep: Array | None
) -> _Held:
    """`_prepare` for plant step `substep` of the env step only (its dq, dv (L, r) and
    β̇² (L,)), or for all k of them (None). One plant step's forcing is what a loop over
    the plant steps needs per iteration: the randomised plant's quadrature forcing of all
    k steps at once is k times the work."""
    v_cmd, v_act, force_per_mass, nonfinite = _voltages(state, action, params)
    dq, dv, beta_d_sq = _forcing(state, params, rows, substep)
    return _Held(
        v_cmd=v_cmd,
        v_act=v_act,
        force_per_mass=force_per_mass,
        dq=dq,
        dv=dv,
        beta_d_sq=beta_d_sq,
        action_nonfinite=nonfinite,
    )


def _voltages(state: EnvState, action: Array, params: EnvParams) -> tuple[Array, ...]:
    """The held part of `_Held` (v_cmd, v_act, force_per_mass, action_nonfinite): the
    same for every plant step of the env step."""
    c = state.plant.constants(params.constants)
    n_links, m = c.sensor_matrix.shape[:2]
    action = jnp.asarray(action).astype(c.omega.dtype)
    v_cmd = (jnp.clip(action, -1.0, 1.0) * params.action_scale).reshape(n_links, m)
    v_act = jnp.clip(v_cmd, -c.v_saturation, c.v_saturation)
    force_per_mass = actuator_force(c, v_act) / c.modal_mass
    return v_cmd, v_act, force_per_mass, ~jnp.all(jnp.isfinite(action))


def _voltages_batched(plant: EpisodePlant, actions: Array, params: EnvParams) -> tuple:
    """`_voltages` of N environments, batch axis last: actions (L, m, N), `plant` one for
    all or per environment (leaves (..., N)); the same arithmetic in the same order,
    written elementwise over N (a vmap of `_voltages` computes it batch-first and
    transposes, several kernels of their own before the loop)."""
    c = params.constants
    x = actions.astype(c.omega.dtype)
    v_cmd = jnp.clip(x, -1.0, 1.0) * params.action_scale
    v_act = jnp.clip(v_cmd, -c.v_saturation, c.v_saturation)
    lam = plant.actuator_constant  # (L,) or (L, N)
    lam = lam[:, None] if lam.ndim == 1 else lam
    patches = c.actuator_matrix.shape[1]
    force = sum(c.actuator_matrix[:, j, :, None] * v_act[:, j, None, :] for j in range(patches))
    force_per_mass = lam[:, None, :] * force / c.modal_mass[..., None]
    return v_cmd, v_act, force_per_mass, ~jnp.all(jnp.isfinite(x), axis=(0, 1))


def _forcing(
    state: EnvState, params: EnvParams, rows: Array, substep: Array | None
) -> tuple[Array, Array, Array]:
    """The rigid forcing part of `_Held` (dq, dv, beta_d_sq), of plant step `substep` or
    (None) of all k."""
    c = state.plant.constants(params.constants)
    row = params.pool.fields(rows)
    if substep is not None:
        row = {name: x[substep] for name, x in row.items() if name not in _NOT_PER_SUBSTEP}
    if params.pool.drive_ready:
        dq, dv = row["dq"], row["dv"]
    else:
        # Generalised rigid-motion force per unit modal mass at each node (k, K, L, r),
        # and its effect over each plant step: flexjax.drive.rigid_drive's quadrature,
        # with the sum over the K nodes written out (elementwise: one fused kernel).
        force = -(row["slider"][..., None] * c.g0 + row["beta_dd"][..., None] * c.g1) / c.modal_mass
        node = (slice(None),) if substep is None else ()
        dq = sum(force[(*node, i)] * state.plant.drive_q[i] for i in range(N_NODES))
        dv = sum(force[(*node, i)] * state.plant.drive_v[i] for i in range(N_NODES))
    return dq, dv, row["beta_d_sq"]


def _plant_step(
    coefficients: StepCoefficients, dt: float, s: PlantState, f: Array, x: tuple
) -> PlantState:
    dq, dv, beta_d_sq = x
    return plant_step(coefficients, s, f, dq, dv, beta_d_sq, dt)


def _plant_cost(
    params: EnvParams, c: ModelConstants, held: _Held, s: PlantState, since: Array, t: Array
) -> tuple[Array, Array]:
    """The objective's cost of one plant step from state `s` (a sample of period dt), and
    its ∫ Σ (ω² q² + q̇²) dt."""
    measurement = Measurement(
        t=t,
        v_sensor=sensor_voltages(c, s.q),
        v_sensor_rate=sensor_voltages(c, s.q_dot),
        q=s.q,
        q_dot=s.q_dot,
    )
    sample = Sample(s, measurement, held.v_cmd, held.v_act, None, since)
    cost = sample_cost(params.weights, c.replace(substeps=1), sample)
    return cost, c.dt * jnp.sum(modal_energy(c, s))


def _finish(
    key: Array,
    state: EnvState,
    params: EnvParams,
    rows: Array,
    v_act: Array,
    action_nonfinite: Array,
    final: PlantState,
    total_cost: Array,
    vib_energy: Array,
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """Divergence, measurement and observation of one env step, from the voltages it
    applied (L, m), the state at its end (L, r) and its cost and vibration energy."""
    plant = state.plant
    c = plant.constants(params.constants)
    dtype = c.omega.dtype
    row = params.pool.fields(rows)
    period = params.period

    w_max, divergence = _divergence(c, final)
    terminated = divergence > 0

    next_step = state.step + 1
    v_new = _measure(params, c, final.q, key)
    sensors = jnp.concatenate([v_new[None], state.sensors[:-1]])
    next_since = row["next_since_stop"][0]
    obs = observation(params, sensors, next_step, next_since, row["next_rho_dd"])
    truncated = (next_step >= params.max_steps) & ~terminated
    reward = -jnp.where(jnp.isfinite(total_cost), total_cost, _cost_cap(params))

    info = {
        "t": next_step.astype(dtype) * period,
        "since_stop": next_since,
        "cost": total_cost,
        "vib_energy": vib_energy,
        "w_patch_max": w_max,
        "divergence": divergence,
        "action_nonfinite": action_nonfinite,
        "w_probe": _probe(c, final.q),
        "v_act": v_act.reshape(-1),
    }
    new_state = EnvState(
        plant_state=final,
        sensors=sensors,
        step=next_step,
        scenario=state.scenario,
        plant=plant,
        key=state.key,
    )
    return obs, new_state, reward, terminated, truncated, info


def _divergence(c: ModelConstants, final: PlantState) -> tuple[Array, Array]:
    """Divergence (MODEL.md §7) at a sample, on the env's control grid: the largest patch
    deflection |w| (m; inf where non-finite) and the code of `DIVERGENCE_CODES` (int32)."""
    w_new = patch_deflection(c, final.q)  # (L, m)
    finite = jnp.all(jnp.isfinite(final.q)) & jnp.all(jnp.isfinite(final.q_dot))
    w_max = jnp.max(jnp.abs(jnp.where(jnp.isfinite(w_new), w_new, jnp.inf)))
    too_far = w_max > DIVERGENCE_DEFLECTION_M
    return w_max, jnp.where(~finite, 1, jnp.where(too_far, 2, 0)).astype(jnp.int32)


def _probe(c: ModelConstants, q: Array) -> Array:
    """Deflection at 3L/4 of each link (L,), m."""
    return jnp.sum(c.probe_shapes * q, axis=-1)


def _cost_cap(params: EnvParams) -> float:
    """The cost that stands for a non-finite one (possible only on a diverging step): every
    patch at the 5 mm divergence deflection over the step, at the largest phase weight."""
    w = params.weights
    phase_max = max(w.motion, w.residual * (1 + w.settling * params.rest_s / w.settling_time_s))
    return phase_max * (DIVERGENCE_DEFLECTION_M / w.deflection_ref_m) ** 2 * params.period


def step(
    key: Array, state: EnvState, action: Array, params: EnvParams
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """One env step: hold the voltages `action` (n_act,) × action_scale over the k plant
    steps of the control period, then measure.

    `action` is clipped to [−1, 1] (the Gymnasium classes raise on non-finite entries; here
    they propagate into the state, which then terminates, and `info["action_nonfinite"]`
    is set). `key` draws the sensor noise of the new sample.

    Returns (obs, state, reward, terminated, truncated, info), with
    reward = −Σ sample_cost over the k plant steps (each on the plant grid, period dt;
    a non-finite cost, possible only on a diverging step, reads as the cost of every
    patch at the 5 mm divergence deflection over the step), terminated on divergence
    (MODEL.md §7 on the env's control grid: a non-finite state, or a patch deflection
    above 5 mm, at the new sample), truncated at the end of the scenario (or at
    `params.max_steps`). `info` holds,
    for the new sample (INFO_KEYS): t (s), since_stop (s, < 0 while moving), cost
    (= −reward before the non-finite guard), vib_energy (∫ Σ (ω² q² + q̇²) dt over the
    step), w_patch_max (max |w| at the patch centres, m), divergence (0 none,
    1 non-finite, 2 deflection; see DIVERGENCE_CODES), action_nonfinite, w_probe (L,)
    deflection at 3L/4 (m), v_act (n_act,) the voltages applied over the step (V).
    """
    return step_rows(key, state, action, params, _row(params, state.scenario, state.step))


def step_rows(
    key: Array, state: EnvState, action: Array, params: EnvParams, rows: Array
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """`step` with the pool row of the step given, (W,)."""
    held, final, cost, energy = integrate(state, action, params, rows)
    return _finish(key, state, params, rows, held.v_act, held.action_nonfinite, final, cost, energy)


def integrate(
    state: EnvState, action: Array, params: EnvParams, rows: Array
) -> tuple[_Held, PlantState, Array, Array]:
    """The plant steps of one env step: (what it holds, final state, Σ cost, ∫ energy),
    the cost accumulated inside the loop over the plant steps."""
    held = _prepare(state, action, params, rows)
    c = state.plant.constants(params.constants)
    coefficients, dt = state.plant.coefficients, c.dt
    row = params.pool.fields(rows)
    t0 = state.step.astype(c.omega.dtype) * params.period

    shape = state.plant_state.q.shape
    n = math.prod(shape)

    # The loop carries one flat vector [q, q̇, Σ cost, ∫ energy], so that XLA can emit
    # the whole body as a single fused kernel.
    def one(carry: Array, x: tuple) -> tuple[Array, None]:
        s = PlantState(q=carry[:n].reshape(shape), q_dot=carry[n : 2 * n].reshape(shape))
        dq, dv, beta_d_sq, since, j = x
        cost_j, energy_j = _plant_cost(params, c, held, s, since, t0 + j * dt)
        new = _plant_step(coefficients, dt, s, held.force_per_mass, (dq, dv, beta_d_sq))
        sums = carry[2 * n :] + jnp.stack([cost_j, energy_j])
        return jnp.concatenate([new.q.ravel(), new.q_dot.ravel(), sums]), None

    dtype = c.omega.dtype
    start = state.plant_state
    carry = jnp.concatenate([start.q.ravel(), start.q_dot.ravel(), jnp.zeros(2, dtype)])
    index = jnp.arange(c.substeps, dtype=dtype)
    xs = (held.dq, held.dv, held.beta_d_sq, row["since_stop"], index)
    carry, _ = jax.lax.scan(one, carry, xs)
    final = PlantState(q=carry[:n].reshape(shape), q_dot=carry[n : 2 * n].reshape(shape))
    return held, final, carry[2 * n], carry[2 * n + 1]


def step_batch(
    keys: Array, states: EnvState, actions: Array, params: EnvParams, rows: Array
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """`step_rows` of N environments, batch axis last: keys (2, N), states with leaves
    (..., N), actions (n_act, N), rows (W, N), or (W,) when every environment is at the
    same row of the same scenario; outputs batch-last too. `states.plant` may also be one
    plant for all (leaves without the batch axis, e.g. when the plant is not randomised):
    the loop then reads its coefficients once instead of N copies.

    The plant steps run as one loop over all environments, so every elementwise
    operation runs over N contiguous values (flexjax.rollout's layout), with each plant
    step's cost accumulated in the loop (as `integrate` does: no stacked states to write
    and read back).
    """
    return step_batch_loaded(lambda: (keys, states, params, rows), actions)


def step_batch_loaded(
    load: Callable[[], tuple[Array, EnvState, EnvParams, Array]], actions: Array
) -> tuple[Array, EnvState, Array, Array, Array, dict[str, Array]]:
    """`step_batch` of the (keys, states, params, rows) that `load()` returns.

    `load` is called inside the loop over the plant steps and again for the step's end,
    so that a caller holding packed arrays can unpack them there: plain slices of the
    packed arrays then fuse into the kernels that read them instead of being
    materialised as kernels of their own before the loop (on XLA:CPU a computation of
    more than 8 kernels runs as a dependency graph over the thread pool, tens of µs of
    hand-offs per step; see `envs.flex_ppm.Program._step_fn`). Each plant step reads its
    row's forcing at its own index. Loop-invariant arithmetic on the fields (the held
    voltages, derived constants) XLA still hoists out of the loop, each a kernel.
    """
    last = -1
    keys, states, params, rows = load()
    shared = rows.ndim == 1  # every environment at the same row (lockstep)
    row_axis = None if shared else last
    n_envs = actions.shape[-1]
    dtype = states.plant_state.q.dtype
    per_env = states.plant.omega.ndim == states.plant_state.q.ndim  # else one plant for all
    plant_axis = last if per_env else None
    # Actions as (L, m, N): `_voltages`' reshape to (L, m) is then no operation (under vmap
    # a reshape moves the batch axis first, and the contraction back: transposes).
    n_links, m = params.constants.sensor_matrix.shape[:2]
    actions = actions.reshape(n_links, m, n_envs)

    def batched(fn, *axes):
        """vmap of fn(state, ...) over (rest of the state, plant, *args)."""
        return jax.vmap(
            lambda r, pl, *args: fn(r.replace(plant=pl), *args),
            in_axes=(last, plant_axis, *axes),
            out_axes=last,
        )

    def voltages(states, params):
        return _voltages_batched(states.plant, actions, params)

    def cost_of(state, v_cmd, v_act, s, since, j, params):
        """One environment's cost and ∫ energy of plant step j from state s."""
        c = state.plant.constants(params.constants)
        held = _Held(v_cmd, v_act, None, None, None, None, None)
        t = state.step.astype(dtype) * params.period + j.astype(dtype) * c.dt
        return _plant_cost(params, c, held, s, since, t)

    # plant_step is elementwise but for β̇²[:, None]: on batch-last arrays, (L, r, N) and
    # β̇² (L, N), it broadcasts as it should, so it runs unvmapped (vmap would move the
    # batch axis first and transpose around every operation). (A single carry array
    # [q, q̇, sums] measured slower here than this tuple.)
    def one(j: Array, carry: tuple) -> tuple:
        s, sums = carry
        _, states, params, rows = load()
        plant, rest = states.plant, states.replace(plant=None)
        v_cmd, v_act, force_per_mass, _ = voltages(states, params)
        if shared and params.pool.drive_ready:
            # One row's forcing serves every environment: (L, r, 1) broadcasts against
            # the states (L, r, N) instead of being copied N times.
            dq, dv, beta_d_sq = (x[..., None] for x in _forcing(states, params, rows, j))
        else:
            dq, dv, beta_d_sq = batched(_forcing, None, row_axis, None)(
                rest, plant, params, rows, j
            )
        fields = params.pool.fields if shared else jax.vmap(params.pool.fields, last, last)
        since = fields(rows)["since_stop"][j]  # () or (N,)
        costs = batched(cost_of, last, last, last, None if shared else last, None, None)
        cost, energy = costs(rest, plant, v_cmd, v_act, s, since, j, params)
        coefficients = plant.coefficients
        if not per_env:
            coefficients = jax.tree.map(lambda x: x[..., None], coefficients)  # (L, r, 1)
        new = _plant_step(coefficients, params.constants.dt, s, force_per_mass, (dq, dv, beta_d_sq))
        return new, sums + jnp.stack([cost, energy])

    start = (states.plant_state, jnp.zeros((2, n_envs), dtype))
    final, sums = jax.lax.fori_loop(0, params.constants.substeps, one, start)

    def finish(state, key, rows, v_act, nonfinite, final, sums, params):
        out = _finish(key, state, params, rows, v_act, nonfinite, final, sums[0], sums[1])
        return *out[:1], out[1].replace(plant=None), *out[2:]

    keys, states, params, rows = load()
    _, v_act, _, nonfinite = voltages(states, params)
    axes = (last, row_axis, last, last, last, last, None)
    rest, plant = states.replace(plant=None), states.plant
    out = batched(finish, *axes)(rest, plant, keys, rows, v_act, nonfinite, final, sums, params)
    return out[0], out[1].replace(plant=plant), *out[2:]


# ---------------------------------------------------------------------------------------
# configuration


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
      are not simulated: links are decoupled under KED). (0, 1, 2) for FlexPPM-v0,
      (0,) for FlexPPMLink1-v0.
    - `scenario`: "paper-circle", "point-to-point", "random-smooth", a trajectory
      (`flexjax.PaperCircle`, `PointToPoint`, `RandomSmooth`) or a sequence of
      trajectories of one timing (the pool).
    - `scenario_options`: keyword arguments of the family (`PaperCircle(**o)`,
      `PointToPoint(**o)`, `RandomSmooth.sample(key, **o)`).
    - `scenario_pool`, `scenario_seed`: random-smooth episodes draw from a pool of
      `scenario_pool` trajectories picked by `scenario_seed` (use another seed for
      held-out evaluation); each reset picks one at random.
    - `control_period`: env step in s, a whole multiple of `dt` (default 1 ms, see
      `envs.flex_ppm`); `dt`: plant step (default 0.1 ms, MODEL.md §9).
    - `r_sim`: simulated modes per link; `saturation`: amplifier limit (V);
      `action_scale`: volts per unit action (≤ saturation); `sensor_noise`: σ (V).
    - `randomize`: relative spreads of the plant per episode, keys of `RANDOMIZABLE`
      (e.g. {"frequency": 0.05, "damping": 0.3}); see `randomize_constants`.
    - `reward_weights`: `flexjax.objective.ObjectiveWeights` (or a dict of its fields).
    - `history`: sensor samples in the observation (current and history − 1 past).
    """

    links: tuple[int, ...] = (0, 1, 2)
    scenario: Any = "paper-circle"
    scenario_options: Mapping[str, Any] | None = None
    scenario_pool: int = 16
    scenario_seed: int = 0
    control_period: float = 1e-3
    dt: float = 1e-4
    r_sim: int = 5
    saturation: float = 150.0
    action_scale: float = 20.0
    sensor_noise: float = 0.0
    randomize: Mapping[str, float] | None = None
    reward_weights: Any = None
    history: int = 3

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
        if not isinstance(self.scenario_seed, (int, np.integer)):
            raise ValueError(f"scenario_seed must be an integer, got {self.scenario_seed!r}")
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
        return PlantParams(
            modal=ModalParams(r_sim=self.r_sim, r_ctrl=min(3, self.r_sim)),
            dt=self.dt,
            control_period=self.control_period,
            v_saturation=self.saturation,
        )

    def spread(self) -> np.ndarray:
        spreads = dict(self.randomize or {})
        return np.asarray([float(spreads.get(name, 0.0)) for name in RANDOMIZABLE])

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
                keys = jax.random.split(
                    jax.random.PRNGKey(int(self.scenario_seed)), self.scenario_pool
                )
                return [RandomSmooth.sample(k, dtype=dtype, **options) for k in keys]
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

    def episode_steps(self) -> int:
        """Env steps of one episode (N_c of the pool's timing)."""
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
        randomized = bool(np.any(spread > 0))
        rows, first, rest_s = _pool_rows(
            trajectories, plant, full, self.links, dtype, drive_ready=not randomized
        )
        n_steps = rows.shape[1]
        pool = ScenarioPool(
            rows=rows,
            first=first,
            substeps=plant.substeps,
            n_links=len(self.links),
            n_modes=full.r_sim,
            drive_ready=not randomized,
        )
        params = EnvParams(
            constants=constants,
            pool=pool,
            action_scale=jnp.asarray(self.action_scale, dtype),
            noise_sigma=jnp.asarray(self.sensor_noise, dtype),
            spread=jnp.asarray(spread, dtype),
            weights=self.reward_weights,
            n_steps=n_steps,
            max_steps=n_steps,
            history=self.history,
            rest_s=rest_s,
            noisy=self.sensor_noise > 0,
            randomized=randomized,
        )
        return params, trajectories


def _pool_rows(trajectories, plant: PlantParams, full: ModelConstants, links, dtype, drive_ready):
    """Sample each trajectory (raising on unreachable poses) and pack the pool's rows."""
    k = plant.substeps
    index = np.asarray(links)
    rows, firsts, timing = [], [], None
    for trajectory in trajectories:
        this = (float(trajectory.duration), float(trajectory.motion_time))
        if timing is None:
            timing = this
        elif not np.allclose(this, timing, rtol=0, atol=1e-12):
            raise ValueError(
                "the trajectories of a pool must share duration and motion time, got "
                f"{timing} and {this} (s)"
            )
        scenario = sample_motion(trajectory, plant.geometry, plant.dt, k, dtype=dtype)
        n_c = scenario.since_stop.shape[0] // k

        def per_step(x: Array, n_c: int = n_c) -> np.ndarray:  # (N, ..., 3) → (N_c, k·…·L)
            return np.asarray(x)[..., index].reshape(n_c, -1)

        if drive_ready:
            drive = rigid_drive(scenario, full)
            forcing = [
                np.asarray(drive.dq)[:, index].reshape(n_c, -1),
                np.asarray(drive.dv)[:, index].reshape(n_c, -1),
            ]
        else:
            nodes = scenario.nodes
            slider = nodes.rho_dd * jnp.sin(full.guide_angle - nodes.beta)  # (N, K, 3)
            forcing = [per_step(slider), per_step(nodes.beta_dd)]
        since = np.asarray(scenario.since_stop).reshape(n_c, k)
        t_samples = np.asarray(scenario.t_samples)
        since_samples = t_samples - float(trajectory.motion_time)  # (N_c + 1,)
        rho_dd = np.asarray(scenario.samples.rho_dd)  # (N_c + 1, 3)
        parts = [
            *forcing,
            per_step(scenario.mid.beta_d**2),
            since,
            rho_dd[1:],
            since_samples[1:, None],
        ]
        rows.append(np.concatenate(parts, axis=-1))
        firsts.append(np.concatenate([rho_dd[0], since_samples[:1]]))
    rest_s = timing[0] - timing[1]
    return jnp.asarray(np.stack(rows), dtype), jnp.asarray(np.stack(firsts), dtype), rest_s
