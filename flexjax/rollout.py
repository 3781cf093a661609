"""Closed-loop rollouts: `lax.scan` over `flexjax.loop.control_step`.

`rollout` runs one rollout. `rollout_batch` runs B of them: its `in_axes`, as `jax.vmap`'s
but keyed by input name, says which leaves carry a leading batch axis of size B; the
others are shared. Inside, the batch axis is moved last and the step is vmapped over it,
so that every elementwise loop runs over B contiguous values; the results keep the batch
axis first, so a batch can be sharded over devices along axis 0.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.loop import Controller, LoopState, Sample, SensorNoise, control_step
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import Plant, PlantState, patch_deflection, step_coefficients

__all__ = [
    "BATCHABLE",
    "Record",
    "RolloutResult",
    "TraceStep",
    "record_cost",
    "record_nothing",
    "record_trace",
    "rollout",
    "rollout_batch",
]

Record = Callable[[ModelConstants, Sample], Any]
BATCHABLE = (
    "constants",
    "drive",
    "controller_params",
    "controller_state",
    "initial_state",
    "noise",
)


@pytree_dataclass
class TraceStep:
    """What `record_trace` keeps at each control sample."""

    q: Array  # (3, r)
    q_dot: Array  # (3, r)
    v_sensor: Array  # (3, m)
    v_act: Array  # (3, m) held from this sample to the next (after saturation)
    w_patch: Array  # (3, m)


def record_trace(constants: ModelConstants, sample: Sample) -> TraceStep:
    """The trace file's arrays (MODEL.md §8) of one sample."""
    return TraceStep(
        q=sample.state.q,
        q_dot=sample.state.q_dot,
        v_sensor=sample.measurement.v_sensor,
        v_act=sample.v_act,
        w_patch=patch_deflection(constants, sample.state.q),
    )


def record_cost(constants: ModelConstants, sample: Sample) -> Array:
    """The period's cost (): sum the recorded (N_c,) array for the loss."""
    return sample.cost


def record_nothing(constants: ModelConstants, sample: Sample) -> None:
    return None


@pytree_dataclass
class RolloutResult:
    state: PlantState  # at the end of the run
    controller_state: Any
    recorded: Any  # `record`'s pytree with a leading axis of N_c samples


def _scan(body, carry, xs, n_samples: int, unroll: int, checkpoint_every: int | None):
    """lax.scan over the samples; with `checkpoint_every` = k, an outer scan over chunks of
    k samples whose inner scan is rematerialised in the backward pass (jax.checkpoint):
    reverse mode then stores one carry per chunk plus one chunk's residuals, instead of
    every sample's."""
    if checkpoint_every is None:
        return jax.lax.scan(body, carry, xs, unroll=unroll)
    k = int(checkpoint_every)
    if k < 1 or n_samples % k:
        raise ValueError(
            f"checkpoint_every={checkpoint_every!r} must be ≥ 1 and divide the {n_samples} samples"
        )
    chunks = jax.tree.map(lambda x: x.reshape(n_samples // k, k, *x.shape[1:]), xs)

    @jax.checkpoint
    def chunk(c, x):
        return jax.lax.scan(body, c, x, unroll=unroll)

    carry, recorded = jax.lax.scan(chunk, carry, chunks)
    return carry, jax.tree.map(lambda y: y.reshape(n_samples, *y.shape[2:]), recorded)


def _by_sample(drive: Drive, substeps: int) -> Drive:
    """(N, ...) → (N_c, substeps, ...)."""
    return jax.tree.map(lambda x: x.reshape(x.shape[0] // substeps, substeps, *x.shape[1:]), drive)


def _sample_grid(constants: ModelConstants, n_samples: int, dtype) -> tuple[Array, Array]:
    """Times (N_c,) and indices (N_c,) of the control samples."""
    index = jnp.arange(n_samples)
    return index.astype(dtype) * (constants.dt * constants.substeps), index


def _noise_draw(noise: SensorNoise | None, index: Array, constants: ModelConstants):
    if noise is None:
        return None
    shape = constants.sensor_matrix.shape[-3:-1]  # (3, m)
    return noise.draw(index, shape, constants.omega.dtype)


def rollout(
    constants: ModelConstants,
    drive: Drive,
    controller: Controller,
    controller_params: Any = None,
    controller_state: Any = None,
    initial_state: PlantState | None = None,
    record: Record = record_trace,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    noise: SensorNoise | None = None,
    unroll: int = 1,
    checkpoint_every: int | None = None,
) -> RolloutResult:
    """One closed-loop rollout over the whole `drive` (N plant steps, N_c = N / substeps
    control samples), from rest unless `initial_state` is given.

    `controller` and `record` must be hashable functions when jitted (pass them as static
    arguments); `weights` is the objective whose cost each `Sample` carries.
    `checkpoint_every` bounds the memory of reverse-mode differentiation (see `_scan`).
    Returns the final states and `record`'s pytree per sample, (N_c, ...).
    """
    state = PlantState.zeros(constants) if initial_state is None else initial_state
    plant = Plant.of(constants)
    xs = _by_sample(drive, constants.substeps)
    n_samples = drive.dq.shape[0] // constants.substeps
    times, index = _sample_grid(constants, n_samples, constants.omega.dtype)

    def body(carry, x):
        forcing, t, n = x
        draw = _noise_draw(noise, n, constants)
        carry, sample = control_step(
            plant, controller, controller_params, carry, forcing, t, draw, weights
        )
        return carry, record(constants, sample)

    carry, recorded = _scan(
        body, LoopState(state, controller_state), (xs, times, index), n_samples, unroll,
        checkpoint_every,
    )  # fmt: skip
    return RolloutResult(state=carry.plant, controller_state=carry.controller, recorded=recorded)


# ---------------------------------------------------------------------------------------
# batches


def _full_axes(prefix: Any, tree: Any) -> Any:
    """`prefix` (a pytree prefix of `tree` whose leaves are 0 or None, as vmap's in_axes)
    broadcast to one axis per leaf of `tree`."""

    def expand(axis, subtree):
        if not (axis is None or (type(axis) is int and axis == 0)):
            raise ValueError(f"in_axes entries must be 0 or None, got {axis!r}")
        return jax.tree.map(lambda _: axis, subtree)

    try:
        return jax.tree.map(expand, prefix, tree, is_leaf=lambda x: x is None or isinstance(x, int))
    except ValueError as error:
        raise ValueError(f"in_axes {prefix!r} is not a prefix of the input: {error}") from None


def _axes(named: Mapping[str, Any], in_axes: Mapping[str, Any]) -> dict[str, Any]:
    unknown = set(in_axes) - set(BATCHABLE)
    if unknown:
        raise ValueError(f"cannot batch {sorted(unknown)}; choose among {BATCHABLE}")
    return {name: _full_axes(in_axes.get(name), value) for name, value in named.items()}


def _batched_leaves(axes: Any, tree: Any) -> list[Any]:
    """The leaves of `tree` whose axis in `axes` (`_full_axes`) is 0."""
    out: list[Any] = []

    def visit(axis, x):
        if axis == 0 and x is not None:
            out.append(x)

    jax.tree.map(visit, axes, tree, is_leaf=lambda x: x is None)
    return out


def _batch_size(named: Mapping[str, Any], axes: Mapping[str, Any]) -> int:
    sizes: dict[int, str] = {}
    for name, value in named.items():
        for leaf in _batched_leaves(axes[name], value):
            if jnp.ndim(leaf) == 0:
                raise ValueError(f"{name} has a scalar leaf under in_axes 0")
            sizes.setdefault(jnp.shape(leaf)[0], name)
    if not sizes:
        raise ValueError("in_axes batches no array: give at least one input a batch axis")
    if len(sizes) != 1:
        raise ValueError(f"batched inputs disagree on the batch size: {sizes}")
    return next(iter(sizes))


def _map_batched(axes: Any, tree: Any, batched: Callable, shared: Callable) -> Any:
    """`batched(leaf)` on the leaves of `tree` whose axis is 0, `shared(leaf)` on the
    others."""

    def one(axis, x):
        if x is None:
            return None
        return batched(x) if axis == 0 else shared(x)

    return jax.tree.map(one, axes, tree, is_leaf=lambda x: x is None)


def _last_axes(axes: Any) -> Any:
    """vmap axes of the batch-last layout: −1 where batched."""
    return jax.tree.map(lambda a: -1 if a == 0 else None, axes, is_leaf=lambda x: x is None)


def _to_last(tree: Any) -> Any:
    return jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), tree)


def _to_first(tree: Any) -> Any:
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), tree)


def _member_carry(named: Mapping[str, Any], axes: Mapping[str, Any], size: int) -> LoopState:
    """The initial loop state with a leading axis of `size` on every leaf: each member's
    plant at rest when `initial_state` is None, shared leaves broadcast. (Under
    `shard_map` the scan carry must vary along the mesh axis from the start, so the
    sharded path builds it before splitting.)"""
    constants, initial_state = named["constants"], named["initial_state"]

    def broadcast(x):
        return jnp.broadcast_to(x, (size, *jnp.shape(x)))

    keep = lambda x: x  # noqa: E731
    if initial_state is None:
        omega = constants.omega
        shape = omega.shape[1:] if axes["constants"].omega == 0 else omega.shape
        zeros = jnp.zeros((size, *shape), omega.dtype)
        state0 = PlantState(q=zeros, q_dot=zeros)
    else:
        state0 = _map_batched(axes["initial_state"], initial_state, keep, broadcast)
    cstate0 = _map_batched(axes["controller_state"], named["controller_state"], keep, broadcast)
    return LoopState(state0, cstate0)


def rollout_batch(
    constants: ModelConstants,
    drive: Drive,
    controller: Controller,
    controller_params: Any = None,
    controller_state: Any = None,
    initial_state: PlantState | None = None,
    record: Record = record_trace,
    in_axes: Mapping[str, Any] | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    noise: SensorNoise | None = None,
    unroll: int = 1,
    checkpoint_every: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> RolloutResult:
    """B rollouts in one scan.

    Args:
        in_axes: per input name (one of `BATCHABLE`), a pytree prefix of that input
            with 0 (the leaves carry a leading batch axis of size B) or None (shared),
            as `jax.vmap`'s in_axes; inputs not named are shared. Default
            {"initial_state": 0}. Batching only the leaves that differ keeps the
            others shared inside the scan: plant draws that differ in ω, ζ and the
            patch gains (`flexjax.randomize.draw_axes`) run as shared-matrix products.
        mesh: split the batch over `mesh_axis` (`jax.shard_map`: each device runs its
            share, shared inputs are replicated); B must be a multiple of the axis
            size. Results are then sharded along axis 0. A one-device mesh is the
            unsharded computation.

    The other arguments are `rollout`'s. Returns results with a leading axis of B
    (`recorded`: (B, N_c, ...)).
    """
    in_axes = {"initial_state": 0} if in_axes is None else dict(in_axes)
    named = dict(
        constants=constants,
        drive=drive,
        controller_params=controller_params,
        controller_state=controller_state,
        initial_state=initial_state,
        noise=noise,
    )
    if initial_state is None and in_axes.get("initial_state") == 0:
        if set(in_axes) == {"initial_state"}:
            raise ValueError("initial_state is batched (in_axes) but is None")
        del in_axes["initial_state"]
    axes = _axes(named, in_axes)
    size = _batch_size(named, axes)
    if mesh is not None:
        return _sharded(mesh, mesh_axis, named, axes, size, controller, record, weights,
                        unroll, checkpoint_every)  # fmt: skip
    carry0 = _member_carry(named, axes, size)

    c_axes = axes["constants"]
    dynamics_batched = c_axes.omega == 0 or c_axes.zeta == 0
    coefficients = (
        jax.vmap(step_coefficients, in_axes=(c_axes,), out_axes=-1)(constants)
        if dynamics_batched
        else step_coefficients(constants)
    )
    substeps = constants.substeps
    drive_batched = bool(_batched_leaves(axes["drive"], drive))
    if drive_batched:  # (B, N, ...) → (N, ..., B) → (N_c, substeps, ..., B)
        xs = _by_sample(_to_last(drive), substeps)
        n_steps = jax.tree.leaves(drive)[0].shape[1]
    else:
        xs = _by_sample(drive, substeps)
        n_steps = jax.tree.leaves(drive)[0].shape[0]
    n_samples = n_steps // substeps
    times, index = _sample_grid(constants, n_samples, coefficients.a11.dtype)

    def member(c, coeffs, params, noise_, carry, forcing, t, n):
        plant = Plant(constants=c, coefficients=coeffs)
        draw = _noise_draw(noise_, n, c)
        carry, sample = control_step(plant, controller, params, carry, forcing, t, draw, weights)
        return carry, record(c, sample)

    vmapped = jax.vmap(
        member,
        in_axes=(
            _last_axes(c_axes),
            -1 if dynamics_batched else None,
            _last_axes(axes["controller_params"]),
            _last_axes(axes["noise"]),
            -1,
            -1 if drive_batched else None,
            None,
            None,
        ),
        out_axes=(-1, -1),
    )

    def last(name):
        return _map_batched(axes[name], named[name], lambda x: jnp.moveaxis(x, 0, -1), lambda x: x)

    c_in, params_in, noise_in = last("constants"), last("controller_params"), last("noise")

    def body(carry, x):
        forcing, t, n = x
        return vmapped(c_in, coefficients, params_in, noise_in, carry, forcing, t, n)

    carry, recorded = _scan(
        body, _to_last(carry0), (xs, times, index), n_samples, unroll, checkpoint_every
    )
    carry = _to_first(carry)
    return RolloutResult(
        state=carry.plant, controller_state=carry.controller, recorded=_to_first(recorded)
    )


def _sharded(
    mesh, axis, named, axes, size, controller, record, weights, unroll, checkpoint_every
) -> RolloutResult:
    from jax.sharding import PartitionSpec

    if axis not in mesh.axis_names:
        raise ValueError(f"mesh has no axis {axis!r}; its axes are {mesh.axis_names}")
    devices = mesh.shape[axis]
    if size % devices:
        raise ValueError(
            f"batch size {size} is not a multiple of the {devices} devices of mesh axis {axis!r}"
        )
    named, axes = dict(named), dict(axes)
    carry0 = _member_carry(named, axes, size)
    named["initial_state"], named["controller_state"] = carry0.plant, carry0.controller
    for name in ("initial_state", "controller_state"):
        axes[name] = jax.tree.map(lambda _: 0, named[name])
    split, whole = PartitionSpec(axis), PartitionSpec()
    specs = tuple(
        _map_batched(axes[name], named[name], lambda _: split, lambda _: whole)
        for name in BATCHABLE
    )
    local_axes = {name: axes[name] for name in BATCHABLE}

    def local(c, d, p, s, i, n):
        return rollout_batch(
            c, d, controller, p, s, i, record, in_axes=local_axes, weights=weights, noise=n,
            unroll=unroll, checkpoint_every=checkpoint_every,
        )  # fmt: skip

    sharded = jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=split)
    return sharded(*(named[name] for name in BATCHABLE))
