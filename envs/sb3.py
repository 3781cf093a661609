"""A Stable-Baselines3 `VecEnv` over the native FlexPPM vector environment.

SB3 does not accept Gymnasium vector environments; `FlexPPMSB3VecEnv` adapts one
(`envs.vector.FlexPPMVectorEnv` in SAME_STEP autoreset mode, which is SB3's convention):
`step_wait` returns (obs, rewards float32, dones, infos) with, for each environment whose
episode ended, `infos[i]["terminal_observation"]` (the last observation, before the
automatic reset) and `infos[i]["TimeLimit.truncated"]` (truncated and not terminated),
and `infos[i]["termination_reason"]` on divergence. Seeds set by `seed(s)` apply at the
next `reset()` (environment i gets s + i), as in SB3.

    from stable_baselines3 import PPO
    from envs.sb3 import FlexPPMSB3VecEnv
    venv = FlexPPMSB3VecEnv(num_envs=16, env_id="flexjax/FlexPPM-v1")
    PPO("MlpPolicy", venv).learn(100_000)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from .vector import FlexPPMVectorEnv

__all__ = ["FlexPPMSB3VecEnv"]


class FlexPPMSB3VecEnv(VecEnv):
    """`num_envs` FlexPPM environments for SB3; keyword arguments as `FlexPPMEnv` (the
    registered kwargs of `env_id` first, then yours)."""

    def __init__(self, num_envs: int = 8, env_id: str = "flexjax/FlexPPM-v1", **kwargs: Any):
        spec_kwargs = dict(gymnasium.spec(env_id).kwargs)
        spec_kwargs.update(kwargs)
        self.venv = FlexPPMVectorEnv(
            num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **spec_kwargs
        )
        self.render_mode = self.venv.render_mode
        super().__init__(
            num_envs, self.venv.single_observation_space, self.venv.single_action_space
        )
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds = self._seeds
        seed: Any = None if all(s is None for s in seeds) else seeds
        if seed is not None and any(s is None for s in seeds):
            rng = np.random.default_rng()
            seed = [int(rng.integers(2**31)) if s is None else s for s in seeds]
        obs, _ = self.venv.reset(seed=seed, options=self._vector_options())
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def _vector_options(self) -> dict[str, Any] | None:
        """SB3's per-environment reset options (`set_options`) as the vector env's: only
        "scenario" is known, and it must then be set for every environment."""
        given = [dict(o or {}) for o in self._options]
        unknown = {k for o in given for k in o} - {"scenario"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; only 'scenario' is known")
        if not any("scenario" in o for o in given):
            return None
        if not all("scenario" in o for o in given):
            raise ValueError(
                f"options['scenario'] must be set for every environment or none, got {given}"
            )
        return {"scenario": [int(o["scenario"]) for o in given]}

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32).reshape(
            self.num_envs, *self.action_space.shape
        )

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        if self._actions is None:
            raise RuntimeError("step_async must come before step_wait")
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            finals = info["final_obs"]
            reasons = info.get("termination_reason")
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = finals[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                if reasons is not None and reasons[i] is not None:
                    infos[i]["termination_reason"] = reasons[i]
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(
        self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None
    ) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices
