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
    call of an ahead-of-time compiled function on packed arrays (the state stays on the
    device between steps) that returns a single packed array, unpacked here; the compiled
    step is arranged so that XLA:CPU runs it on the calling thread, in order
    (`Program._step_fn`): about 1.6-1.8x Pendulum-v1's step (envs/README.md). Compiled
    programs are shared by environments of one configuration.

Episode length and `gymnasium.make`
    The registered `max_episode_steps` (1301) is the default episode's length. When your
    keyword arguments change it (another `control_period` or scenario timing), pass
    `max_episode_steps=...` to `gymnasium.make` (or use `envs.make`, which does).
"""

from __future__ import annotations

import dataclasses
import math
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
from flexjax.drive import sample_motion
from flexjax.metrics import DIVERGENCE_DEFLECTION_M
from flexjax.plant import PlantState

__all__ = ["FlexPPMEnv", "Program", "program"]

_ARRAY_INFO = ("w_probe", "v_act")  # the per-link info arrays; the other info keys are scalars
_SCALARS = tuple(k for k in F.INFO_KEYS if k not in _ARRAY_INFO)
# XLA:CPU fuses a concatenate of at most this many operands (`kMaxConcatenateArguments`
# of its instruction fusion); each phase below writes its output in at most this many
# pieces, so that it compiles to a handful of kernels.
_MAX_CONCAT = 8
# XLA:CPU runs a computation inline (on the calling thread) below this many flops of its
# cost model; `Program.step` tries these arrangements of the step in order.
_INLINE_FLOPS = 1000
_SCHEDULES = ("fused", "split", "split2")


def _flops(compiled) -> float:
    """XLA's flop count of a compiled computation (inf where it gives none)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older JAX: one dict per computation
        analysis = analysis[0] if analysis else {}
    return float((analysis or {}).get("flops", math.inf))


@dataclasses.dataclass(frozen=True)
class HostLayout:
    """Where `INFO_KEYS`, obs, reward and the flags lie in `Program.pack_host`'s vector."""

    obs: slice
    reward: int
    terminated: int
    truncated: int
    scalars: slice  # _SCALARS
    w_probe: slice
    v_act: slice


@dataclasses.dataclass(frozen=True)
class StepLayout:
    """The single environment's packed vector (the compiled step's carry and output):
    [q, q̇ | cost, vib_energy | step, w_patch_max, divergence, action_nonfinite | sensors |
    obs | w_probe | v_act]. The order lets each phase of the step write it in few pieces
    (see `Program._step_fn`), and the host read the six scalars in one slice."""

    plant: slice  # q (L, r) then q̇
    sums: slice  # cost, vib_energy of the step
    flags: slice  # step, w_patch_max, divergence, action_nonfinite
    sensors: slice  # (H, L, m)
    obs: slice
    w_probe: slice
    v_act: slice
    size: int


class Program:
    """The compiled step and reset of one configuration structure, on packed arrays.

    The EnvState is split into the per-episode part (plant, scenario, key: written at
    reset, read by every step) and the dynamic part (plant state, sensor history, step).

    - `step(task, rows, carry, action[, noise]) -> out`, out laid out as `layout`;
    - `reset(small, rows, key, scenario) -> (episode, task, out[, noise])`;

    where `small` is the packed EnvParams without the pool rows, `task` = [small |
    episode] (one argument fewer per step), `carry` a previous `out` and, with sensor
    noise, `noise` the episode's draws (N_c, L, m). The rest of a step's results (reward,
    flags, t, since_stop) follow from `out` on the host (`FlexPPMEnv.step`). The step is `envs.functional.step`'s arithmetic
    (the same functions, in the same order), arranged for XLA:CPU (see `_step_fn`).
    Both compile on first use (`FlexPPMEnv` compiles them at construction). `env_reset`,
    `dynamic_state`, `pack_dynamic`, `pack_host` and `host` (the layout of the full host
    vector of `INFO_KEYS`) serve the vector env.
    """

    def __init__(self, params: F.EnvParams):
        dtype = params.constants.omega.dtype
        self.dtype = dtype
        self.params = params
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
        n_obs = params.n_obs
        reward = n_obs
        scalars = slice(reward + 3, reward + 3 + len(_SCALARS))
        w_probe = slice(scalars.stop, scalars.stop + params.n_links)
        self.host = HostLayout(
            obs=slice(0, n_obs),
            reward=reward,
            terminated=reward + 1,
            truncated=reward + 2,
            scalars=scalars,
            w_probe=w_probe,
            v_act=slice(w_probe.stop, w_probe.stop + n_act),
        )
        assert self.host.v_act.stop == self.host_packer.size
        sizes = {
            "plant": 2 * params.n_links * params.constants.r_sim,
            "sums": 2,
            "flags": 4,
            "sensors": math.prod(state.sensors.shape),
            "obs": n_obs,
            "w_probe": params.n_links,
            "v_act": n_act,
        }
        where, start = {}, 0
        for name, size in sizes.items():
            where[name] = slice(start, start + size)
            start += size
        self.layout = StepLayout(**where, size=start)
        self.size = start
        self._q_shape, self._sensors_shape = state.plant_state.q.shape, state.sensors.shape
        marker = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), episode)
        flat = np.asarray(self.episode_packer.pack((marker[0], np.int32(1), marker[2]), dtype))
        self.scenario_index = int(np.flatnonzero(flat == 1)[0])
        marker = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), dynamic)
        flat = np.asarray(self.dynamic_packer.pack((marker[0], marker[1], np.int32(1)), dtype))
        self.step_index = int(np.flatnonzero(flat == 1)[0])  # in `pack_dynamic`'s vector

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

        def reset(small_flat, rows, key, scenario):
            obs, state = F.reset(key, full_params(small_flat, rows), scenario)
            out = self.with_state(jnp.zeros(self.size, dtype), state)
            out = out.at[self.layout.obs].set(obs.astype(dtype))
            episode = self.episode_packer.pack(_split(state)[1], dtype)
            task = jnp.concatenate([small_flat, episode])
            if not params.noisy:
                return episode, task, out
            # The episode's sensor-noise draws, made here once: the step's key for sample
            # n + 1 is fold_in(episode key, n) (as `FlexPPMEnv` has always drawn them), so
            # the step reads row n instead of running the PRNG (whose kernels would push
            # it over the inline flop count and the 8-kernel limit).
            shape = state.sensors.shape[1:]
            steps = jnp.arange(params.n_steps)
            keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(state.key, steps)
            draws = jax.vmap(lambda k: F._noise_draw(k, shape, dtype))(keys)
            return episode, task, out, draws

        self.env_reset = env_reset
        self.full_params = full_params
        self.small_shape = jax.ShapeDtypeStruct((self.params_packer.size,), dtype)
        self.rows_shape = jax.ShapeDtypeStruct(params.pool.rows.shape, dtype)
        self.episode_shape = jax.ShapeDtypeStruct((self.episode_packer.size,), dtype)
        task = jax.ShapeDtypeStruct((self.params_packer.size + self.episode_packer.size,), dtype)
        carry = jax.ShapeDtypeStruct((self.size,), dtype)
        key_s = jax.ShapeDtypeStruct((2,), jnp.uint32)
        scenario_s = jax.ShapeDtypeStruct((), jnp.int32)
        self._step_args = (task, self.rows_shape, carry, action)
        if params.noisy:  # the episode's noise draws (N_c, L, m), see `reset`
            noise = jax.ShapeDtypeStruct((params.n_steps, *state.sensors.shape[1:]), dtype)
            self._step_args = (*self._step_args, noise)
        self._reset_args = (self.small_shape, self.rows_shape, key_s, scenario_s)
        self._reset_fn = reset
        self._step = self._reset = None
        self.schedule: str | None = None  # the `_SCHEDULES` entry the step compiled with
        self._step_fast: Any = None

    @property
    def step(self):
        """The compiled single-env step (compiled on first use): the first of the
        `_SCHEDULES` that XLA counts under 1000 flops (see `_step_fn`), else the last."""
        if self._step is None:
            for schedule in _SCHEDULES:
                fn = unrolled(self._step_fn(schedule))
                self._step = jax.jit(fn).lower(*self._step_args).compile()
                if _flops(self._step) < _INLINE_FLOPS:
                    break
            self.schedule = schedule
            # The executable's C++ dispatch, which `Compiled.__call__` forwards to (one
            # Python frame less per step, ~0.3 µs); it exists after a first call.
            self._step(*(jnp.zeros(x.shape, x.dtype) for x in self._step_args))
            self._step_fast = getattr(self._step, "_call", None) or self._step
        return self._step

    @property
    def step_call(self):
        """The compiled step's fastest callable (the same function as `step`)."""
        self.step  # noqa: B018  (compiles)
        return self._step_fast

    @property
    def reset(self):
        """The compiled single-env reset (compiled on first use)."""
        if self._reset is None:
            self._reset = jax.jit(self._reset_fn).lower(*self._reset_args).compile()
        return self._reset

    def _step_fn(self, schedule: str):
        """The single-env step on packed arrays, arranged for XLA:CPU's runtime.

        What a call costs here is overhead, not arithmetic (10 plant steps of 15 modes):
        (1) XLA:CPU runs a computation on the calling thread only when its cost model
        counts under 1000 flops, else it hands it to a thread pool and the caller waits
        (tens of µs on a loaded VM); the model counts a loop body once and a conditional
        as its costliest branch. (2) Its thunk executor runs a computation's kernels in
        order on the calling thread only when there are at most 8 of them (or all their
        buffers are ≤ 512 bytes, or they form a chain); otherwise it dispatches them
        through the thread pool as a dependency graph, again tens of µs.

        So the step is one loop over a switch of phases, one phase per iteration:
        "plant" (`functional.integrate`'s body: the cost of a plant step's start, then
        `plant_step`) k times, then "finish" (`functional._finish`: measurement,
        divergence, observation, probe, voltages). Where that counts 1000 flops or more
        (a long sensor history, many modes, float64 casts) `schedule` "split" runs the
        finish as two phases ("measure": measurement, divergence, flags; "observe":
        observation, probe, voltages), and "split2" also each plant step as two ("cost",
        then "advance": a randomised plant's quadrature forcing and `plant_step`). The
        parameters enter as one flat loop-invariant vector read only inside the branches
        (nothing for XLA to hoist into separate kernels), and each phase returns the whole
        carry in at most `_MAX_CONCAT` concatenate operands (XLA fuses no larger
        concatenate, and flattens nested ones), so that every computation stays within 8
        kernels.
        """
        params = self.params
        dtype = self.dtype
        lay = self.layout
        n_small, n_ep = self.params_packer.size, self.episode_packer.size
        n_act = params.n_actions
        width = params.pool.rows.shape[-1]
        n_links, r = params.n_links, params.constants.r_sim
        n = n_links * r
        k = params.constants.substeps
        # v = [task = small | episode | carry | action | row]
        o_ep = n_small
        o_carry = o_ep + n_ep
        o_act = o_carry + self.size
        o_row = o_act + n_act

        def unpack(v):
            p = self.params_packer.unpack(v[:n_small])
            state = self.state(v[o_ep:o_carry], v[o_carry:o_act])
            return p, state, v[o_act:o_row], v[o_row : o_row + width]

        def plant(w):
            return PlantState(q=w[:n].reshape(n_links, r), q_dot=w[n : 2 * n].reshape(n_links, r))

        def held_at(j, state, p, row, held):
            v_cmd, v_act, force_per_mass = held
            dq, dv, beta_d_sq = F._forcing(state, p, row, j)
            return F._Held(v_cmd, v_act, force_per_mass, dq, dv, beta_d_sq, jnp.bool_(False))

        def cost_of(j, v, w, held):
            p, state, _, row = unpack(v)
            c = state.plant.constants(p.constants)
            since = p.pool.fields(row)["since_stop"][j]
            t = state.step.astype(dtype) * p.period + j.astype(dtype) * c.dt
            cost, energy = F._plant_cost(p, c, held_at(j, state, p, row, held), plant(w), since, t)
            return w[lay.sums] + jnp.stack([cost, energy])

        def advanced(j, v, w, held):
            p, state, _, row = unpack(v)
            h = held_at(j, state, p, row, held)
            c = state.plant.constants(p.constants)
            forcing = (h.dq, h.dv, h.beta_d_sq)
            new = F._plant_step(state.plant.coefficients, c.dt, plant(w), h.force_per_mass, forcing)
            return new.q.ravel(), new.q_dot.ravel()

        def plant_phase(j, v, w, held, noise):  # 4 pieces: q, q̇, sums, the rest
            sums = cost_of(j, v, w, held)
            return jnp.concatenate([*advanced(j, v, w, held), sums, w[lay.sums.stop :]])

        def cost_phase(j, v, w, held, noise):  # 3 pieces
            sums = cost_of(j, v, w, held)
            return jnp.concatenate([w[: lay.sums.start], sums, w[lay.sums.stop :]])

        def advance_phase(j, v, w, held, noise):  # 3 pieces
            return jnp.concatenate([*advanced(j, v, w, held), w[lay.plant.stop :]])

        def measured(v, w, noise):
            p, state, action, row = unpack(v)
            c = state.plant.constants(p.constants)
            final = plant(w)
            draw = None
            if noise is not None:  # this sample's row of the episode's draws
                start = (state.step, *(jnp.zeros((), jnp.int32),) * (noise.ndim - 1))
                draw = jax.lax.dynamic_slice(noise, start, (1, *noise.shape[1:]))[0]
            sensors = F._push(state.sensors, F._measure(p, c, final.q, None, draw))
            w_max, divergence = F._divergence(c, final)
            nonfinite = ~jnp.all(jnp.isfinite(action))
            flags = _vector([state.step + 1, w_max, divergence, nonfinite], dtype)
            return flags, sensors.ravel().astype(dtype)

        def observed(v, w, held, sensors):
            p, state, _, row = unpack(v)
            c = state.plant.constants(p.constants)
            fields = p.pool.fields(row)
            sensors = sensors.reshape(state.sensors.shape)
            next_since, rho_dd = fields["next_since_stop"][0], fields["next_rho_dd"]
            obs = F.observation(p, sensors, state.step + 1, next_since, rho_dd)
            return obs.astype(dtype), F._probe(c, plant(w).q), held[1].ravel()

        def finish_phase(j, v, w, held, noise):  # 8 pieces: q, q̇, sums; flags; sensors; obs (3); …
            flags, sensors = measured(v, w, noise)
            return jnp.concatenate(
                [w[: lay.flags.start], flags, sensors, *observed(v, w, held, sensors)]
            )

        def measure_phase(j, v, w, held, noise):  # 4 pieces
            flags, sensors = measured(v, w, noise)
            return jnp.concatenate([w[: lay.flags.start], flags, sensors, w[lay.sensors.stop :]])

        def observe_phase(j, v, w, held, noise):  # 6 pieces: …, obs (3), probe, v_act
            return jnp.concatenate([w[: lay.obs.start], *observed(v, w, held, w[lay.sensors])])

        if schedule == "fused":
            phases, n_iter = (plant_phase, finish_phase), k + 1

            def phase_of(i):  # plant × k, finish
                return (i >= k).astype(jnp.int32), i

        elif schedule == "split":
            phases, n_iter = (plant_phase, measure_phase, observe_phase), k + 2

            def phase_of(i):  # plant × k, measure, observe
                return (i >= k).astype(jnp.int32) + (i >= k + 1).astype(jnp.int32), i

        else:
            phases = (cost_phase, advance_phase, measure_phase, observe_phase)
            n_iter = 2 * k + 2

            def phase_of(i):  # (cost, advance) × k, measure, observe
                return jnp.where(i < 2 * k, i % 2, i - 2 * k + 2), i // 2

        def step(task, rows, carry, action, noise=None):
            small_flat, episode_flat = task[:n_small], task[n_small:]
            scenario = episode_flat[self.scenario_index].astype(jnp.int32)
            index = carry[lay.flags.start].astype(jnp.int32)
            zero = jnp.zeros((), jnp.int32)
            row = jax.lax.dynamic_slice(rows, (scenario, index, zero), (1, 1, width))[0, 0]
            v = jnp.concatenate([task, carry, action.astype(dtype), row])
            # (a concatenate, one kernel; .at[].set would copy `carry` first)
            w0 = jnp.concatenate(
                [carry[: lay.sums.start], jnp.zeros(2, dtype), carry[lay.sums.stop :]]
            )
            p = self.params_packer.unpack(small_flat)
            state = self.state(episode_flat, carry)
            # The voltages, held over the plant steps: computed once, here, as arrays of
            # their own (read in place by the loop's kernels; as slices of `v` XLA would
            # copy them out in every iteration).
            held = F._voltages(state, action, p)[:3]

            def body(i, w):
                phase, j = phase_of(i)
                return jax.lax.switch(phase, phases, j, v, w, held, noise)

            return jax.lax.fori_loop(0, n_iter, body, w0)

        return step

    def pack_params(self, params: F.EnvParams) -> jax.Array:
        """The packed `small` argument of `params`."""
        return self.params_packer.pack(
            params.replace(pool=params.pool.replace(rows=None)), self.dtype
        )

    def state(self, episode: jax.Array, carry: jax.Array) -> F.EnvState:
        """The EnvState held in the single env's packed arrays (`layout`)."""
        lay = self.layout
        half = lay.plant.stop // 2
        dynamic = (
            PlantState(
                q=carry[:half].reshape(self._q_shape),
                q_dot=carry[half : lay.plant.stop].reshape(self._q_shape),
            ),
            carry[lay.sensors].reshape(self._sensors_shape),
            carry[lay.flags.start].astype(jnp.int32),
        )
        return _join(dynamic, self.episode_packer.unpack(episode))

    def with_state(self, carry: jax.Array, state: F.EnvState) -> jax.Array:
        """`carry` (`layout`) holding the dynamic part of `state` (plant state, sensor
        history, step)."""
        lay = self.layout
        dtype = self.dtype
        plant = state.plant_state
        return (
            carry.at[lay.plant]
            .set(jnp.concatenate([plant.q.ravel(), plant.q_dot.ravel()]).astype(dtype))
            .at[lay.sensors]
            .set(state.sensors.ravel().astype(dtype))
            .at[lay.flags.start]
            .set(state.step.astype(dtype))
        )

    def dynamic_state(self, episode: jax.Array, dynamic: jax.Array) -> F.EnvState:
        """The EnvState of an episode vector and a `pack_dynamic` vector."""
        return _join(self.dynamic_packer.unpack(dynamic), self.episode_packer.unpack(episode))

    def batched_state(self, episodes: jax.Array, dynamic: jax.Array) -> F.EnvState:
        """`dynamic_state` of N environments, batch axis last: episodes (E, N), dynamic
        (S, N) -> EnvState with leaves (..., N)."""
        return _join(
            self.dynamic_packer.unpack_batched(dynamic),
            self.episode_packer.unpack_batched(episodes),
        )

    def pack_dynamic(self, state: F.EnvState) -> jax.Array:
        return self.dynamic_packer.pack(_split(state)[0], self.dtype)

    def pack_host(self, obs, reward, terminated, truncated, info) -> jax.Array:
        return self.host_packer.pack(_host(obs, reward, terminated, truncated, info), self.dtype)


def _vector(scalars: list, dtype) -> jax.Array:
    """The scalars as one vector, by selects: one concatenate operand where a stack would
    be one per scalar (see `Program._step_fn`)."""
    index = jnp.arange(len(scalars))
    out = scalars[-1].astype(dtype)
    for j in range(len(scalars) - 2, -1, -1):
        out = jnp.where(index == j, scalars[j].astype(dtype), out)
    return out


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
        # Compile ahead of time, at make; the step is called as the bare executable.
        self._step_call = self.program.step_call
        self._reset_call = self.program.reset
        self._small = self.program.pack_params(p)
        self._rows = p.pool.rows
        self._action_shape = (p.n_actions,)
        # What the host derives from the packed output, as `functional._finish` does in
        # JAX (same dtype arithmetic): t = n·T, since_stop from the pool, the reward of a
        # non-finite cost.
        dtype = self.program.dtype
        steps = np.arange(p.n_steps + 1).astype(dtype)
        self._t = (steps * np.asarray(p.period, dtype)).tolist()
        column = p.pool.slices()["next_since_stop"].start
        self._since = np.asarray(p.pool.rows[..., column]).tolist()  # (P, N_c)
        self._first_since = np.asarray(p.pool.first[:, 3]).tolist()
        self._cap_reward = -float(np.asarray(F._cost_cap(p), dtype))
        lay = self.program.layout
        self._lay = (slice(lay.sums.start, lay.flags.stop), lay.obs, lay.w_probe, lay.v_act)
        self._max_steps = p.max_steps
        self._carry: jax.Array | None = None
        self._episode: jax.Array | None = None
        self._task: jax.Array | None = None  # [small | episode], the step's argument
        self._extra: tuple = ()  # the episode's noise draws, with sensor noise
        self._since_row: list = []
        self._chain: jax.Array | None = None
        self._n = 0
        self._scenario = 0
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
        out = self._reset_call(self._small, self._rows, episode, np.int32(scenario))
        self._episode, self._task, out, *extra = out
        self._extra = tuple(extra)
        self._carry = out
        self._n = 0
        self._scenario = int(np.asarray(self._episode)[self.program.scenario_index])
        self._done = False
        self._since_row = self._since[self._scenario]
        info = {"t": 0.0, "since_stop": self._first_since[self._scenario]}
        info["scenario"] = self._scenario
        return np.asarray(out)[self._lay[1]].astype(np.float32), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._carry is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated): call reset()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {a.shape}")
        out = self._step_call(self._task, self._rows, self._carry, a, *self._extra)
        host = np.asarray(out)  # read-only: what leaves is copied below
        scalars, obs, w_probe, v_act = self._lay
        cost, energy, _, w_max, divergence, nonfinite = host[scalars].tolist()
        if nonfinite:  # checked by the step itself (free); the state stays as it was
            bad = np.flatnonzero(~np.isfinite(a))
            raise ValueError(
                f"action has non-finite entries at indices {bad.tolist()}: "
                f"{a[bad].tolist()} (actions must be finite; values outside [-1, 1] are clipped)"
            )
        self._carry = out
        n = self._n = self._n + 1
        terminated = divergence > 0
        truncated = n >= self._max_steps and not terminated
        info = {
            "t": self._t[n],
            "since_stop": self._since_row[n - 1],
            "cost": cost,
            "vib_energy": energy,
            "w_patch_max": w_max,
            "w_probe": host[w_probe].copy(),
            "v_act": host[v_act].copy(),
        }
        if terminated:
            info["termination_reason"] = _reason(int(divergence), w_max, info["t"])
        self._done = terminated or truncated
        reward = -cost if math.isfinite(cost) else self._cap_reward
        return host[obs].astype(np.float32), reward, terminated, truncated, info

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
                sample_motion(t, self.plant_params.geometry, self.plant_params.dt,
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


def _reason(code: int, w_max: float, t: float) -> str:
    if code == 1:
        return f"diverged at t={t:.6g} s: non-finite state"
    return (
        f"diverged at t={t:.6g} s: patch deflection {w_max * 1e3:.3g} mm exceeds "
        f"{DIVERGENCE_DEFLECTION_M * 1e3:g} mm"
    )
