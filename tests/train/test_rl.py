"""`python -m train.rl`: quick PPO and TD3 runs write every file, a seed reproduces a run,
saved agents load and act as in training, resumption continues the step count, bad input
is refused by name."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")
pytest.importorskip("gymnasium")

from stable_baselines3 import PPO  # noqa: E402

from envs.functional import EnvConfig  # noqa: E402
from flexjax.trajectories import trajectory_hash  # noqa: E402
from train import rl as rl_command
from train.learners import sb3 as rl

RUN_FILES = (
    "model.zip",
    "vecnormalize.pkl",
    "best_model.zip",
    "best_vecnormalize.pkl",
    "config.json",
    "metrics.json",
    "evaluations.npz",
)


@pytest.fixture(scope="module")
def ppo_run(quick_ppo) -> Path:
    """The session's one quick PPO run, seed 0 (tests/conftest.py; read only)."""
    return quick_ppo


def _parameters(path: Path) -> dict[str, np.ndarray]:
    model = PPO.load(str(path), device="cpu")
    return {k: v.numpy().copy() for k, v in model.policy.state_dict().items()}


def _observations(n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(3)
    return (rng.normal(size=(n, 32)) * 0.05).astype(np.float32)


def test_quick_ppo_writes_every_file(ppo_run):
    for name in RUN_FILES:
        assert (ppo_run / name).is_file(), name
    checkpoints = sorted(p.name for p in (ppo_run / "checkpoints").iterdir())
    assert checkpoints == [
        "ppo_1024_steps.zip",
        "ppo_2048_steps.zip",
        "ppo_vecnormalize_1024_steps.pkl",
        "ppo_vecnormalize_2048_steps.pkl",
    ]
    assert list((ppo_run / "tb").rglob("events.out.tfevents.*"))
    assert not list(ppo_run.rglob("*.tmp")) and not list(ppo_run.rglob(".*tmp*"))

    config = json.loads((ppo_run / "config.json").read_text())
    assert config["algo"] == "ppo" and config["seed"] == 0 and config["quick"]
    assert config["timesteps"] == 2048 and config["n_envs"] == 4
    assert config["hyperparameters"]["policy_kwargs"]["log_std_init"] < -2
    assert set(config["versions"]) >= {"jax", "stable_baselines3", "torch", "flexjax"}
    metrics = json.loads((ppo_run / "metrics.json").read_text())
    assert metrics["timesteps"] == 2048 and metrics["eval_episodes"] == 2
    for key in (
        "final_mean_reward",
        "best_mean_reward",
        "zero_action_mean_reward",
        "train_wall_time_s",
        "steps_per_s",
    ):
        assert isinstance(metrics[key], float) and math.isfinite(metrics[key]), key
    assert metrics["best_mean_reward"] >= metrics["final_mean_reward"]
    assert -1.0 < metrics["zero_action_mean_reward"] < 0.0
    assert [e["timestep"] for e in metrics["evaluations"]] == [1024, 2048]


def test_env_kwargs_are_plain_and_pools_by_split(ppo_run):
    """Training episodes draw from the sampler's "train" split, evaluations from its
    "validation" split (the test split is the harness's; disjointness by content is
    tests/train/test_harness.py's), as recorded in config.json."""
    config = json.loads((ppo_run / "config.json").read_text())
    kwargs, held_out = config["env_kwargs"], config["eval_env_kwargs"]
    assert kwargs["scenario"] == "random-smooth" and held_out["scenario"] == "random-smooth"
    assert (kwargs["scenario_split"], kwargs["scenario_seed"]) == ("train", rl.TRAIN_POOL[1])
    assert (held_out["scenario_split"], held_out["scenario_seed"]) == (
        "validation",
        rl.VALIDATION_POOL[1],
    )
    assert config["train_pool"] == list(rl.TRAIN_POOL)
    assert config["validation_pool"] == list(rl.VALIDATION_POOL)
    assert kwargs["scenario_pool"] == 4 and held_out["scenario_pool"] == 2  # the quick profile
    assert kwargs["action_scale"] == 20.0 and kwargs["control_period"] == 1e-3
    train_pool = EnvConfig(**kwargs).trajectories()  # accepted as is
    eval_pool = EnvConfig(**held_out).trajectories()
    assert not {trajectory_hash(t) for t in train_pool} & {trajectory_hash(t) for t in eval_pool}
    assert rl.load_policy(ppo_run).env_kwargs == kwargs


def test_same_seed_same_run(ppo_run, tmp_path):
    # The repeat also shows a progress bar (pytest's stderr is no TTY): it must not crash
    # nor change the result.
    again = rl.train("ppo", tmp_path / "again", quick=True, seed=0, progress=True)
    first, second = _parameters(ppo_run / "model.zip"), _parameters(again / "model.zip")
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
    m1 = json.loads((ppo_run / "metrics.json").read_text())
    m2 = json.loads((again / "metrics.json").read_text())
    assert m1["final_episode_rewards"] == m2["final_episode_rewards"]


def test_loaded_policy_acts_as_in_training(ppo_run):
    policy = rl.load_policy(ppo_run)
    assert policy.algo == "ppo" and policy.config["algo"] == "ppo"
    obs = _observations()
    action = policy.act(obs)
    assert action.shape == (6, 9) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1.0)
    np.testing.assert_array_equal(policy.act(obs), action)  # no statistics updates
    # One observation: torch's single-row product may round differently.
    np.testing.assert_allclose(policy.act(obs[0]), action[0], rtol=1e-5, atol=1e-8)

    # By hand: SB3's model on observations normalised with the saved statistics.
    with open(ppo_run / "vecnormalize.pkl", "rb") as f:
        stats = pickle.load(f)
    rms = stats.obs_rms
    normed = np.clip((obs - rms.mean) / np.sqrt(rms.var + stats.epsilon), -10, 10)
    expected, _ = PPO.load(str(ppo_run / "model.zip")).predict(
        normed.astype(np.float32), deterministic=True
    )
    np.testing.assert_allclose(action, np.clip(expected, -1, 1), rtol=1e-5, atol=1e-8)

    # On the held-out episodes it scores the final evaluation's returns.
    metrics = json.loads((ppo_run / "metrics.json").read_text())
    venv = rl._make_venv(2, policy.config["eval_env_kwargs"], held_out=True)
    obs, returns, done = venv.reset(), np.zeros(2), np.zeros(2, bool)
    while not done.all():
        obs, reward, dones, _ = venv.step(policy.act(obs))
        returns += np.where(done, 0.0, reward)
        done |= dones
    venv.close()
    np.testing.assert_allclose(returns, metrics["final_episode_rewards"], rtol=1e-5)

    best = rl.load_policy(ppo_run, "best_model")
    assert best.act(obs).shape == (2, 9)


def test_export_holds_only_the_agent(ppo_run, tmp_path):
    dest = rl.export_agent(ppo_run, tmp_path / "agents" / "ppo")
    assert sorted(p.name for p in dest.iterdir()) == sorted(rl.AGENT_FILES)
    assert sum(p.stat().st_size for p in dest.iterdir()) < 2_000_000
    obs = _observations()
    np.testing.assert_array_equal(rl.load_policy(dest).act(obs), rl.load_policy(ppo_run).act(obs))


def test_resume_continues_the_step_count(ppo_run, tmp_path):
    checkpoint = ppo_run / "checkpoints" / "ppo_1024_steps.zip"
    out = rl.train("ppo", tmp_path / "resumed", quick=True, resume=checkpoint, timesteps=3072)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["timesteps"] == 3072 and metrics["trained_timesteps"] == 2048
    assert PPO.load(str(out / "model.zip")).num_timesteps == 3072
    assert json.loads((out / "config.json").read_text())["resumed_from"] == str(checkpoint)
    assert (out / "checkpoints" / "ppo_3072_steps.zip").exists()
    # The checkpoint's normalisation statistics went on accumulating.
    with open(ppo_run / "checkpoints" / "ppo_vecnormalize_1024_steps.pkl", "rb") as f:
        before = pickle.load(f).obs_rms.count
    with open(out / "vecnormalize.pkl", "rb") as f:
        after = pickle.load(f).obs_rms.count
    assert after == pytest.approx(before + 4 + 2048)  # its first reset (4 envs), 2048 steps
    # A finished run directory resumes too (from its model.zip).
    again = rl.train("ppo", tmp_path / "from_dir", quick=True, resume=ppo_run, timesteps=3072)
    assert json.loads((again / "metrics.json").read_text())["trained_timesteps"] == 1024


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_quick_off_policy_writes_every_file(algo, tmp_path, monkeypatch):
    # Without tqdm/rich the progress request is ignored instead of raising.
    monkeypatch.setattr(rl, "_progress_available", lambda: False)
    run = rl.train(algo, tmp_path / algo, quick=True, seed=0, progress=True)
    for name in (*RUN_FILES, "replay_buffer.pkl"):
        assert (run / name).is_file(), name
    buffers = list((run / "checkpoints").glob(f"{algo}_replay_buffer_*_steps.pkl"))
    assert [p.name for p in buffers] == [f"{algo}_replay_buffer_1024_steps.pkl"]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["timesteps"] == 1024 and math.isfinite(metrics["final_mean_reward"])
    action = rl.load_policy(run).act(_observations())
    assert action.shape == (6, 9) and np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"algo": "dqn"}, ValueError, "'dqn'"),
        ({"timesteps": -5}, ValueError, "-5"),
        ({"timesteps": 0}, ValueError, "timesteps"),
        ({"n_envs": 0}, ValueError, "n_envs"),
        ({"seed": -1}, ValueError, "-1"),
        ({"resume": "/nonexistent/run"}, FileNotFoundError, "/nonexistent/run"),
    ],
)
def test_bad_input_is_named(kwargs, error, match, tmp_path):
    with pytest.raises(error, match=match):
        rl.train(out=tmp_path / "bad", quick=True, **kwargs)


def test_resume_of_another_algo_is_refused(ppo_run, tmp_path):
    with pytest.raises(ValueError, match="'ppo'.*not 'sac'"):
        rl.train("sac", tmp_path / "bad", quick=True, resume=ppo_run)
    with pytest.raises(ValueError, match="'final'"):
        rl.load_policy(ppo_run, "final")


def test_cli_refuses_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        rl_command.main(["--algo", "dqn"])
    assert exit_info.value.code == 2 and "'dqn'" in capsys.readouterr().err
    assert rl_command.main(["--quick", "--timesteps", "-3", "--out", str(tmp_path / "x")]) == 2
    assert "-3" in capsys.readouterr().err
