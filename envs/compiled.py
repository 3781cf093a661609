"""The jitted reset and step that the Gymnasium classes call, one per configuration.

`Compiled(params, num_envs)` wraps `envs.functional` with `jax.jit` (and `jax.vmap` for a
vector of environments, batch axis first):

- `step(pool, states, actions) -> (states, host)`: `functional.step` with the key of the
  new sample's noise, fold_in(state.key, step + 1), and everything the host reads packed
  into one float64 array `host` (`HostLayout`): one transfer per step;
- `reset(pool, keys, scenarios) -> (states, host)`: `functional.reset`, with the host
  array of a reset.

The small parameters (the plant's constants, scales, noise) are closed over, the pool is
an argument: a call then passes a dozen arrays, not the fifty leaves of `EnvParams`.
Environments of one configuration share one `Compiled` (`compiled`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Hashable

import jax
import jax.numpy as jnp
import numpy as np

from envs import functional as F

__all__ = ["Compiled", "HostLayout", "compiled"]

_SCALAR_INFO = tuple(k for k in F.INFO_KEYS if k not in ("w_probe", "v_act"))


@dataclasses.dataclass(frozen=True)
class HostLayout:
    """Where obs, reward, the flags and `INFO_KEYS` lie in the host array."""

    obs: slice
    reward: int
    terminated: int
    truncated: int
    scalars: slice  # _SCALAR_INFO, in order
    w_probe: slice
    v_act: slice
    size: int

    @classmethod
    def of(cls, params: F.EnvParams) -> HostLayout:
        n_obs, reward = params.n_obs, params.n_obs
        scalars = slice(reward + 3, reward + 3 + len(_SCALAR_INFO))
        w_probe = slice(scalars.stop, scalars.stop + params.n_links)
        v_act = slice(w_probe.stop, w_probe.stop + params.n_actions)
        return cls(slice(0, n_obs), reward, reward + 1, reward + 2, scalars, w_probe, v_act,
                   v_act.stop)  # fmt: skip

    def scalar(self, name: str) -> int:
        return self.scalars.start + _SCALAR_INFO.index(name)


def _host(obs, reward, terminated, truncated, info, dtype) -> jax.Array:
    parts = [obs, reward, terminated, truncated, *(info[k] for k in _SCALAR_INFO)]
    parts += [info["w_probe"], info["v_act"]]
    return jnp.concatenate([jnp.ravel(jnp.asarray(x)).astype(dtype) for x in parts])


class Compiled:
    """The jitted step and reset of one configuration (see the module docstring)."""

    def __init__(self, params: F.EnvParams, num_envs: int | None = None):
        self.layout = HostLayout.of(params)
        small = params.replace(pool=None)
        self.num_envs = num_envs
        dtype = params.constants.omega.dtype  # of the host array: the plant's float

        def step(pool, state, action):
            p = small.replace(pool=pool)
            key = jax.random.fold_in(state.key, state.step + 1)
            obs, state, reward, terminated, truncated, info = F.step(key, state, action, p)
            return state, _host(obs, reward, terminated, truncated, info, dtype)

        def reset(pool, key, scenario):
            p = small.replace(pool=pool)
            obs, state = F.reset(key, p, scenario)
            zero = jnp.zeros((), dtype)
            info = {k: zero for k in _SCALAR_INFO}
            info["since_stop"] = pool.since_stop[state.scenario, 0]
            info["w_probe"] = jnp.zeros(params.n_links, dtype)
            info["v_act"] = jnp.zeros(params.n_actions, dtype)
            return state, _host(obs, zero, False, False, info, dtype)

        if num_envs is not None:
            step = jax.vmap(step, in_axes=(None, 0, 0))
            reset = jax.vmap(reset, in_axes=(None, 0, 0))
        self.step = jax.jit(step)
        self.reset = jax.jit(reset)


def _key(params: F.EnvParams, num_envs: int | None) -> Hashable:
    """Structure, shapes and the values of the small parameters (the pool's too when it
    is small): environments with equal keys compute the same thing."""
    small = params.replace(pool=None)
    leaves, treedef = jax.tree.flatten(small)
    digest = hashlib.sha256()
    for leaf in leaves:
        digest.update(np.asarray(leaf).tobytes())
    pool_shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree.leaves(params.pool))
    return (num_envs, treedef, pool_shapes, digest.hexdigest())


_CACHE: dict[Hashable, Compiled] = {}


def compiled(params: F.EnvParams, num_envs: int | None = None) -> Compiled:
    """The (cached) `Compiled` of `params` for one environment (None) or `num_envs`."""
    key = _key(params, num_envs)
    if key not in _CACHE:
        _CACHE[key] = Compiled(params, num_envs)
    return _CACHE[key]
