"""The differentiable closed-loop cost, shared by gradient tuning and the RL reward.

The cost rate (1/s) at one instant is

    c = vibration · (motion if moving else residual · (1 + settling · (t − t_stop) / τ_s))
      + effort · mean((V_a / V_ref)²)
      + saturation · mean(relu(|V_cmd| − V_sat)² / V_ref²)

with vibration = mean over the three links' patch centres and tips of (w / w_ref)²
("deflection", the default; MODEL.md §7: what is minimised is what the tip metrics
report) or Σ_modes (ω² q² + q̇²) / E_ref ("energy"). The loss of a run is ∫ c dt, summed
on the plant grid: c at the start of every plant step times dt (`flexjax.loop`), by the
rollout and the environment alike. `loss_vib` is the loss with the effort and
saturation weights 0 (`ObjectiveWeights.vibration_only`).

The settling term is a smooth stand-in for the settling time, which is piecewise
constant: residual vibration counts more the later it persists. The saturation penalty
acts on the command before the amplifier clips it, so its gradient survives where the
clipped voltage's gradient is zero. Default scales: w_ref = 0.01 mm, V_ref = 10 V with
effort weight 0.1, τ_s = 0.1 s.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from jax import Array

from flexjax.constants import ModelConstants
from flexjax.plant import PlantState, modal_energy, patch_deflection, tip_deflection

__all__ = [
    "DEFAULT_WEIGHTS",
    "ObjectiveWeights",
    "cost_rate",
    "effort_measure",
    "phase_weight",
    "vibration_rate",
    "voltage_rate",
]


@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    """Weights and reference scales of the cost (hashable: usable as a static argument)."""

    motion: float = 1.0
    residual: float = 1.0
    settling: float = 1.0
    effort: float = 0.1
    saturation: float = 1.0
    vibration: Literal["deflection", "energy"] = "deflection"
    deflection_ref_m: float = 1e-5
    energy_ref: float = 1e-5
    voltage_ref_v: float = 10.0
    settling_time_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("motion", "residual", "settling", "effort", "saturation"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0 and value < float("inf")):
                raise ValueError(f"objective weight {name} must be finite and ≥ 0, got {value!r}")
        for name in ("deflection_ref_m", "energy_ref", "voltage_ref_v", "settling_time_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 < value < float("inf")):
                raise ValueError(f"objective scale {name} must be finite and > 0, got {value!r}")
        if self.vibration not in ("deflection", "energy"):
            raise ValueError(f"vibration must be 'deflection' or 'energy', got {self.vibration!r}")

    def vibration_only(self) -> ObjectiveWeights:
        """These weights with effort and saturation 0: the cost of `loss_vib`."""
        return dataclasses.replace(self, effort=0.0, saturation=0.0)


DEFAULT_WEIGHTS = ObjectiveWeights()


def vibration_rate(
    weights: ObjectiveWeights, constants: ModelConstants, q: Array, q_dot: Array
) -> Array:
    """The vibration measure (dimensionless) of modal coordinates q, q̇ (3, r)."""
    if weights.vibration == "energy":
        energy = modal_energy(constants, PlantState(q=q, q_dot=q_dot))
        return jnp.sum(energy) / weights.energy_ref
    patch = patch_deflection(constants, q)  # (3, m)
    tip = tip_deflection(constants, q)  # (3,)
    points = patch.size + tip.size
    total = jnp.sum(patch**2) + jnp.sum(tip**2)
    return total / (points * weights.deflection_ref_m**2)


def phase_weight(weights: ObjectiveWeights, since_stop: Array) -> Array:
    """The vibration term's weight at `since_stop` (s; < 0 while the platform moves)."""
    residual = since_stop >= 0
    late = jnp.where(residual, since_stop, 0.0) / weights.settling_time_s
    return jnp.where(residual, weights.residual * (1 + weights.settling * late), weights.motion)


def effort_measure(v_act: Array, voltage_ref_v: float) -> Array:
    """mean((V_a / V_ref)²) over the patches of `v_act` (3, m): the effort term of the
    cost rate per unit effort weight (1/s)."""
    return jnp.mean((v_act / voltage_ref_v) ** 2)


def voltage_rate(
    weights: ObjectiveWeights, v_saturation: Array, v_cmd: Array, v_act: Array
) -> Array:
    """The voltage terms of the cost rate (1/s): effort · mean((V_a / V_ref)²) +
    saturation · mean(relu(|V_cmd| − V_sat)² / V_ref²), over the patches of `v_cmd` and
    `v_act` (3, m), with the amplifier limit `v_saturation` (V, scalar).

    The one definition of these terms: `cost_rate` adds them to the vibration term, and
    the harness (`train.harness`) uses it to rebuild the full loss from the recorded
    voltages of a run whose kernel summed only the vibration part. The voltages are held
    over a control period, so over one period the terms sum to this rate times T_c.
    """
    effort = weights.effort * effort_measure(v_act, weights.voltage_ref_v)
    excess = jax.nn.relu(jnp.abs(v_cmd) - v_saturation) / weights.voltage_ref_v
    saturation = weights.saturation * jnp.mean(excess**2)
    return effort + saturation


def cost_rate(
    weights: ObjectiveWeights,
    constants: ModelConstants,
    q: Array,
    q_dot: Array,
    v_cmd: Array,
    v_act: Array,
    since_stop: Array,
) -> Array:
    """The cost rate c (1/s) of the module docstring.

    Args:
        q, q_dot: (3, r) modal coordinates and velocities.
        v_cmd: (3, m) commanded voltages (before the amplifier clips them).
        v_act: (3, m) applied voltages.
        since_stop: () time since the end of the motion, s (< 0 while moving).

    Returns a scalar; multiply by the time it holds for (the plant step dt).
    """
    vibration = phase_weight(weights, since_stop) * vibration_rate(weights, constants, q, q_dot)
    return vibration + voltage_rate(weights, constants.v_saturation, v_cmd, v_act)
