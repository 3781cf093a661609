"""The tuning loss: the objective of `flexjax.objective`, summed over each member's
rollout on the plant grid (the same sum as an environment episode's return, negated),
averaged over a `RobustBatch`. Jit it and differentiate it with `jax.value_and_grad`;
`checkpoint_every` bounds the memory of reverse mode, and with `mesh=` the members are
split over its batch axis, value and gradient alike (`docs/sharding.md`).

`controller_losses` is the one loss: any `flexjax.loop.Controller` with its parameters
shared by the members or batched per member (`controller_axes`: e.g. a FIR feedforward
whose taps are shared and whose plan features are each member's own, plus EMC gains, as
`train.tune_ff`), per-member sensor noise, and an effort weight that may be traced.
`rollout_losses`, `batch_loss` and `make_loss` are its modal-feedback case with gains
shared by every member (`flexjax.tuning.parametrisations`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.loop import Controller, Sample, SensorNoise
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights, effort_measure
from flexjax.rollout import record_cost, rollout_batch
from flexjax.tuning.batch import RobustBatch
from flexjax.tuning.parametrisations import Parametrisation

__all__ = ["batch_loss", "controller_losses", "make_loss", "rollout_losses"]


@functools.cache
def _record_split(voltage_ref_v: float) -> Callable[[Any, Sample], tuple[Array, Array]]:
    """A rollout record (hashable, one per V_ref): the period's cost and the effort term's
    rate per unit weight, `effort_measure` of the applied voltages (1/s, constant over the
    period)."""

    def record(constants: Any, sample: Sample) -> tuple[Array, Array]:
        return sample.cost, effort_measure(sample.v_act, voltage_ref_v)

    return record


def controller_losses(
    controller: Controller,
    controller_params: Any,
    controller_state: Any,
    batch: RobustBatch,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    *,
    controller_axes: Any = None,
    noise: SensorNoise | None = None,
    effort: Array | float | None = None,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """The loss of each member, (B,): Σ over the samples of the period costs of one
    rollout of `controller` on the member's plant, drive and initial state.

    Args:
        controller, controller_params, controller_state: the law, its parameters and its
            initial state (the state shared by the members).
        batch: the members.
        weights: the objective.
        controller_axes: `rollout_batch`'s in_axes of `controller_params` (a pytree
            prefix: 0 where a leaf carries a leading member axis B, None where shared);
            None: every parameter shared.
        noise: sensor noise with σ (B,) and keys (B, 2), one draw per member; None:
            noise-free.
        effort: None: the kernel sums `weights` as they are. Otherwise (a float or a
            traced scalar, so that one compilation serves every effort) the objective is
            `weights` with its effort weight replaced by `effort`: the kernel sums it
            with effort 0, and the effort term, whose applied voltage is held over each
            period, is added as effort · T_c · Σ_n `effort_measure`(V_a,n) — the
            kernel's own sum to round-off.
        checkpoint_every, unroll, mesh, mesh_axis: as `flexjax.rollout.rollout_batch`
            (with a `mesh` the members are split over `mesh_axis`, B a multiple of its
            size, and the shared inputs replicated).
    """
    in_axes = dict(batch.in_axes)
    if controller_axes is not None:
        in_axes["controller_params"] = controller_axes
    if noise is not None:
        in_axes["noise"] = 0
    if effort is None:
        record, kernel_weights = record_cost, weights
    else:
        record = _record_split(float(weights.voltage_ref_v))
        kernel_weights = dataclasses.replace(weights, effort=0.0)
    result = rollout_batch(
        batch.constants, batch.drive, controller, controller_params, controller_state,
        batch.initial_state, record, in_axes=in_axes, weights=kernel_weights, noise=noise,
        unroll=unroll, checkpoint_every=checkpoint_every, mesh=mesh, mesh_axis=mesh_axis,
    )  # fmt: skip
    if effort is None:
        return jnp.sum(result.recorded, axis=-1)
    cost, unit_effort = result.recorded  # (B, N_c) each
    period = batch.constants.dt * batch.constants.substeps
    return jnp.sum(cost, axis=-1) + effort * period * jnp.sum(unit_effort, axis=-1)


def rollout_losses(
    gains: ModalGains,
    batch: RobustBatch,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """The loss of each member, (B,): `controller_losses` of modal feedback with `gains`
    (shared by all members), noise-free. With a `mesh` the members are split over its
    `mesh_axis` (B a multiple of its size) and the gains replicated."""
    return controller_losses(
        modal_feedback, gains, gains.init_state(), batch, weights,
        checkpoint_every=checkpoint_every, unroll=unroll, mesh=mesh, mesh_axis=mesh_axis,
    )  # fmt: skip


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
