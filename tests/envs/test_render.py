"""rgb_array rendering of the manipulator."""

from __future__ import annotations

import numpy as np

import envs
from tests.envs.conftest import SHORT


def test_rgb_array_frames_show_the_deflection():
    env = envs.make("flexjax/FlexPPM-v1", render_mode="rgb_array", **SHORT)
    env.reset(seed=0)
    rest = env.render()
    assert rest.dtype == np.uint8 and rest.ndim == 3 and rest.shape[2] == 3
    assert len(np.unique(rest.reshape(-1, 3), axis=0)) > 4  # guides, links, platform …
    for _ in range(15):
        env.step(np.ones(9, np.float32))
    moved = env.render()
    assert moved.shape == rest.shape and np.any(moved != rest)
    env.close()


def test_vector_env_renders_every_environment():
    from envs.vector import FlexPPMVectorEnv

    venv = FlexPPMVectorEnv(2, render_mode="rgb_array", **SHORT)
    venv.reset(seed=0)
    venv.step(np.ones((2, 9), np.float32))
    frames = venv.render()
    assert len(frames) == 2 and frames[0].dtype == np.uint8
