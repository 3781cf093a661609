"""Direct velocity feedback per collocated pair: V_a,k = −g V̇_s,k (MODEL.md §6).

With λ_a and λ_s both negative, g > 0 adds damping. The sensor rate is the exact V̇_s
("ideal", privileged) or a filtered backward difference of V_s ("estimated").
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.estimation import RateEstimator, estimate_rate, lowpass_coefficient
from flexjax.control.modal import DEFAULT_CUTOFF_HZ
from flexjax.loop import Measurement

__all__ = ["VelocityFeedback", "velocity_feedback"]


@pytree_dataclass
class VelocityFeedback:
    gain: Array  # (3, m) V per (V/s), ≥ 0
    lowpass: Array | None = None
    period: float = static_field(default=1e-4)
    velocity: Literal["ideal", "estimated"] = static_field(default="ideal")

    @classmethod
    def build(
        cls,
        constants: ModelConstants,
        gain: float | Array,
        velocity: Literal["ideal", "estimated"] = "ideal",
        cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    ) -> VelocityFeedback:
        gain = jnp.broadcast_to(jnp.asarray(gain, constants.omega.dtype), (3, constants.n_patches))
        if not isinstance(gain, jax.core.Tracer):
            if not bool(jnp.all(jnp.isfinite(gain))) or bool(jnp.any(gain < 0)):
                raise ValueError(f"velocity feedback gain must be finite and ≥ 0, got {gain!r}")
        if velocity not in ("ideal", "estimated"):
            raise ValueError(f"velocity must be 'ideal' or 'estimated', got {velocity!r}")
        period = constants.dt * constants.substeps
        lowpass = None
        if velocity == "estimated":
            lowpass = jnp.asarray(lowpass_coefficient(cutoff_hz, period), constants.omega.dtype)
        return cls(gain=gain, lowpass=lowpass, period=period, velocity=velocity)

    def init_state(self) -> RateEstimator | None:
        return (
            None
            if self.velocity == "ideal"
            else RateEstimator.zeros(self.gain.shape, self.gain.dtype)
        )


def velocity_feedback(
    params: VelocityFeedback, state: RateEstimator | None, measurement: Measurement
) -> tuple[Array, RateEstimator | None]:
    if params.velocity == "ideal":
        rate = measurement.v_sensor_rate
    else:
        rate, state = estimate_rate(measurement.v_sensor, state, params.period, params.lowpass)
    return -params.gain * rate, state
