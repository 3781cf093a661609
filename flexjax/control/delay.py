"""A delay of whole control samples in front of any controller (MODEL.md §6 options)."""

from __future__ import annotations

import functools
import operator
from typing import Any

import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.loop import Controller, Measurement

__all__ = ["DelayState", "delayed", "delayed_init"]


@pytree_dataclass
class DelayState:
    inner: Any
    queue: Array  # (n_delay, 3, m) voltages still to be applied, oldest first


def delayed_init(inner_state: Any, n_delay: int, n_patches: int, dtype=None) -> DelayState:
    """Initial state of `delayed(controller, n_delay)`: zero volts during the first samples."""
    try:
        n_delay = operator.index(n_delay)
    except TypeError:
        raise ValueError(f"n_delay must be an integer ≥ 1 sample, got {n_delay!r}") from None
    if n_delay < 1:
        raise ValueError(f"n_delay must be an integer ≥ 1 sample, got {n_delay!r}")
    return DelayState(inner=inner_state, queue=jnp.zeros((n_delay, 3, n_patches), dtype=dtype))


@functools.cache
def delayed(controller: Controller) -> Controller:
    """`controller` whose voltages reach the actuators len(queue) samples later."""

    def step(params: Any, state: DelayState, measurement: Measurement) -> tuple[Array, DelayState]:
        volts, inner = controller(params, state.inner, measurement)
        queue = jnp.concatenate([state.queue[1:], volts[None].astype(state.queue.dtype)], axis=0)
        return state.queue[0], DelayState(inner=inner, queue=queue)

    return step
