"""The closed loop: what a controller reads, the controller protocol, and the one kernel.

A controller is a pure function

    controller(params, state, measurement) -> (voltages, state)

called once per control sample, with `voltages` (3, m) commanded to the actuator
patches and held until the next sample. `params` and `state` are any pytrees; a
controller sees one rollout (batches vmap it).

`control_step` is the one closed-loop step, shared by `flexjax.rollout` (which scans it)
and `envs.functional.step` (which is it plus an observation and a reward). One control
period T_c = k dt:

1. measure at the sample t_n: V_s = λ_s g_s ⊙ A_s q, plus white noise σ ε_n;
2. the controller's command V_cmd from the measurement;
3. saturation V_a = clip(V_cmd, ±V_sat), held over the period (zero-order hold);
4. the k plant steps with the period's rigid forcing, the cost rate c of
   `flexjax.objective` at the start of each step summed as c·dt (the cost lives on the
   plant grid), and ∫ Σ (ω² q² + q̇²) dt likewise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights, cost_rate
from flexjax.plant import (
    Plant,
    PlantState,
    actuator_force,
    modal_energy,
    plant_step,
    sensor_voltages,
)

__all__ = [
    "Controller",
    "LoopState",
    "Measurement",
    "Sample",
    "SensorNoise",
    "control_step",
    "measure",
    "white_noise",
]


@pytree_dataclass
class Measurement:
    """What a controller may read at a sample.

    `v_sensor` is what a real controller measures (noise included). `v_sensor_rate` (the
    exact V̇_s) and `q`, `q_dot` (the true modal state) are privileged: a controller that
    reads them must say so (MODEL.md §7).
    """

    t: Array  # () time of the sample, s
    v_sensor: Array  # (3, m) sensor voltages, V
    v_sensor_rate: Array  # (3, m) exact dV_s/dt, V/s (privileged)
    q: Array  # (3, r) modal coordinates (privileged)
    q_dot: Array  # (3, r) modal velocities (privileged)


Controller = Callable[[Any, Any, Measurement], tuple[Array, Any]]


@pytree_dataclass
class SensorNoise:
    """White sensor noise of standard deviation `sigma` (V) on every sensor. Sample n
    draws ε_n ~ N(0, 1) from fold_in(`key`, n): the same key gives the same noise."""

    sigma: Array  # ()
    key: Array  # a PRNG key

    def draw(self, index: Array, shape: tuple[int, ...], dtype) -> Array:
        """σ ε_n of sample `index`, `shape`."""
        return self.sigma * white_noise(jax.random.fold_in(self.key, index), shape, dtype)


def white_noise(key: Array, shape: tuple[int, ...], dtype) -> Array:
    """ε ~ N(0, 1) of `shape` from `key`: every sensor-noise draw of the project."""
    return jax.random.normal(key, shape, dtype)


def measure(
    constants: ModelConstants, state: PlantState, t: Array, noise: Array | None = None
) -> Measurement:
    """The measurement of `state` at time `t` on the plant `constants`: sensor voltages
    plus `noise` (the sample's σ ε, (3, m); None: noise-free), and the privileged exact
    rate and modal state."""
    v_sensor = sensor_voltages(constants, state.q)
    if noise is not None:
        v_sensor = v_sensor + noise
    return Measurement(
        t=t,
        v_sensor=v_sensor,
        v_sensor_rate=sensor_voltages(constants, state.q_dot),
        q=state.q,
        q_dot=state.q_dot,
    )


@pytree_dataclass
class LoopState:
    """What the loop carries from one control sample to the next."""

    plant: PlantState  # (3, r) at the sample
    controller: Any  # the controller's state


@pytree_dataclass
class Sample:
    """What happens at one control sample: what a rollout's `record` may keep."""

    state: PlantState  # at the sample, before the period's plant steps
    measurement: Measurement
    v_cmd: Array  # (3, m) the controller's command
    v_act: Array  # (3, m) the command after saturation, held until the next sample
    controller_state: Any  # after the controller's update
    since_stop: Array  # () time since the motion ended, s (< 0 while the platform moves)
    cost: Array  # () Σ over the period's plant steps of c · dt (`flexjax.objective`)
    vib_energy: Array  # () ∫ Σ (ω² q² + q̇²) dt over the period (plant grid)


def control_step(
    plant: Plant,
    controller: Controller,
    controller_params: Any,
    state: LoopState,
    forcing: Drive | Callable[[Array], Drive],
    t: Array,
    noise: Array | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
) -> tuple[LoopState, Sample]:
    """One control period of the closed loop (the module docstring's steps 1–4).

    Args:
        plant: the plant (`Plant.of(constants)`).
        controller: a `Controller`, with its `controller_params` and, in `state`, its
            state.
        state: the plant and controller states at the sample (time `t`).
        forcing: the period's rigid forcing: a `Drive` of its k plant steps (leaves
            (k, ...)), or a function of the plant step j ∈ [0, k) that returns step j's
            `Drive` (leaves (...)), so that a caller reading a larger table (an env's
            pool) reads it inside the loop, where the read fuses into the step.
        noise: the sample's sensor noise σ ε, (3, m) (`SensorNoise.draw`; None:
            noise-free).
        weights: the objective whose cost is summed over the period.

    Returns the state at the next sample and the `Sample` of this one.
    """
    constants = plant.constants
    measurement = measure(constants, state.plant, t, noise)
    v_cmd, controller_state = controller(controller_params, state.controller, measurement)
    v_cmd = v_cmd.astype(constants.omega.dtype)
    v_act = jnp.clip(v_cmd, -constants.v_saturation, constants.v_saturation)
    force_per_mass = actuator_force(constants, v_act) / constants.modal_mass

    read = forcing if callable(forcing) else (lambda j: jax.tree.map(lambda x: x[j], forcing))

    def substep(s: PlantState, j: Array) -> tuple[PlantState, tuple[Array, Array]]:
        f = read(j)
        rate = cost_rate(weights, constants, s.q, s.q_dot, v_cmd, v_act, f.since_stop)
        energy = jnp.sum(modal_energy(constants, s))
        s = plant_step(plant.coefficients, s, force_per_mass, f.dq, f.dv, f.beta_d_sq, constants.dt)
        return s, (rate, energy)

    if constants.substeps == 1:
        next_plant, (rates, energies) = substep(state.plant, jnp.zeros((), jnp.int32))
    else:
        steps = jnp.arange(constants.substeps)
        next_plant, (rates, energies) = jax.lax.scan(substep, state.plant, steps)
    # The period's sums on the plant grid: the cost c(t_j) dt of each plant step j.
    cost = jnp.sum(rates) * constants.dt
    energy = jnp.sum(energies) * constants.dt
    sample = Sample(
        state=state.plant,
        measurement=measurement,
        v_cmd=v_cmd,
        v_act=v_act,
        controller_state=controller_state,
        since_stop=read(jnp.zeros((), jnp.int32)).since_stop,
        cost=cost,
        vib_energy=energy,
    )
    return LoopState(plant=next_plant, controller=controller_state), sample
