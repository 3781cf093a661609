"""Registration, spaces, episode length and bad constructor arguments."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import envs
from envs import functional as F
from tests.envs.conftest import ENV_IDS, SHORT


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_registered_with_entry_points_and_episode_length(env_id):
    spec = gymnasium.spec(env_id)
    assert spec.entry_point == "envs.flex_ppm:FlexPPMEnv"
    assert spec.vector_entry_point == "envs.vector:FlexPPMVectorEnv"
    env = gymnasium.make(env_id)
    # The registered limit is the default episode: the paper circle at 1 ms.
    assert spec.max_episode_steps == env.unwrapped.episode_steps == 1301
    n_links = 3 if env_id.endswith("FlexPPM-v1") else 1
    assert env.action_space.shape == (3 * n_links,)
    assert env.observation_space.shape == (3 * 3 * n_links + 5,)
    assert env.action_space.dtype == env.observation_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert np.all(np.isfinite(env.observation_space.low))
    assert np.all(np.isfinite(env.observation_space.high))
    env.close()


def test_make_vec_uses_the_native_vector_env():
    venv = gymnasium.make_vec(
        "flexjax/FlexPPMLink1-v1", num_envs=3, vectorization_mode="vector_entry_point"
    )
    from envs.vector import FlexPPMVectorEnv

    assert isinstance(venv.unwrapped, FlexPPMVectorEnv)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, 14) and obs.dtype == np.float32
    venv.close()


def test_make_helper_sets_max_episode_steps():
    env = envs.make("flexjax/FlexPPM-v1", **SHORT)
    assert env.spec.max_episode_steps == env.unwrapped.episode_steps == 30
    assert envs.episode_steps("flexjax/FlexPPM-v1", control_period=1e-4) == 13010
    env.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"control_period": 1.5e-4}, "whole multiple"),
        ({"control_period": 0.0}, "control_period"),
        ({"action_scale": 200.0}, "action_scale"),
        ({"action_scale": 50.0, "saturation": 40.0}, "action_scale"),
        ({"sensor_noise": -1.0}, "sensor_noise"),
        ({"r_sim": 0}, "r_sim"),
        ({"links": (0, 3)}, "links"),
        ({"links": ()}, "links"),
        ({"scenario": "figure-eight"}, "scenario"),
        ({"scenario_options": {"wobble": 1}}, "scenario_options"),
        ({"randomize": {"mass": 0.1}}, "randomise"),
        ({"randomize": {"frequency": 0.9}}, "frequency"),
        ({"reward_weights": {"effort": -1.0}}, "effort"),
        ({"history": 0}, "history"),
        ({"scenario_pool": 0}, "scenario_pool"),
    ],
)
def test_bad_constructor_arguments_raise_at_make(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gymnasium.make("flexjax/FlexPPM-v1", **kwargs)


def test_bad_render_mode_raises():
    from envs.flex_ppm import FlexPPMEnv

    with pytest.raises(ValueError, match="render_mode"):
        FlexPPMEnv(render_mode="human")


def test_unknown_keyword_raises_at_make():
    with pytest.raises(TypeError):
        gymnasium.make("flexjax/FlexPPM-v1", bogus=1)


def test_unreachable_trajectory_raises_at_make():
    from flexjax import UnreachableError

    far = {"start": [0.0, 0.0, 0.5236], "end": [0.3, 0.0, 0.5236]}
    with pytest.raises(UnreachableError):
        gymnasium.make("flexjax/FlexPPM-v1", scenario="point-to-point", scenario_options=far)


def test_observation_layout_covers_the_vector():
    params, _ = F.EnvConfig().build()
    layout = F.observation_layout(params)
    assert [s.stop - s.start for s in layout.values()] == [27, 2, 3]
    assert layout["accel"].stop == params.n_obs
