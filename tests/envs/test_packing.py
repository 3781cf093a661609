"""`Packer`: batched packing equals packing each environment on its own, and round-trips."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs._packing import Packer


def test_pack_batched_equals_per_environment_pack_and_round_trips():
    n = 5
    rng = np.random.default_rng(0)
    # Runs of one-row leaves (merged into blocks by selects) between wider leaves, an
    # integer, a boolean and a uint32 key.
    tree = (
        jnp.asarray(rng.normal(size=(3, n))),
        jnp.asarray(rng.normal(size=(n,))),
        jnp.asarray(rng.integers(0, 100, size=(n,)), jnp.int32),
        jnp.asarray(rng.random(n) > 0.5),
        jnp.asarray(rng.normal(size=(2, 2, n))),
        jnp.asarray(rng.normal(size=(n,))),
        jnp.asarray(rng.integers(0, 2**32, size=(2, n), dtype=np.uint32)),
        jnp.asarray(rng.normal(size=(n,))),
    )
    single = tuple(x[..., 0] for x in tree)
    packer = Packer(single)
    batched = np.asarray(packer.pack_batched(tree, jnp.float64))  # (size, N)
    for i in range(n):
        one = np.asarray(packer.pack(tuple(x[..., i] for x in tree), jnp.float64))
        np.testing.assert_array_equal(batched[:, i], one)
    back = packer.unpack_batched(jnp.asarray(batched))
    for x, y in zip(tree, back, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
