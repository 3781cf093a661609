"""The SB3 VecEnv adapter: PPO runs, terminal observations and truncation flags."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from stable_baselines3 import PPO  # noqa: E402

from envs.sb3 import FlexPPMSB3VecEnv  # noqa: E402
from tests.envs.conftest import SHORT  # noqa: E402


def test_ppo_runs_a_few_hundred_steps():
    venv = FlexPPMSB3VecEnv(num_envs=2, env_id="flexjax/FlexPPMLink1-v1", **SHORT)
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=512)
    assert model.num_timesteps >= 512
    venv.close()


def test_terminal_observation_and_time_limit_flags():
    venv = FlexPPMSB3VecEnv(num_envs=2, env_id="flexjax/FlexPPMLink1-v1", **SHORT)
    venv.seed(3)
    obs = venv.reset()
    assert obs.shape == (2, 14) and obs.dtype == np.float32
    for _ in range(30):
        venv.step_async(np.zeros((2, 3), np.float32))
        obs, rewards, dones, infos = venv.step_wait()
        assert rewards.dtype == np.float32 and len(infos) == 2
    assert dones.all()
    assert infos[0]["TimeLimit.truncated"] is True
    assert infos[0]["terminal_observation"].shape == (14,)
    assert obs[0][9] == 0.0  # the new episode's progress
    assert venv.get_attr("render_mode") == [None, None]
    assert venv.env_is_wrapped(object) == [False, False]
    venv.close()


def test_reset_options_reach_the_vector_env():
    venv = FlexPPMSB3VecEnv(
        num_envs=2, env_id="flexjax/FlexPPM-v1", scenario="random-smooth", scenario_pool=3
    )
    venv.set_options([{"scenario": 2}, {"scenario": 1}])
    venv.reset()
    assert np.asarray(venv.venv.state().scenario).tolist() == [2, 1]
    venv.reset()  # options apply to one reset only (SB3's convention)
    venv.set_options([{"scenario": 0}, {}])
    with pytest.raises(ValueError, match="every environment"):
        venv.reset()
    venv.set_options({"mode": 1})
    with pytest.raises(ValueError, match="unknown reset options"):
        venv.reset()
    venv.close()
