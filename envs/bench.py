"""Speed keys of the Gymnasium environments (`python -m train.bench` prints them with the
rest; `python -m envs.bench [--quick]` alone).

`bench_keys()` measures, in JAX's current dtype:

- `env_step_us`: one `env.step` of `gymnasium.make("flexjax/FlexPPM-v1")` (all wrappers
  that `make` adds), a fixed action, resets excluded from the timed steps;
- `pendulum_step_us`: the same loop on `Pendulum-v1`;
- `env_step_ratio_vs_pendulum`: their ratio;
- `vector_env_steps_per_s`: environment steps per second of
  `gymnasium.make_vec(..., num_envs=256, vectorization_mode="vector_entry_point")`, the
  median over `VECTOR_PROCESSES` fresh Python processes (one in quick mode), each
  process's figure in `vector_env_steps_per_s_runs`;
- `env_dtype`: the plant's float type these were measured in (observations and actions
  are float32 either way).

Each timing is the best (minimum) mean over many short windows, and the two single-env
loops alternate window by window, so that a burst of load elsewhere slows both sides of
the ratio rather than one. The vector figure varies more between processes than between
windows of one process (`docs/performance.md`), hence the median over fresh processes.
Gymnasium is imported lazily: without it, `bench_keys` raises ImportError.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

__all__ = ["bench_keys", "VECTOR_ENVS", "VECTOR_PROCESSES"]

VECTOR_ENVS = 256
VECTOR_PROCESSES = 3


class _Loop:
    """Steps an env with a fixed action, resetting (untimed) at the end of an episode."""

    def __init__(self, env: Any, action: np.ndarray):
        self.env, self.action = env, action
        env.reset(seed=0)

    def window(self, n_steps: int) -> float:
        """Mean seconds per step over `n_steps` steps."""
        env, action, elapsed = self.env, self.action, 0.0
        for _ in range(n_steps):
            start = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            elapsed += time.perf_counter() - start
            if terminated or truncated:
                env.reset()
        return elapsed / n_steps


def _step_us(loops: list[_Loop], window: int, rounds: int) -> list[float]:
    """Best mean µs per step of each loop, the loops' windows interleaved."""
    for loop in loops:  # warm-up (compilation, caches)
        loop.window(min(200, window))
    best = [float("inf")] * len(loops)
    for _ in range(rounds):
        for i, loop in enumerate(loops):
            best[i] = min(best[i], loop.window(window))
    return [b * 1e6 for b in best]


def _vector_steps_per_s(venv: Any, window: int, rounds: int) -> float:
    actions = np.zeros(venv.action_space.shape, np.float32)
    venv.reset(seed=0)
    for _ in range(5):
        venv.step(actions)
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(window):
            venv.step(actions)
        best = min(best, (time.perf_counter() - start) / window)
    return venv.num_envs / best


def vector_steps_per_s(num_envs: int, window: int, rounds: int) -> float:
    """`_vector_steps_per_s` of a fresh `make_vec` of `num_envs` environments."""
    import gymnasium

    venv = gymnasium.make_vec(
        "flexjax/FlexPPM-v1", num_envs=num_envs, vectorization_mode="vector_entry_point"
    )
    try:
        return _vector_steps_per_s(venv, window, rounds)
    finally:
        venv.close()


def _vector_in_process(num_envs: int, window: int, rounds: int) -> float:
    """`vector_steps_per_s` in a fresh Python process of this one's dtype."""
    import jax

    from flexjax.bench import fresh_python

    code = (
        f"import jax; jax.config.update('jax_enable_x64', {bool(jax.config.jax_enable_x64)})\n"
        f"from {__package__}.bench import vector_steps_per_s\n"
        f"print(vector_steps_per_s({num_envs}, {window}, {rounds}))"
    )
    return float(fresh_python(code, "vector env benchmark process"))


def bench_keys(quick: bool = False) -> dict:
    """The benchmark keys (see the module docstring)."""
    import gymnasium
    import jax.numpy as jnp

    window, rounds = (100, 6) if quick else (300, 30)
    env = gymnasium.make("flexjax/FlexPPM-v1")
    pendulum = gymnasium.make("Pendulum-v1")
    loops = [
        _Loop(env, np.full(env.action_space.shape, 0.1, np.float32)),
        _Loop(pendulum, np.zeros(1, np.float32)),
    ]
    env_us, pendulum_us = _step_us(loops, window, rounds)
    env.close()
    pendulum.close()
    window, rounds = (5, 4) if quick else (20, 30)
    runs = [
        _vector_in_process(VECTOR_ENVS, window, rounds)
        for _ in range(1 if quick else VECTOR_PROCESSES)
    ]
    return {
        "env_step_us": env_us,
        "pendulum_step_us": pendulum_us,
        "env_step_ratio_vs_pendulum": env_us / pendulum_us,
        "vector_env_steps_per_s": statistics.median(runs),
        "vector_env_steps_per_s_runs": runs,
        "vector_env_num_envs": VECTOR_ENVS,
        "env_dtype": str(jnp.result_type(float)),
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(bench_keys(quick="--quick" in sys.argv), indent=2))
