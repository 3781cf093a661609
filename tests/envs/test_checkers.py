"""Gymnasium's and Stable-Baselines3's environment checkers, with warnings as errors."""

from __future__ import annotations

import warnings

import gymnasium
import pytest
from gymnasium.utils.env_checker import check_env

from tests.envs.conftest import ENV_IDS


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env_without_warnings(env_id):
    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env_without_warnings(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(env, warn=True)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_returns_python_types_and_float32_obs_in_space(env_id):
    env = gymnasium.make(env_id)
    obs, info = env.reset(seed=1)
    assert obs.dtype.name == "float32" and obs in env.observation_space
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert obs.dtype.name == "float32" and obs in env.observation_space
    assert {"t", "since_stop", "cost", "vib_energy", "w_patch_max", "w_probe", "v_act"} <= set(info)
    env.close()
