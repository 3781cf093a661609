"""Shared fixtures of the environment tests (x64 is on: tests/conftest.py).

Environments of one configuration share their compiled programs, so the fixtures below
compile each configuration once per session.
"""

from __future__ import annotations

import pytest

try:
    import gymnasium
except ImportError:  # the `envs` extra is not installed: skip these tests
    gymnasium = None
    collect_ignore_glob = ["test_*.py"]
else:
    import envs  # noqa: F401  (registers the ids)

ENV_IDS = ("flexjax/FlexPPM-v1", "flexjax/FlexPPMLink1-v1")

# A 30-step episode (20 ms move, 10 ms rest): fast enough to run through autoresets.
SHORT = {
    "scenario": "point-to-point",
    "scenario_options": {"move_time": 0.02, "rest": 0.01},
}


@pytest.fixture(scope="session")
def env():
    """The default FlexPPM-v1 (through gymnasium.make)."""
    e = gymnasium.make("flexjax/FlexPPM-v1")
    yield e
    e.close()


@pytest.fixture(scope="session")
def short_env():
    import envs

    e = envs.make("flexjax/FlexPPM-v1", **SHORT)
    yield e
    e.close()
