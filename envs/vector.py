"""`FlexPPMVectorEnv`: N FlexPPM environments stepped in one jitted, vmapped call.

A native `gymnasium.vector.VectorEnv` (`gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`): every `step` is one call of
`envs.functional.step` vmapped over the environments (`envs.compiled`).

Autoreset (`metadata["autoreset_mode"]`, set by the `autoreset_mode` argument):

- `AutoresetMode.NEXT_STEP` (default, Gymnasium's): the step after an episode ends
  resets that environment: its action is ignored and it returns the reset observation,
  reward 0, terminated = truncated = False.
- `AutoresetMode.SAME_STEP`: an environment that ends is reset in the same step; the
  returned observation is the reset one, the last one is `info["final_obs"]` (and its
  info `info["final_info"]`), masked by `info["_final_obs"]`.

Whether an environment resets is known on the host, so the step is one straight
computation and the (masked) reset a second call, made only on the steps where an
episode ends.

Seeding matches the single environment: `reset(seed=s)` seeds environment i with s + i,
and each later reset of environment i (auto or not) draws from the same key chain as a
`FlexPPMEnv` reset with seed s + i, so N single environments given the same seeds and
actions produce the same data (up to round-off of the vectorised arithmetic).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import logger, spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import functional as F
from .compiled import SCALAR_INFO, compiled
from .flex_ppm import FlexPPMEnv, jax_key, termination_reason

__all__ = ["FlexPPMVectorEnv"]


class FlexPPMVectorEnv(VectorEnv):
    """`num_envs` FlexPPM environments (keyword arguments as `FlexPPMEnv`).

    `max_episode_steps` (passed by `gymnasium.make_vec` from the registration) truncates
    episodes earlier than the trajectory's end when it is smaller (with a warning, since
    it usually means a configuration whose episode is longer than the registered default).

    A step's reward and info arrays are views of one fresh array per step (writable;
    `w_probe` and `v_act` are views too), and the masks of the keys every step reports
    (`_t`, `_cost`, …) are one shared read-only array: copy a mask to change it.
    """

    metadata = {
        "autoreset_mode": AutoresetMode.NEXT_STEP,
        "render_modes": ["rgb_array"],
        "render_fps": 50,
    }

    def __init__(
        self,
        num_envs: int = 1,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer ≥ 1, got {num_envs!r}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.metadata = dict(self.metadata, autoreset_mode=mode)
        self.autoreset_mode = mode
        self.render_mode = render_mode
        self.num_envs = num_envs
        self.config = F.EnvConfig(**kwargs)
        params, self.trajectories = self.config.build()
        if max_episode_steps is not None:
            if not (isinstance(max_episode_steps, int) and max_episode_steps >= 1):
                raise ValueError(
                    f"max_episode_steps must be an integer ≥ 1, got {max_episode_steps!r}"
                )
            if max_episode_steps < params.n_steps:
                logger.warn(
                    f"max_episode_steps={max_episode_steps} ends episodes before the scenario's "
                    f"{params.n_steps} steps; pass max_episode_steps={params.n_steps} to run "
                    "whole episodes"
                )
                params = params.replace(max_steps=max_episode_steps)
        self.params = params
        self.episode_steps = params.max_steps
        self.links = self.config.links
        self.plant_params = self.config.plant_params()
        low, high = F.observation_bounds(params)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (params.n_actions,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.program = compiled(params, num_envs)
        self._layout = self.program.layout
        self._pool = params.pool
        flat = self.program.flat
        dtype = params.constants.omega.dtype
        self._floats = jnp.zeros((num_envs, flat.size), dtype)
        self._ints = jnp.zeros((num_envs, 2 + flat.key_size), jnp.uint32)
        self._chains: np.ndarray | None = None  # (N, 2) uint32 key chains
        self._needs_reset = np.zeros(num_envs, bool)
        self._all = np.ones(num_envs, bool)  # the info masks of every-step keys (shared)
        self._all.flags.writeable = False
        self._started = False
        self._render_env: FlexPPMEnv | None = None

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        n = self.num_envs
        if seed is None or isinstance(seed, int):
            super().reset(seed=seed)  # seeds self._np_random
        else:
            super().reset(seed=next((s for s in seed if s is not None), None))
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"seed needs {n} entries, got {len(seeds)}")
        mask = np.ones(n, bool)
        scenario = np.full(n, -1, np.int32)
        options = options or {}
        if "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], bool).reshape(n)
        if "scenario" in options:
            scenario = np.broadcast_to(np.asarray(options["scenario"], np.int32), (n,)).copy()
            if np.any((scenario < 0) | (scenario >= self.params.pool.n_scenarios)):
                raise ValueError(f"options['scenario'] out of range: {options['scenario']!r}")
        chains = np.zeros((n, 2), np.uint32) if self._chains is None else self._chains.copy()
        for i, s in enumerate(seeds):
            if not mask[i]:
                continue
            if s is not None:
                chains[i] = np.asarray(jax_key(s))
            elif self._chains is None:
                chains[i] = np.asarray(jax_key(int(self.np_random.integers(2**31))))
        self._chains = chains
        host = self._reset_masked(mask, scenario)
        self._needs_reset = np.zeros(n, bool)
        self._started = True
        lay = self._layout
        obs = np.ascontiguousarray(host[:, lay.obs], dtype=np.float32)
        ones = np.ones(n, bool)
        info = {
            "t": host[:, lay.scalar("t")].copy(),
            "_t": ones,
            "since_stop": host[:, lay.scalar("since_stop")].copy(),
            "_since_stop": ones.copy(),
        }
        return obs, info

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float32)
        n = self.num_envs
        shape = (n, self.params.n_actions)
        if a.shape != shape:
            raise ValueError(f"actions must have shape {shape}, got {a.shape}")
        mask = self._needs_reset
        if not np.isfinite(a).all():  # (the common case costs one pass)
            bad = ~np.isfinite(a)
            if self.autoreset_mode == AutoresetMode.NEXT_STEP:
                bad &= ~mask[:, None]  # the actions of resetting environments are ignored
            if bad.any():
                rows, cols = np.nonzero(bad)
                raise ValueError(
                    "actions have non-finite entries at (env, index) "
                    f"{list(zip(rows.tolist(), cols.tolist(), strict=True))} (actions must be "
                    "finite; values outside [-1, 1] are clipped)"
                )
            a = np.where(np.isfinite(a), a, 0.0).astype(np.float32)
        self._floats, self._ints, host = self.program.step(self._pool, self._floats, self._ints, a)
        host = np.array(host)  # (N, H), one copy: reward and the info arrays are views of it
        lay = self._layout
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        if not same_step and mask.any():
            # NEXT_STEP: these environments return their reset (reward 0, no flags, the
            # reset's info) instead of the step they took from their ended state.
            reset = self._reset_masked(mask, np.full(n, -1, np.int32))
            host[mask] = reset[mask]
        terminated = host[:, lay.terminated] > 0
        truncated = host[:, lay.truncated] > 0
        done = terminated | truncated
        obs = np.ascontiguousarray(host[:, lay.obs], dtype=np.float32)
        reward = host[:, lay.reward]
        ones = self._all
        info: dict[str, Any] = {}
        for name in ("t", "since_stop", "cost", "vib_energy", "w_patch_max"):
            info[name] = host[:, lay.scalar(name)]
            info["_" + name] = ones
        info["w_probe"] = host[:, lay.w_probe]
        info["_w_probe"] = ones
        info["v_act"] = host[:, lay.v_act]
        info["_v_act"] = ones
        if terminated.any():
            reasons = np.full(n, None, dtype=object)
            for i in np.flatnonzero(terminated):
                row = dict(zip(SCALAR_INFO, host[i, lay.scalars].tolist(), strict=True))
                reasons[i] = termination_reason(
                    int(row["divergence"]), row["w_patch_max"], row["t"]
                )
            info["termination_reason"] = reasons
            info["_termination_reason"] = terminated.copy()
        if same_step and done.any():
            # SAME_STEP: the ended environments reset now; they return the reset
            # observation, their last one in info["final_obs"].
            finals = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                finals[i] = obs[i].copy()
            reset = self._reset_masked(done, np.full(n, -1, np.int32))
            obs[done] = reset[done][:, lay.obs]
            info["final_obs"] = finals
            info["_final_obs"] = done.copy()
            info["final_info"] = {
                k: v for k, v in info.items() if k not in ("final_obs", "_final_obs")
            }
            info["_final_info"] = done.copy()
            self._needs_reset = np.zeros(n, bool)
        else:
            self._needs_reset = done
        return obs, reward, terminated, truncated, info

    def _reset_masked(self, mask: np.ndarray, scenario: np.ndarray) -> np.ndarray:
        """Reset the environments of `mask` from their key chains; the host arrays (N, H)
        of a reset of every environment."""
        chains = self._chains
        split = np.asarray(jax.vmap(jax.random.split)(jnp.asarray(chains)))  # (N, 2, 2)
        floats, ints, host = self.program.reset(self._pool, split[:, 1], scenario)
        keep = jnp.asarray(mask)[:, None]
        self._floats = jnp.where(keep, floats, self._floats)
        self._ints = jnp.where(keep, ints, self._ints)
        self._chains = np.where(mask[:, None], split[:, 0], chains)
        return np.asarray(host)

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._render_env is None:
            kwargs = {f.name: getattr(self.config, f.name) for f in dataclasses.fields(self.config)}
            self._render_env = FlexPPMEnv(render_mode="rgb_array", **kwargs)
        env = self._render_env
        env.reset(seed=0)  # a started episode, whose state each frame replaces
        states = self.state()
        frames = []
        for i in range(self.num_envs):
            env.set_state(jax.tree.map(lambda x, i=i: x[i], states))
            frames.append(env.render())
        return tuple(frames)

    def state(self) -> F.EnvState:
        """The batched EnvState (leading axis N; privileged: the true plant states)."""
        return self.program.unpack(self._floats, self._ints)

    def close_extras(self, **kwargs: Any) -> None:
        self._render_env = None
