"""The controller protocol shared by the rollout and every controller.

A controller is a pure function

    controller(params, state, measurement) -> (voltages, state)

called once per control sample, with `voltages` (3, m) commanded to the actuator
patches and held until the next sample (the plant clips them to ±v_saturation). `params`
and `state` are any pytrees. A controller sees one rollout; the batched rollout vmaps it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from jax import Array

from flexjax._pytree import pytree_dataclass

__all__ = ["Measurement", "Controller"]


@pytree_dataclass
class Measurement:
    """What a controller may read at a sample.

    `v_sensor` is what a real controller measures. `v_sensor_rate` (the exact V̇_s) and
    `q`, `q_dot` (the true modal state) are privileged: a controller that reads them must
    say so (MODEL.md §7).
    """

    t: Array  # () time of the sample, s
    v_sensor: Array  # (3, m) sensor voltages, V
    v_sensor_rate: Array  # (3, m) exact dV_s/dt, V/s (privileged)
    q: Array  # (3, r) modal coordinates (privileged)
    q_dot: Array  # (3, r) modal velocities (privileged)


Controller = Callable[[Any, Any, Measurement], tuple[Array, Any]]
