"""The jitted reset and step that the Gymnasium classes call, one per configuration.

`Compiled(params, num_envs)` wraps `envs.functional` with `jax.jit` (and `jax.vmap` for a
vector of environments, batch axis first). A call of a compiled function costs about a
microsecond per argument and per result on the project's machines, against a few
microseconds of arithmetic per env step, so the wrappers hand JAX few arrays:

- the state as two flat vectors (`Flat`): its floating leaves (plant state, sensor
  history, drawn plant) and its integer leaves (step, scenario, key) as uint32;
- the pool as its few large arrays (raveling them into one vector would make XLA copy
  the slices it reads inside the plant loop, megabytes per step);
- everything the host reads from a step (obs, reward, flags, `INFO_KEYS`) as one
  array (`HostLayout`).

`step(pool, floats, ints, actions) -> (floats, ints, host)` is `functional.step` with
the key of the new sample's noise, fold_in(state.key, step + 1); `reset(pool, keys,
scenarios) -> (floats, ints, host)` is `functional.reset`. The small parameters are
closed over. Environments of one configuration share one `Compiled` (`compiled`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Hashable

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import functional as F

__all__ = ["Compiled", "HostLayout", "compiled"]

SCALAR_INFO = tuple(k for k in F.INFO_KEYS if k not in ("w_probe", "v_act"))


@dataclasses.dataclass(frozen=True)
class HostLayout:
    """Where obs, reward, the flags and `INFO_KEYS` lie in the host array."""

    obs: slice
    reward: int
    terminated: int
    truncated: int
    scalars: slice  # SCALAR_INFO, in order
    w_probe: slice
    v_act: slice

    @classmethod
    def of(cls, params: F.EnvParams) -> HostLayout:
        reward = params.n_obs
        scalars = slice(reward + 3, reward + 3 + len(SCALAR_INFO))
        w_probe = slice(scalars.stop, scalars.stop + params.n_links)
        v_act = slice(w_probe.stop, w_probe.stop + params.n_actions)
        return cls(slice(0, params.n_obs), reward, reward + 1, reward + 2, scalars, w_probe,
                   v_act)  # fmt: skip

    def scalar(self, name: str) -> int:
        return self.scalars.start + SCALAR_INFO.index(name)


def _host(obs, reward, terminated, truncated, info, dtype) -> jax.Array:
    parts = [obs, reward, terminated, truncated, *(info[k] for k in SCALAR_INFO)]
    parts += [info["w_probe"], info["v_act"]]
    return jnp.concatenate([jnp.ravel(jnp.asarray(x)).astype(dtype) for x in parts])


class Flat:
    """An `EnvState` as (floats, ints): its floating leaves raveled into one vector of the
    plant's dtype, and step, scenario and the key as one uint32 vector (exact in any
    float dtype would not hold for a key)."""

    def __init__(self, example: F.EnvState):
        floats, self._unravel = ravel_pytree(self._floats(example))
        self.size = floats.shape[0]
        self.key_size = example.key.shape[0]

    @staticmethod
    def _floats(state: F.EnvState):
        return (state.plant_state, state.sensors, state.plant)

    def pack(self, state: F.EnvState) -> tuple[jax.Array, jax.Array]:
        floats, _ = ravel_pytree(self._floats(state))
        ints = jnp.concatenate(
            [state.step[None].astype(jnp.uint32), state.scenario[None].astype(jnp.uint32),
             state.key.astype(jnp.uint32)]
        )  # fmt: skip
        return floats, ints

    def unpack(self, floats: jax.Array, ints: jax.Array) -> F.EnvState:
        plant_state, sensors, plant = self._unravel(floats)
        return F.EnvState(
            plant_state=plant_state,
            sensors=sensors,
            step=ints[0].astype(jnp.int32),
            scenario=ints[1].astype(jnp.int32),
            plant=plant,
            key=ints[2:],
        )


class Compiled:
    """The jitted step and reset of one configuration (see the module docstring)."""

    def __init__(self, params: F.EnvParams, num_envs: int | None = None):
        self.layout = HostLayout.of(params)
        self.num_envs = num_envs
        dtype = params.constants.omega.dtype  # of the host array: the plant's float
        small = params.replace(pool=None)
        _, example = F.reset(jax.random.PRNGKey(0), params)
        self.flat = flat = Flat(example)

        def step(pool, floats, ints, action):
            p = small.replace(pool=pool)
            state = flat.unpack(floats, ints)
            key = jax.random.fold_in(state.key, state.step + 1)
            obs, state, reward, terminated, truncated, info = F.step(key, state, action, p)
            return *flat.pack(state), _host(obs, reward, terminated, truncated, info, dtype)

        def reset(pool, key, scenario):
            p = small.replace(pool=pool)
            obs, state = F.reset(key, p, scenario)
            zero = jnp.zeros((), dtype)
            info = {k: zero for k in SCALAR_INFO}
            info["since_stop"] = p.pool.since_stop[state.scenario, 0]
            info["w_probe"] = jnp.zeros(params.n_links, dtype)
            info["v_act"] = jnp.zeros(params.n_actions, dtype)
            return *flat.pack(state), _host(obs, zero, False, False, info, dtype)

        unpack = flat.unpack
        if num_envs is not None:
            step = jax.vmap(step, in_axes=(None, 0, 0, 0))
            reset = jax.vmap(reset, in_axes=(None, 0, 0))
            unpack = jax.vmap(unpack)
        self.step = jax.jit(step)
        self.reset = jax.jit(reset)
        self.unpack = jax.jit(unpack)


def _key(params: F.EnvParams, num_envs: int | None) -> Hashable:
    """Structure, shapes and the values of everything but the pool, and the pool's
    shapes: environments with equal keys compile the same functions."""
    small = params.replace(pool=None)
    leaves, treedef = jax.tree.flatten(small)
    digest = hashlib.sha256()
    for leaf in leaves:
        digest.update(np.asarray(leaf).tobytes())
    pool_shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(params.pool))
    return (num_envs, treedef, pool_shapes, digest.hexdigest())


_CACHE: dict[Hashable, Compiled] = {}


def compiled(params: F.EnvParams, num_envs: int | None = None) -> Compiled:
    """The (cached) `Compiled` of `params` for one environment (None) or `num_envs`.
    The pool itself is an argument of the compiled functions: environments that differ
    only in their pool's values share them."""
    key = _key(params, num_envs)
    if key not in _CACHE:
        _CACHE[key] = Compiled(params, num_envs)
    return _CACHE[key]
