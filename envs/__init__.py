"""Gymnasium environments on the flexjax plant.

`import envs` (in a checkout; `import flexjax.envs` where flexjax is installed from its
wheel, which ships this package as `flexjax.envs`) registers

- `flexjax/FlexPPM-v1`: three flexible links, all nine PZT sensor/actuator pairs;
- `flexjax/FlexPPMLink1-v1`: link 1 only (its three pairs), as the paper's experiment;

each with an `entry_point` (`envs.flex_ppm:FlexPPMEnv`, or `flexjax.envs.flex_ppm:...`
when installed: the ids name this package by the name it was imported under), a
`vector_entry_point` (`envs.vector:FlexPPMVectorEnv`) and `max_episode_steps` = the
default episode (the paper circle at 1 ms: 1301 steps). Modules of this package import
each other relatively, so that it works under either name. `envs.make(id, **kwargs)` is `gymnasium.make` with
`max_episode_steps` set to the episode length of `kwargs`. The functional JAX API is
`envs.functional`; policies are in `envs.policies`; the SB3 adapter is `envs.sb3`.
"""

from __future__ import annotations

from typing import Any

import gymnasium

__all__ = ["ENV_IDS", "make", "episode_steps"]

ENV_IDS = {"flexjax/FlexPPM-v1": (0, 1, 2), "flexjax/FlexPPMLink1-v1": (0,)}
DEFAULT_EPISODE_STEPS = 1301  # paper circle (1.001 s of motion + 0.3 s rest) at 1 ms


def _register() -> None:
    for env_id, links in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"{__name__}.flex_ppm:FlexPPMEnv",
            vector_entry_point=f"{__name__}.vector:FlexPPMVectorEnv",
            max_episode_steps=DEFAULT_EPISODE_STEPS,
            kwargs={"links": links},
        )


def episode_steps(env_id: str = "flexjax/FlexPPM-v1", **kwargs: Any) -> int:
    """Env steps of one episode of `env_id` configured by `kwargs`."""
    from .functional import EnvConfig

    spec_kwargs = dict(gymnasium.spec(env_id).kwargs)
    spec_kwargs.update(kwargs)
    return EnvConfig(**spec_kwargs).episode_steps()


def make(env_id: str = "flexjax/FlexPPM-v1", **kwargs: Any) -> gymnasium.Env:
    """`gymnasium.make(env_id, **kwargs)` with `max_episode_steps` matching the episode."""
    own = {k: v for k, v in kwargs.items() if k not in _MAKE_ARGS}
    kwargs.setdefault("max_episode_steps", episode_steps(env_id, **own))
    return gymnasium.make(env_id, **kwargs)


_MAKE_ARGS = ("render_mode", "max_episode_steps", "disable_env_checker", "autoreset")


_register()
