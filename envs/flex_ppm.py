"""`FlexPPMEnv`: the Gymnasium environment of the 3-PRR manipulator with flexible links.

Registered as `flexjax/FlexPPM-v0` (three links, all nine PZT pairs) and
`flexjax/FlexPPMLink1-v0` (link 1 only, as the paper's experiment). It wraps the pure
functions of `envs.functional` (the flexjax plant, no second model).

Spaces
    observation: float32 (H·L·m + 5,), see `envs.functional.observation_layout`: sensor
    voltages of the current and H − 1 past samples / 10 V, the trajectory phase
    (progress, moving flag) and the commanded slider accelerations / 10 m/s²; bounded
    (sensor and acceleration channels clipped to ±100, like an ADC's range).
    action: float32 (L·m,) in [−1, 1]; actuator voltage = action × `action_scale`
    (default 20 V, at most `saturation`). Entries outside [−1, 1] are clipped to it, so
    no voltage exceeds `action_scale`; NaN or ±inf entries raise ValueError.

Episode
    One scenario, motion then rest (paper circle: 1.001 s + 0.3 s = 1301 steps at 1 ms).
    `truncated` at its end; `terminated` on divergence (MODEL.md §7: a non-finite state
    or a patch deflection above 5 mm), with `info["termination_reason"]`. The reward is
    −(the tuning objective's cost over the step), see `envs.functional.step`, whose
    info keys every step carries.

Control period
    Default 1 ms (10 plant steps): the dominant mode (92.5 Hz) gets ~11 samples per
    cycle and mode 2 (241 Hz) lies below the 500 Hz Nyquist frequency, while an episode
    is 1301 decisions (13010 at the plant rate would make credit assignment and PPO's
    rollouts 10× longer); γ = 0.99 then spans ~0.1 s, the residual settling time. Any
    whole multiple of the plant step is accepted.

Dtypes and speed
    The plant runs in JAX's default float (float64 where x64 is enabled). `step` is one
    call of an ahead-of-time compiled function that returns a single packed array,
    unpacked here; compiled programs are shared by environments of one configuration.

Episode length and `gymnasium.make`
    The registered `max_episode_steps` (1301) is the default episode's length. When your
    keyword arguments change it (another `control_period` or scenario timing), pass
    `max_episode_steps=...` to `gymnasium.make` (or use `envs.make`, which does).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from envs import functional as F
from envs._packing import Packer, cached, structure_key
from envs._unroll import unrolled
from envs.render import DEFAULT_EXAGGERATION, LinkShapes, draw
from flexjax.drive import make_scenario
from flexjax.metrics import DIVERGENCE_DEFLECTION_M
from flexjax.plant import PlantState

__all__ = ["FlexPPMEnv", "Program", "program"]

_SCALARS = (
    "t",
    "since_stop",
    "cost",
    "vib_energy",
    "w_patch_max",
    "divergence",
    "action_nonfinite",
)


class Program:
    """The compiled step and reset of one configuration structure, on packed arrays.

    The EnvState is split into the per-episode part (plant, scenario, key: written at
    reset, read by every step) and the dynamic part (plant state, sensor history, step).

    - `step(small, rows, episode, carry, action) -> out`, out = [dynamic | host];
    - `reset(small, rows, key, scenario) -> (episode, out)`;

    where `small` is the packed EnvParams without the pool rows, `carry` a previous `out`
    and host = [obs | reward | terminated | truncated | info (INFO_KEYS)]. The step is
    `envs.functional.integrate` then `_finish` (= `envs.functional.step`), run as two
    phases of one compiled call (see the comment in `__init__`), with the tiny
    contractions unrolled (`envs._unroll`). Both compile on first use (`FlexPPMEnv`
    compiles them at construction).
    """

    def __init__(self, params: F.EnvParams):
        dtype = params.constants.omega.dtype
        self.dtype = dtype
        small = params.replace(pool=params.pool.replace(rows=None))
        self.params_packer = Packer(small)
        key = jax.random.PRNGKey(0)
        n_act = params.n_actions
        action = jax.ShapeDtypeStruct((n_act,), jnp.float32)
        _, state = jax.eval_shape(F.reset, key, params)
        dynamic, episode = _split(state)
        self.dynamic_packer = Packer(dynamic)
        self.episode_packer = Packer(episode)
        out = jax.eval_shape(F.step, key, state, action, params)
        info_shapes = out[5]
        self.host_packer = Packer(_host(*out[:1], *out[2:]))
        self.size = self.dynamic_packer.size + self.host_packer.size
        h = self.dynamic_packer.size
        self.obs = slice(h, h + params.n_obs)
        self.reward = h + params.n_obs
        self.terminated = self.reward + 1
        self.truncated = self.reward + 2
        self.scalars = slice(self.reward + 3, self.reward + 3 + len(_SCALARS))
        self.w_probe = slice(self.scalars.stop, self.scalars.stop + params.n_links)
        self.v_act = slice(self.w_probe.stop, self.w_probe.stop + n_act)
        assert self.v_act.stop == self.size
        marker = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), episode)
        flat = np.asarray(self.episode_packer.pack((marker[0], np.int32(1), marker[2]), dtype))
        self.scenario_index = int(np.flatnonzero(flat == 1)[0])
        marker = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), dynamic)
        flat = np.asarray(self.dynamic_packer.pack((marker[0], marker[1], np.int32(1)), dtype))
        self.step_index = int(np.flatnonzero(flat == 1)[0])

        def full_params(small_flat, rows):
            p = self.params_packer.unpack(small_flat)
            return p.replace(pool=p.pool.replace(rows=rows))

        def env_reset(p, key, scenario):
            """One env's reset on packed arrays: (episode, dynamic, host)."""
            obs, state = F.reset(key, p, scenario)
            info = {k: jnp.zeros(x.shape, x.dtype) for k, x in info_shapes.items()}
            info["since_stop"] = p.pool.first[state.scenario, 3]
            zero = jnp.zeros((), dtype)
            host = _host(obs, zero, jnp.bool_(False), jnp.bool_(False), info)
            dynamic, episode = _split(state)
            return (
                self.episode_packer.pack(episode, dtype),
                self.dynamic_packer.pack(dynamic, dtype),
                self.host_packer.pack(host, dtype),
            )

        n_links, m = params.n_links, params.n_patches
        n_state = 2 * n_links * params.constants.r_sim
        # buf = [final q, q̇ | cost | energy | v_act | nonfinite | dynamic' | host]
        o_out = n_state + 3 + n_act
        n_buf = o_out + self.size

        def step(small_flat, rows, episode_flat, carry, action):
            p = full_params(small_flat, rows)
            state = self.state(episode_flat, carry)
            row = F._row(p, state.scenario, state.step)

            def integrate(buf):
                held, final, cost, energy = F.integrate(state, action, p, row)
                head = jnp.concatenate(
                    [
                        final.q.ravel(),
                        final.q_dot.ravel(),
                        jnp.stack([cost, energy]),
                        held.v_act.ravel(),
                        held.action_nonfinite.astype(dtype)[None],
                    ]
                )
                return buf.at[:o_out].set(head)

            def finish(buf):
                r = params.constants.r_sim
                half = n_state // 2
                final = PlantState(
                    q=buf[:half].reshape(n_links, r), q_dot=buf[half:n_state].reshape(n_links, r)
                )
                v_act = buf[n_state + 2 : n_state + 2 + n_act].reshape(n_links, m)
                nonfinite = buf[o_out - 1] > 0
                key = jax.random.fold_in(state.key, state.step)
                out = F._finish(
                    key, state, p, row, v_act, nonfinite, final, buf[n_state], buf[n_state + 1]
                )
                obs, new_state, reward, terminated, truncated, info = out
                dynamic = self.pack_dynamic(new_state)
                host = self.pack_host(obs, reward, terminated, truncated, info)
                return buf.at[o_out:].set(jnp.concatenate([dynamic, host]))

            # Two phases in a two-iteration loop: XLA's CPU client runs a computation on
            # the calling thread (no async dispatch, ~15–50 µs less per call on a small
            # VM) only when its estimated cost is below 1000 flops, and its cost model
            # counts a loop body once and a conditional as its costliest branch.
            buf = jax.lax.fori_loop(
                0,
                2,
                lambda i, b: jax.lax.switch(i, (integrate, finish), b),
                jnp.zeros(n_buf, dtype),
            )
            return buf[o_out:]

        def reset(small_flat, rows, key, scenario):
            episode, dynamic, host = env_reset(full_params(small_flat, rows), key, scenario)
            return episode, jnp.concatenate([dynamic, host])

        self.env_reset = env_reset
        self.full_params = full_params
        self.small_shape = jax.ShapeDtypeStruct((self.params_packer.size,), dtype)
        self.rows_shape = jax.ShapeDtypeStruct(params.pool.rows.shape, dtype)
        self.episode_shape = jax.ShapeDtypeStruct((self.episode_packer.size,), dtype)
        carry = jax.ShapeDtypeStruct((self.size,), dtype)
        key_s = jax.ShapeDtypeStruct((2,), jnp.uint32)
        scenario_s = jax.ShapeDtypeStruct((), jnp.int32)
        self._step_args = (self.small_shape, self.rows_shape, self.episode_shape, carry, action)
        self._reset_args = (self.small_shape, self.rows_shape, key_s, scenario_s)
        self._step_fn, self._reset_fn = step, reset
        self._step = self._reset = None

    @property
    def step(self):
        """The compiled single-env step (compiled on first use)."""
        if self._step is None:
            self._step = jax.jit(unrolled(self._step_fn)).lower(*self._step_args).compile()
        return self._step

    @property
    def reset(self):
        """The compiled single-env reset (compiled on first use)."""
        if self._reset is None:
            self._reset = jax.jit(self._reset_fn).lower(*self._reset_args).compile()
        return self._reset

    def pack_params(self, params: F.EnvParams) -> jax.Array:
        """The packed `small` argument of `params`."""
        return self.params_packer.pack(
            params.replace(pool=params.pool.replace(rows=None)), self.dtype
        )

    def state(self, episode: jax.Array, carry: jax.Array) -> F.EnvState:
        """The EnvState held in packed arrays (one environment)."""
        return _join(self.dynamic_packer.unpack(carry), self.episode_packer.unpack(episode))

    def pack_dynamic(self, state: F.EnvState) -> jax.Array:
        return self.dynamic_packer.pack(_split(state)[0], self.dtype)

    def pack_host(self, obs, reward, terminated, truncated, info) -> jax.Array:
        return self.host_packer.pack(_host(obs, reward, terminated, truncated, info), self.dtype)


def _split(state: F.EnvState) -> tuple[tuple, tuple]:
    return (state.plant_state, state.sensors, state.step), (state.plant, state.scenario, state.key)


def _join(dynamic: tuple, episode: tuple) -> F.EnvState:
    plant_state, sensors, step = dynamic
    plant, scenario, key = episode
    return F.EnvState(
        plant_state=plant_state, sensors=sensors, step=step, scenario=scenario, plant=plant, key=key
    )


def _host(obs, reward, terminated, truncated, info) -> tuple:
    return (obs, reward, terminated, truncated, tuple(info[k] for k in F.INFO_KEYS))


def program(params: F.EnvParams) -> Program:
    """The (cached) compiled program of `params`' structure."""
    small = params.replace(pool=params.pool.replace(rows=None))
    key = ("single", structure_key(small, params.pool.rows))
    return cached(key, lambda: Program(params))


def jax_key(seed: int) -> jax.Array:
    """The PRNG key chain of a reset with `seed` (shared with the vector env)."""
    return jax.random.PRNGKey(int(seed) % (2**32))


class FlexPPMEnv(gym.Env):
    """The vibration-suppression task on the flexjax plant (see the module docstring).

    Keyword arguments are those of `envs.functional.EnvConfig` (validated here, so bad
    values raise at `gymnasium.make`), plus `render_mode` (None or "rgb_array").
    `reset(options={"scenario": i})` starts scenario i of the pool.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, **kwargs: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.config = F.EnvConfig(**kwargs)
        self.params, self.trajectories = self.config.build()
        self.plant_params = self.config.plant_params()
        self.links = self.config.links
        p = self.params
        low, high = F.observation_bounds(p)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (p.n_actions,), dtype=np.float32)
        self.episode_steps = p.n_steps
        self.program = program(p)
        self.program.step, self.program.reset  # compile ahead of time, at make  # noqa: B018
        self._small = self.program.pack_params(p)
        self._rows = p.pool.rows
        self._action_shape = (p.n_actions,)
        self._carry: jax.Array | None = None
        self._episode: jax.Array | None = None
        self._host: np.ndarray | None = None
        self._chain: jax.Array | None = None
        self._done = False
        self._shapes: LinkShapes | None = None
        self._samples: list | None = None

    # -- Gymnasium API ------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._chain = jax_key(seed)
        elif self._chain is None:
            self._chain = jax_key(int(self.np_random.integers(2**31)))
        scenario = -1
        if options and "scenario" in options:
            scenario = int(options["scenario"])
            if not 0 <= scenario < self.params.pool.n_scenarios:
                raise ValueError(
                    f"options['scenario'] must lie in 0 … {self.params.pool.n_scenarios - 1}, "
                    f"got {options['scenario']!r}"
                )
        self._chain, episode = jax.random.split(self._chain)
        self._episode, out = self.program.reset(
            self._small, self._rows, episode, np.int32(scenario)
        )
        self._carry = out
        host = np.asarray(out)
        self._host = host
        self._done = False
        prog = self.program
        info = {"t": 0.0, "since_stop": float(host[prog.scalars][1])}
        info["scenario"] = int(np.asarray(self._episode)[prog.scenario_index])
        return host[prog.obs].astype(np.float32), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._carry is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated): call reset()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {a.shape}")
        prog = self.program
        out = prog.step(self._small, self._rows, self._episode, self._carry, a)
        host = np.asarray(out)
        scalars = host[prog.scalars].tolist()
        if scalars[6]:
            bad = np.flatnonzero(~np.isfinite(a))
            raise ValueError(
                f"action has non-finite entries at indices {bad.tolist()}: "
                f"{a[bad].tolist()} (actions must be finite; values outside [-1, 1] are clipped)"
            )
        self._carry = out
        self._host = host
        terminated = bool(host[prog.terminated])
        truncated = bool(host[prog.truncated])
        info = {
            "t": scalars[0],
            "since_stop": scalars[1],
            "cost": scalars[2],
            "vib_energy": scalars[3],
            "w_patch_max": scalars[4],
            "w_probe": host[prog.w_probe].copy(),
            "v_act": host[prog.v_act].copy(),
        }
        if terminated:
            info["termination_reason"] = _reason(scalars)
        self._done = terminated or truncated
        return (
            host[prog.obs].astype(np.float32),
            float(host[prog.reward]),
            terminated,
            truncated,
            info,
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self._frame()

    # -- helpers -----------------------------------------------------------------------

    def state(self) -> F.EnvState:
        """The current `envs.functional.EnvState` (privileged: the true plant state)."""
        if self._carry is None:
            raise RuntimeError("call reset() first")
        return self.program.state(self._episode, self._carry)

    def _frame(self) -> np.ndarray:
        if self._shapes is None:
            self._shapes = LinkShapes(self.plant_params)
            self._samples = [
                make_scenario(t, self.plant_params.geometry, self.plant_params.dt,
                              self.plant_params.substeps).samples
                for t in self.trajectories
            ]  # fmt: skip
        n_modes = self.params.constants.r_sim
        q = np.zeros((3, n_modes))
        if self._carry is None:
            index, scenario = 0, 0
        else:
            state = self.state()
            index, scenario = int(state.step), int(state.scenario)
            q[list(self.links)] = np.asarray(state.plant_state.q)
        samples = self._samples[scenario]
        index = min(index, samples.pose.shape[0] - 1)
        return draw(
            self.plant_params,
            self._shapes,
            np.asarray(samples.pose[index]),
            np.asarray(samples.rho[index]),
            np.asarray(samples.beta[index]),
            q,
            simulated=self.links,
            exaggeration=DEFAULT_EXAGGERATION,
        )


def _reason(scalars: list[float]) -> str:
    code, w_max = int(scalars[5]), scalars[4]
    t = scalars[0]
    if code == 1:
        return f"diverged at t={t:.6g} s: non-finite state"
    return (
        f"diverged at t={t:.6g} s: patch deflection {w_max * 1e3:.3g} mm exceeds "
        f"{DIVERGENCE_DEFLECTION_M * 1e3:g} mm"
    )
