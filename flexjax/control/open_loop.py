"""Controllers that ignore the measurement: no control, and a constant voltage."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from flexjax.loop import Measurement

__all__ = ["no_control", "constant_voltage"]


def no_control(params: None, state: None, measurement: Measurement) -> tuple[Array, None]:
    """Zero volts on every actuator."""
    return jnp.zeros_like(measurement.v_sensor), state


def constant_voltage(params: Array, state: None, measurement: Measurement) -> tuple[Array, None]:
    """The voltages `params` (3, m), whatever is measured."""
    return jnp.broadcast_to(params, measurement.v_sensor.shape).astype(
        measurement.v_sensor.dtype
    ), state
