"""`FlexPPMVectorEnv`: N FlexPPM environments stepped in one jitted, vmapped call.

A native `gymnasium.vector.VectorEnv` (`gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`): every `step` is one ahead-of-time compiled
call of `envs.functional.step` vmapped over the environments, batch axis last inside
(every elementwise loop then runs over N contiguous values), with the autoreset folded
into the same call.

Autoreset (`metadata["autoreset_mode"]`, set by the `autoreset_mode` argument):

- `AutoresetMode.NEXT_STEP` (default, Gymnasium's): the step after an episode ends
  resets that environment: its action is ignored and it returns the reset observation,
  reward 0, terminated = truncated = False.
- `AutoresetMode.SAME_STEP`: an environment that ends is reset in the same step; the
  returned observation is the reset one, the last one is `info["final_obs"]` (and its
  info `info["final_info"]`), masked by `info["_final_obs"]`.

Seeding matches the single environment: `reset(seed=s)` seeds environment i with s + i,
and each later reset of environment i (auto or not) draws from the same key chain as a
`FlexPPMEnv` reset with seed s + i, so N single environments given the same seeds and
actions produce the same data (up to round-off of the vectorised arithmetic).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import logger, spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs import functional as F
from envs._packing import cached, structure_key
from envs._unroll import unrolled
from envs.flex_ppm import FlexPPMEnv, Program, _host, _reason, _split, jax_key, program

__all__ = ["FlexPPMVectorEnv", "VectorProgram"]

# How long the host polls a step's result before it blocks on it (s). XLA:CPU runs a
# step of many environments on a worker thread; a host thread that blocks on the result
# is then woken by that worker, which on a virtual machine (a cross-vCPU wake-up) costs
# tens of µs, as much as a third of a 256-environment step. Measured on a 2-core VM,
# float64, 256 environments: 0.6–1.0e6 steps/s blocking, 1.1–1.35e6 polling (polling
# with sched_yield in the loop: 0.8–1.3e6). On one core the poll costs nothing: the
# woken worker preempts it. The bound keeps a long step (thousands of environments, a
# loaded machine) from spinning a core for long.
POLL_S = 2e-3


def _fetch(array: jax.Array) -> np.ndarray:
    """`np.asarray(array)`, polling `is_ready()` for up to `POLL_S` seconds first."""
    if not array.is_ready():
        deadline = time.perf_counter() + POLL_S
        while not array.is_ready() and time.perf_counter() < deadline:
            pass
    return np.asarray(array)


class VectorProgram:
    """The compiled vector step and reset of one configuration and batch size.

    Arrays are batch-last: episodes (E, N), carry (S, N), chains (N, 2) uint32, host (H, N)
    as `Program.host` (batch last like the rest: no transposes in the compiled step; the
    host transposes views).

    - `step_shared(small, rows, episodes, carry, actions) -> (carry, host)`, actions
      (n_act, N): every environment at the same row of the same scenario (started
      together: lockstep), which one row serves;
    - `step_gathered(...)`, the same with each environment's row gathered (compiled on
      first use);
    - `reset(small, rows, episodes, carry, chains, mask, scenario) -> (episodes, carry,
      chains, host, scenarios)`, the environments of `mask` reset (`scenario` (N,) int32,
      −1 for a random pick), host that of a reset for every environment.

    A step changes neither the episodes nor the key chains, and whether any environment
    resets (or whether they are in lockstep) is known on the host: so the step is one
    straight computation, and `FlexPPMVectorEnv` calls `reset` only on the steps where an
    episode ends (a conditional in the step would copy every array out of it each step).
    """

    def __init__(self, params: F.EnvParams, num_envs: int):
        single = program(params)
        self.single = single
        n = num_envs
        h0 = single.dynamic_packer.size
        n_rows = params.pool.rows.shape[1]

        def select(mask, new, old, axis):
            shape = [1] * old.ndim
            shape[axis] = n
            return jnp.where(mask.reshape(shape), new, old)

        def core(small, rows, episodes, carry, actions, gathered):
            def load():
                # Called where the step reads the fields (see `F.step_batch_loaded`), so
                # that their slicing fuses into the kernels that read them.
                p = single.full_params(small, rows)
                states = single.batched_state(episodes, carry)
                if not p.randomized:
                    # Every environment has the nominal plant: pass one (environment 0's,
                    # the same values), which the step reads once instead of N copies.
                    states = states.replace(plant=jax.tree.map(lambda x: x[..., 0], states.plant))
                keys = jax.vmap(jax.random.fold_in, in_axes=-1, out_axes=-1)(
                    states.key, states.step
                )
                scenario = episodes[single.scenario_index].astype(jnp.int32)
                index = jnp.minimum(carry[single.step_index].astype(jnp.int32), n_rows - 1)
                if gathered:
                    return keys, states, p, rows[scenario, index].T  # (W, N)
                return keys, states, p, rows[scenario[0], index[0]]

            obs, states, reward, terminated_, truncated_, info = F.step_batch_loaded(load, actions)
            dynamic = single.dynamic_packer.pack_batched(_split(states)[0], single.dtype)
            host = single.host_packer.pack_batched(
                _host(obs, reward, terminated_, truncated_, info), single.dtype
            )
            return dynamic, host

        def step_shared(small, rows, episodes, carry, actions):
            return core(small, rows, episodes, carry, actions, gathered=False)

        def step_gathered(small, rows, episodes, carry, actions):
            return core(small, rows, episodes, carry, actions, gathered=True)

        def reset(small, rows, episodes, carry, chains, mask, scenario):
            p = single.full_params(small, rows)
            keys = jax.vmap(jax.random.split)(chains)
            r_episodes, r_dynamic, r_host = jax.vmap(
                single.env_reset, in_axes=(None, 0, 0), out_axes=-1
            )(p, keys[:, 1], scenario)
            episodes = select(mask, r_episodes, episodes, 1)
            return (
                episodes,
                select(mask, r_dynamic, carry, 1),
                select(mask, keys[:, 0], chains, 0),
                r_host,
                episodes[single.scenario_index].astype(jnp.int32),
            )

        dtype = single.dtype
        self.episodes_shape = jax.ShapeDtypeStruct((single.episode_packer.size, n), dtype)
        self.carry_shape = jax.ShapeDtypeStruct((h0, n), dtype)
        chains = jax.ShapeDtypeStruct((n, 2), jnp.uint32)
        actions = jax.ShapeDtypeStruct((params.n_actions, n), jnp.float32)  # batch last
        mask = jax.ShapeDtypeStruct((n,), jnp.bool_)
        scenario = jax.ShapeDtypeStruct((n,), jnp.int32)
        fixed = (single.small_shape, single.rows_shape, self.episodes_shape, self.carry_shape)
        self._step_args = (*fixed, actions)
        self._gathered_fn = step_gathered
        self._gathered = None
        # The episodes and carry are donated to a reset (the env keeps only the new ones);
        # not the carry to a step: the step reads it while writing the new one, so XLA
        # would copy it first.
        self.step_shared = jax.jit(unrolled(step_shared)).lower(*self._step_args).compile()
        self.reset = (
            jax.jit(reset, donate_argnums=(2, 3)).lower(*fixed, chains, mask, scenario).compile()
        )
        self.h0 = h0

    @property
    def step_gathered(self):
        if self._gathered is None:
            fn = jax.jit(unrolled(self._gathered_fn))
            self._gathered = fn.lower(*self._step_args).compile()
        return self._gathered


def vector_program(params: F.EnvParams, num_envs: int, same_step: bool = False) -> VectorProgram:
    """The (cached) compiled programs of `params`' structure and `num_envs` (the same for
    both autoreset modes: `same_step` is accepted for compatibility)."""
    del same_step
    small = params.replace(pool=params.pool.replace(rows=None))
    key = ("vector", num_envs, structure_key(small, params.pool.rows))
    return cached(key, lambda: VectorProgram(params, num_envs))


class FlexPPMVectorEnv(VectorEnv):
    """`num_envs` FlexPPM environments (keyword arguments as `FlexPPMEnv`).

    `max_episode_steps` (passed by `gymnasium.make_vec` from the registration) truncates
    episodes earlier than the scenario's end when it is smaller (with a warning, since it
    usually means a configuration whose episode is longer than the registered default).

    A step's reward and info arrays are views of one fresh array per step (writable;
    `w_probe` and `v_act` are transposed views), and the masks of the keys every step
    reports (`_t`, `_cost`, …) are one shared read-only array: copy a mask to change it.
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
        self.program = vector_program(params, num_envs)
        single = self.program.single
        self._single = single
        self._small = single.pack_params(params)
        self._rows = params.pool.rows
        self._episodes = jnp.zeros(self.program.episodes_shape.shape, single.dtype)
        self._carry = jnp.zeros(self.program.carry_shape.shape, single.dtype)
        self._chains: jax.Array | None = None
        self._needs_reset = np.zeros(num_envs, bool)
        self._all = np.ones(num_envs, bool)  # the info masks of every-step keys (shared)
        self._all.flags.writeable = False
        self._started = False
        # Host copies of each environment's scenario and step count (the step's counter
        # advances them all together): lockstep, one pool row for all, changes only on
        # resets.
        self._scenarios = np.zeros(num_envs, np.int64)
        self._steps = np.zeros(num_envs, np.int64)
        self._lockstep = True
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
        chains = np.zeros((n, 2), np.uint32) if self._chains is None else np.array(self._chains)
        for i, s in enumerate(seeds):
            if not mask[i]:
                continue
            if s is not None:
                chains[i] = np.asarray(jax_key(s))
            elif self._chains is None:
                chains[i] = np.asarray(jax_key(int(self.np_random.integers(2**31))))
        host = self._reset_masked(mask, scenario, chains)
        self._needs_reset = np.zeros(n, bool)
        self._started = True
        lay = self._single.host
        obs = np.ascontiguousarray(host[lay.obs].T, dtype=np.float32)
        scalars = host[lay.scalars]
        ones = np.ones(n, bool)
        info = {"t": scalars[0].copy(), "_t": ones, "since_stop": scalars[1].copy(),
                "_since_stop": ones.copy()}  # fmt: skip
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
        prog = self.program
        call = prog.step_shared if self._lockstep else prog.step_gathered
        # Actions batch-last, as everything in the step (a transpose here is one pass over
        # N·n_act floats; in the step every kernel reading them would transpose).
        at = np.ascontiguousarray(a.T)
        self._carry, host = call(self._small, self._rows, self._episodes, self._carry, at)
        self._steps += 1
        host = _fetch(host)  # (H, N), read-only: rows are contiguous per quantity
        lay = self._single.host
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        if not same_step and mask.any():
            # NEXT_STEP: these environments return their reset (reward 0, no flags, the
            # reset's info) instead of the step they took from their ended state.
            reset = self._reset_masked(mask, np.full(n, -1, np.int32))
            host = np.where(mask, reset, host)
        else:
            host = host.copy()  # one copy: reward and the info arrays are views of its rows
        terminated = host[lay.terminated] > 0
        truncated = host[lay.truncated] > 0
        done = terminated | truncated
        obs = np.ascontiguousarray(host[lay.obs].T, dtype=np.float32)
        scalars = host[lay.scalars]
        reward = host[lay.reward]
        ones = self._all
        info: dict[str, Any] = {}
        for j, name in enumerate(("t", "since_stop", "cost", "vib_energy", "w_patch_max")):
            info[name] = scalars[j]
            info["_" + name] = ones
        info["w_probe"] = host[lay.w_probe].T  # (N, L) and (N, n_act): transposed views
        info["_w_probe"] = ones
        info["v_act"] = host[lay.v_act].T
        info["_v_act"] = ones
        if terminated.any():
            reasons = np.full(n, None, dtype=object)
            for i in np.flatnonzero(terminated):
                t, _, _, _, w_max, code, _ = scalars[:, i].tolist()
                reasons[i] = _reason(int(code), w_max, t)
            info["termination_reason"] = reasons
            info["_termination_reason"] = terminated.copy()
        if same_step and done.any():
            # SAME_STEP: the ended environments reset now; they return the reset
            # observation, their last one in info["final_obs"].
            finals = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                finals[i] = obs[i].copy()
            reset = self._reset_masked(done, np.full(n, -1, np.int32))
            obs[done] = reset[lay.obs].T[done]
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

    def _reset_masked(
        self, mask: np.ndarray, scenario: np.ndarray, chains: Any = None
    ) -> np.ndarray:
        """Reset the environments of `mask` (the compiled `reset`); the reset's host
        vectors (H, N) of every environment."""
        chains = self._chains if chains is None else chains
        out = self.program.reset(
            self._small, self._rows, self._episodes, self._carry, chains, mask, scenario
        )
        self._episodes, self._carry, self._chains, host, scenarios = out
        self._scenarios = _fetch(scenarios)
        self._steps[mask] = 0
        self._lockstep = bool(
            (self._scenarios == self._scenarios[0]).all() and (self._steps == self._steps[0]).all()
        )
        return _fetch(host)

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self._render_env is None:
            self._render_env = FlexPPMEnv(render_mode="rgb_array", **_config_kwargs(self.config))
        frames = []
        env = self._render_env
        single = self._single
        blank = jnp.zeros(single.size, single.dtype)
        for i in range(self.num_envs):
            env._episode = self._episodes[:, i]
            state = single.dynamic_state(self._episodes[:, i], self._carry[:, i])
            env._carry = single.with_state(blank, state)
            frames.append(env.render())
        return tuple(frames)

    def state(self) -> F.EnvState:
        """The batched EnvState (leading axis N; privileged: the true plant states)."""
        single: Program = self._single
        return jax.vmap(single.dynamic_state, in_axes=(-1, -1))(self._episodes, self._carry)

    def close_extras(self, **kwargs: Any) -> None:
        self._render_env = None


def _config_kwargs(config: F.EnvConfig) -> dict[str, Any]:
    import dataclasses

    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
