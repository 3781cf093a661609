"""Flat packing of pytrees, and the compile cache of the Gymnasium wrappers.

A call of a compiled JAX function costs about 0.3 µs per argument leaf and a few µs per
output, which matters next to Pendulum-v1's ~10 µs step. The wrappers therefore pass the
environment's pytrees as one flat array each and return one flat array per step; the
layout is fixed by the pytree structure (static), so packing and unpacking inside `jit`
are free slices.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["Packer", "cached", "structure_key"]


class Packer:
    """The layout of a pytree's leaves in one flat float array.

    Floating leaves are cast to the flat dtype; integer and boolean leaves are stored as
    floats (exact below 2^24 in float32); uint32 leaves (PRNG keys) as two 16-bit halves,
    exact in any float dtype.
    """

    def __init__(self, example: Any):
        leaves, self.treedef = jax.tree.flatten(example)
        self.specs: list[tuple[tuple[int, ...], np.dtype]] = [
            (tuple(x.shape), np.dtype(x.dtype)) for x in leaves
        ]
        self.offsets: list[int] = []
        size = 0
        for shape, dtype in self.specs:
            self.offsets.append(size)
            size += math.prod(shape) * (2 if dtype == np.uint32 else 1)
        self.size = size

    def pack(self, tree: Any, dtype) -> Array:
        """(size,) array of `dtype` holding every leaf of `tree`."""
        parts = []
        for x, (_, leaf_dtype) in zip(jax.tree.leaves(tree), self.specs, strict=True):
            x = jnp.ravel(x)
            if leaf_dtype == np.uint32:
                parts += [(x >> 16).astype(dtype), (x & 0xFFFF).astype(dtype)]
            else:
                parts.append(x.astype(dtype))
        if not parts:
            return jnp.zeros((0,), dtype)
        return jnp.concatenate(parts)

    def pack_batched(self, tree: Any, dtype) -> Array:
        """`pack` of N pytrees whose leaves carry a trailing batch axis (..., N): (size, N).
        Written directly rather than as a vmap of `pack` (whose reshapes move the batch
        axis to the front and back, a transpose per leaf)."""
        parts = []
        for x, (shape, leaf_dtype) in zip(jax.tree.leaves(tree), self.specs, strict=True):
            x = jnp.reshape(x, (math.prod(shape), x.shape[-1]))
            if leaf_dtype == np.uint32:
                parts += [(x >> 16).astype(dtype), (x & 0xFFFF).astype(dtype)]
            else:
                parts.append(x.astype(dtype))
        return jnp.concatenate(_merge_single_rows(parts))

    def unpack_batched(self, flat: Array) -> Any:
        """The N pytrees of `pack_batched` (leaves (..., N)) stored in `flat[:size]`."""
        return self._unpack(flat, (flat.shape[-1],))

    def unpack(self, flat: Array) -> Any:
        """The pytree stored in `flat[:size]`."""
        return self._unpack(flat, ())

    def _unpack(self, flat: Array, trailing: tuple[int, ...]) -> Any:
        leaves = []
        for offset, (shape, dtype) in zip(self.offsets, self.specs, strict=True):
            size = math.prod(shape)
            if dtype == np.uint32:
                hi = flat[offset : offset + size].astype(jnp.uint32)
                lo = flat[offset + size : offset + 2 * size].astype(jnp.uint32)
                x = (hi << 16) | lo
            else:
                x = flat[offset : offset + size].astype(dtype)
            leaves.append(x.reshape(*shape, *trailing))
        return jax.tree.unflatten(self.treedef, leaves)


def _merge_single_rows(parts: list[Array]) -> list[Array]:
    """`parts` (rows, N) with each run of one-row parts written as one block, by selects.

    XLA:CPU fuses a concatenate only up to 8 operands; a larger one (the host vector's
    seven scalars, reward and flags) materialises every operand as a kernel of its own,
    and a computation of more than 8 kernels runs through the thread pool (see
    `envs.flex_ppm.Program._step_fn`). Selects are elementwise: they fuse."""
    merged: list[Array] = []
    run: list[Array] = []

    def close() -> None:
        if len(run) == 1:
            merged.append(run[0])
        elif run:
            index = jnp.arange(len(run))[:, None]
            block = jnp.broadcast_to(run[-1], (len(run), run[-1].shape[-1]))
            for j in range(len(run) - 2, -1, -1):
                block = jnp.where(index == j, run[j], block)
            merged.append(block)
        run.clear()

    for part in parts:
        if part.shape[0] == 1:
            run.append(part)
        else:
            close()
            merged.append(part)
    close()
    return merged


def structure_key(*trees: Any) -> Hashable:
    """A hashable key of the structure, shapes and dtypes (not values) of `trees`."""
    parts = []
    for tree in trees:
        leaves, treedef = jax.tree.flatten(tree)
        parts.append(
            (treedef, tuple((tuple(jnp.shape(x)), str(jnp.result_type(x))) for x in leaves))
        )
    return tuple(parts)


_CACHE: dict[Hashable, Any] = {}


def cached(key: Hashable, build: Callable[[], Any]) -> Any:
    """`build()` once per key (compiled executables shared by environments of one
    configuration structure)."""
    if key not in _CACHE:
        _CACHE[key] = build()
    return _CACHE[key]
