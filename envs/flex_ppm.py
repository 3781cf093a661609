"""`FlexPPMEnv`: the Gymnasium environment of the 3-PRR manipulator with flexible links.

Registered as `flexjax/FlexPPM-v1` (three links, all nine PZT pairs) and
`flexjax/FlexPPMLink1-v1` (link 1 only, as the paper's experiment). It is
`envs.functional`'s `reset` and `step` under `jax.jit` (`envs.compiled`), with the state
kept on the device between steps.

Spaces
    observation: float32 (H·L·m + 5 + 3P,), see `envs.types.observation_layout`: sensor
    voltages of the current and H − 1 past samples / 10 V, the trajectory phase
    (progress, moving flag) and the commanded slider accelerations / 10 m/s², then with
    `preview=P` > 0 (default 0) those of the next P samples; bounded (sensor and
    acceleration channels clipped to ±100, like an ADC's range).
    action: float32 (L·m,) in [−1, 1]; actuator voltage = action × `action_scale`
    (default 20 V, at most `saturation`). Entries outside [−1, 1] are clipped to it, so
    no voltage exceeds `action_scale`; NaN or ±inf entries raise ValueError.

Episode
    One trajectory of the pool, motion then rest (paper circle: 1.001 s + 0.3 s = 1301
    steps at 1 ms). `truncated` at its end; `terminated` on divergence (MODEL.md §7: a
    non-finite state or a patch deflection above 5 mm), with
    `info["termination_reason"]`. The reward is −(the objective's cost over the step),
    see `envs.functional.step`, whose info keys every step carries.

Control period
    Default 1 ms (10 plant steps): the dominant mode (92.5 Hz) gets ~11 samples per
    cycle and mode 2 (241 Hz) lies below the 500 Hz Nyquist frequency, while an episode
    is 1301 decisions. Any whole multiple of the plant step is accepted.

Episode length and `gymnasium.make`
    The registered `max_episode_steps` (1301) is the default episode's length. When your
    keyword arguments change it (another `control_period` or trajectory duration), pass
    `max_episode_steps=...` to `gymnasium.make` (or use `envs.make`, which does).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import jax
import numpy as np
from gymnasium import spaces

from flexjax.divergence import DEFLECTION, NON_FINITE
from flexjax.drive import sample_motion

from . import functional as F
from .compiled import compiled
from .render import DEFAULT_EXAGGERATION, LinkShapes, draw

__all__ = ["FlexPPMEnv", "jax_key", "termination_reason"]


def jax_key(seed: int) -> jax.Array:
    """The PRNG key chain of a reset with `seed` (shared with the vector env)."""
    return jax.random.PRNGKey(int(seed) % (2**32))


def termination_reason(code: int, w_max: float, t: float) -> str:
    """The text of `info["termination_reason"]` for a divergence code (`F.DIVERGENCE_CODES`):
    "diverged at t=… s: " and the reason of `flexjax.divergence`, with the deflection
    w_max (m) in mm after a deflection's."""
    if code == 1:
        return f"diverged at t={t:.6g} s: {NON_FINITE}"
    return f"diverged at t={t:.6g} s: {DEFLECTION} ({w_max * 1e3:.3g} mm)"


class FlexPPMEnv(gym.Env):
    """The vibration-suppression task on the flexjax plant (see the module docstring).

    Keyword arguments are those of `envs.functional.EnvConfig` (validated here, so bad
    values raise at `gymnasium.make`), plus `render_mode` (None or "rgb_array").
    `reset(options={"scenario": i})` starts trajectory i of the pool.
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
        self.program = compiled(p)
        self._layout = self.program.layout
        self._pool = p.pool
        self._action_shape = (p.n_actions,)
        self._state: tuple[jax.Array, jax.Array] | None = None  # Flat (floats, ints)
        self._chain: jax.Array | None = None
        self._n = 0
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
        *self._state, host = self.program.reset(self._pool, episode, np.int32(scenario))
        host = np.asarray(host)
        lay = self._layout
        self._n = 0
        self._done = False
        info = {
            "t": 0.0,
            "since_stop": float(host[lay.scalar("since_stop")]),
            "scenario": int(np.asarray(self._state[1])[1]),
        }
        return host[lay.obs].astype(np.float32), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated): call reset()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {a.shape}")
        if not np.isfinite(a).all():  # the state stays as it was
            bad = np.flatnonzero(~np.isfinite(a))
            raise ValueError(
                f"action has non-finite entries at indices {bad.tolist()}: "
                f"{a[bad].tolist()} (actions must be finite; values outside [-1, 1] are clipped)"
            )
        *self._state, host = self.program.step(self._pool, *self._state, a)
        host = np.asarray(host)
        lay = self._layout
        t, since, cost, energy, w_max, code, _ = host[lay.scalars].tolist()
        self._n += 1
        terminated = code > 0
        truncated = bool(host[lay.truncated])
        info = {
            "t": t,
            "since_stop": since,
            "cost": cost,
            "vib_energy": energy,
            "w_patch_max": w_max,
            "w_probe": host[lay.w_probe].copy(),
            "v_act": host[lay.v_act].copy(),
        }
        if terminated:
            info["termination_reason"] = termination_reason(int(code), w_max, t)
        self._done = terminated or truncated
        reward = float(host[lay.reward])
        return host[lay.obs].astype(np.float32), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        return self._frame()

    # -- helpers -----------------------------------------------------------------------

    def state(self) -> F.EnvState:
        """The current `envs.functional.EnvState` (privileged: the true plant state)."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self.program.unpack(*self._state)

    def set_state(self, state: F.EnvState) -> None:
        """Continue the episode from `state` (privileged: for tests and diagnostics)."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        self._state = tuple(self.program.flat.pack(state))
        self._n = int(state.step)

    def _frame(self) -> np.ndarray:
        if self._shapes is None:
            plant = self.plant_params
            self._shapes = LinkShapes(plant)
            self._samples = [
                sample_motion(t, plant.geometry, plant.dt, plant.substeps).samples
                for t in self.trajectories
            ]
        q = np.zeros((3, self.params.constants.r_sim))
        if self._state is None:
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
