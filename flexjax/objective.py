"""The differentiable closed-loop cost, shared by gradient tuning and the RL reward.

Per control sample the cost rate (1/s, dimensionless otherwise) is

    c = vibration · (motion if moving else residual · (1 + settling · (t − t_stop) / τ_s))
      + effort · mean((V_a / V_ref)²)
      + saturation · mean(relu(|V_cmd| − V_sat)² / V_ref²)

with vibration = mean over patches of (w / w_ref)² ("deflection", the default) or
Σ_modes (ω² q² + q̇²) / E_ref ("energy"). The loss of a rollout is ∫ c dt ≈ Σ c T_c.

The settling term is a smooth stand-in for the settling time, which is piecewise
constant: residual vibration counts more the later it persists. The saturation penalty
acts on the command before the amplifier clips it, so its gradient survives where the
clipped voltage's gradient is zero. Default scales: w_ref = 0.01 mm (the RMS patch
deflection of the uncontrolled paper circle is about 0.012 mm, so its vibration term
integrates to about 1.8), V_ref = 10 V with effort weight 0.1 (effort matters once the
RMS voltage reaches several volts; paper EMC uses 0.26 V RMS), τ_s = 0.1 s.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from jax import Array

from flexjax.constants import ModelConstants
from flexjax.plant import modal_energy, patch_deflection
from flexjax.rollout import Sample

__all__ = ["ObjectiveWeights", "sample_cost", "CostRecord"]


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


def vibration_rate(weights: ObjectiveWeights, constants: ModelConstants, sample: Sample) -> Array:
    """The vibration measure of one sample (dimensionless)."""
    if weights.vibration == "deflection":
        w = patch_deflection(constants, sample.state.q)
        return jnp.mean((w / weights.deflection_ref_m) ** 2)
    return jnp.sum(modal_energy(constants, sample.state)) / weights.energy_ref


def sample_cost(weights: ObjectiveWeights, constants: ModelConstants, sample: Sample) -> Array:
    """Cost of one control sample: the cost rate times the control period."""
    since = sample.since_stop
    residual = since >= 0
    late = jnp.where(residual, since, 0.0) / weights.settling_time_s
    phase = jnp.where(residual, weights.residual * (1 + weights.settling * late), weights.motion)
    vibration = phase * vibration_rate(weights, constants, sample)
    volts = sample.v_act / weights.voltage_ref_v
    effort = weights.effort * jnp.mean(volts**2)
    excess = jax.nn.relu(jnp.abs(sample.v_cmd) - constants.v_saturation) / weights.voltage_ref_v
    saturation = weights.saturation * jnp.mean(excess**2)
    period = constants.dt * constants.substeps
    return (vibration + effort + saturation) * period


@dataclasses.dataclass(frozen=True)
class CostRecord:
    """A rollout `record` function that keeps the cost of every sample: sum the recorded
    (N_c,) array for the loss. Hashable, so it can be a static argument of `jit`."""

    weights: ObjectiveWeights = ObjectiveWeights()

    def __call__(self, constants: ModelConstants, sample: Sample) -> Array:
        return sample_cost(self.weights, constants, sample)
