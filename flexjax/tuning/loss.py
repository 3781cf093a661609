"""The tuning loss: the objective of `flexjax.objective`, summed over each member's
rollout on the plant grid (the same sum as an environment episode's return, negated),
averaged over a `RobustBatch`. Jit it and differentiate it with `jax.value_and_grad`;
`checkpoint_every` bounds the memory of reverse mode, and with `mesh=` the members are
split over its batch axis, value and gradient alike (`docs/sharding.md`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.rollout import record_cost, rollout_batch
from flexjax.tuning.batch import RobustBatch
from flexjax.tuning.parametrisations import Parametrisation

__all__ = ["batch_loss", "make_loss", "rollout_losses"]


def rollout_losses(
    gains: ModalGains,
    batch: RobustBatch,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """The loss of each member, (B,): Σ over the samples of the period costs under modal
    feedback with `gains` (shared by all members). With a `mesh` the members are split
    over its `mesh_axis` (B a multiple of its size) and the gains replicated."""
    result = rollout_batch(
        batch.constants,
        batch.drive,
        modal_feedback,
        gains,
        gains.init_state(),
        batch.initial_state,
        record_cost,
        in_axes=batch.in_axes,
        weights=weights,
        unroll=unroll,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
        mesh_axis=mesh_axis,
    )
    return jnp.sum(result.recorded, axis=-1)


def batch_loss(
    params: Any,
    batch: RobustBatch,
    parametrisation: Parametrisation,
    base: ModalGains,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """Mean over the batch of `rollout_losses` with the gains of `params`. With a `mesh`
    the mean (and, under `jax.grad`, the sum of the members' gradients) is reduced across
    devices by XLA; with a one-device mesh it is the unsharded loss."""
    gains = parametrisation.gains(params, base)
    losses = rollout_losses(gains, batch, weights, checkpoint_every, unroll, mesh, mesh_axis)
    return jnp.mean(losses)


def make_loss(
    parametrisation: Parametrisation,
    base: ModalGains,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Callable[[Any, RobustBatch], Array]:
    """`batch_loss` as a function of (params, batch) only, ready for `jax.jit` and
    `jax.value_and_grad` (the batch is an argument, not a baked-in constant)."""

    def loss(params: Any, batch: RobustBatch) -> Array:
        return batch_loss(
            params, batch, parametrisation, base, weights, checkpoint_every, unroll, mesh, mesh_axis
        )

    return loss
