"""Test configuration: float64 everywhere, and shared fixtures.

The library never enables x64 itself (MODEL.md §9); reference-quality tests need it, so it
is switched on here, at import, before any array is created.
"""

import jax

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

from flexjax import PlantParams, model_constants  # noqa: E402


@pytest.fixture(scope="session")
def params() -> PlantParams:
    """The default plant (MODEL.md §9)."""
    return PlantParams()


@pytest.fixture(scope="session")
def constants(params):
    """Model constants of the default plant, float64."""
    return model_constants(params)


# --------------------------------------------------------------------------- shared runs
# The expensive quick runs, each made once per session and read by every test (and
# notebook, through tests/test_notebooks.py) that needs it. Nothing may write into them:
# a test that derives a run (a resumption, an export) writes into its own tmp_path.


@pytest.fixture(scope="session")
def quick_ppo(tmp_path_factory):
    """The session's one quick PPO run: `train.learners.sb3.train("ppo", quick=True,
    seed=0)` (python -m train.rl --quick), at <tmp>/agents/ppo, so that <tmp>/agents is
    a valid `--agents` folder. Read by tests/train/test_rl.py, the quick benchmark
    (tests/train/conftest.py) and notebooks/03 (FLEXJAX_PPO_RUN)."""
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    pytest.importorskip("gymnasium")
    from train.learners.sb3 import train

    return train("ppo", tmp_path_factory.mktemp("quick") / "agents" / "ppo", quick=True, seed=0)


@pytest.fixture(scope="session")
def quick_reproduction(tmp_path_factory):
    """(out folder, JSON payload) of the session's one `python -m train.reproduce --quick
    --json out/table.json`. Read by tests/train/test_reproduce.py and notebooks/01
    (FLEXJAX_REPRODUCTION)."""
    pytest.importorskip("matplotlib")
    import json

    from train import reproduce

    out = tmp_path_factory.mktemp("reproduce")
    json_path = out / "table.json"
    assert reproduce.main(["--quick", "--out", str(out), "--json", str(json_path)]) == 0
    return out, json.loads(json_path.read_text())
