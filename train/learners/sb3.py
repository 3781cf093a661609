"""Train Stable-Baselines3 agents (PPO, SAC, TD3) on `flexjax/FlexPPM-v1`.

    python -m train.rl [--algo ppo|sac|td3] [--out DIR] [--quick] [--seed 0]
                       [--timesteps N] [--n-envs N] [--resume PATH] [--export DIR]
                       [--progress | --no-progress]

The agents act on all three links (9 PZT actuators, action × 20 V) from the 32-value
observation, through the native vector environment and its SB3 adapter
(`envs.sb3.FlexPPMSB3VecEnv`). Training episodes draw from a pool of random-smooth
trajectories of the sampler's "train" split (`TRAIN_POOL`); the `EvalCallback` scores
the deterministic policy on a pool of its "validation" split (`VALIDATION_POOL`), one
episode per pool member. Rewards are normalised by `VecNormalize` (observations too);
evaluations report raw returns. The hyperparameters (`PROFILES`) and the measurements
behind them are in `docs/rl.md`.

Run directory (`--out`, default `results/rl/<algo>/`): `model.zip` (final),
`vecnormalize.pkl`, `best_model.zip` and `best_vecnormalize.pkl` (best evaluation, with
the statistics it was scored with), `config.json` (algo, seed, timesteps, profile,
hyperparameters, the env kwargs, versions), `metrics.json` (final and best held-out mean
return, the zero-action return on the same episodes, wall time, steps/s),
`evaluations.npz`, `checkpoints/`, `tb/` (TensorBoard) and, off-policy,
`replay_buffer.pkl`. JSON files are written atomically. `--export DIR` copies the files
an agent needs (`AGENT_FILES`) to DIR, e.g. `agents/ppo/`. `--resume PATH` (a run
directory or a checkpoint `.zip`) continues that run up to `--timesteps` in total.

Python API: `train(...) -> run dir`; `load_policy(run_dir, which) -> LoadedPolicy` whose
`act(obs)` is the deterministic action with the saved observation normalisation, and
whose `env_kwargs` are the training env's `FlexPPMEnv` kwargs.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import pickle
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium
import jax
import numpy as np
import stable_baselines3
import torch
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
)
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize, sync_envs_normalization

from flexjax import __version__ as flexjax_version

from ..environments import IN_FLEXJAX
from ..files import atomic_write, read_json, write_json
from ..harness import profiles

if IN_FLEXJAX:  # the SB3 adapter by the environments' name in this install (environments.py)
    from flexjax.envs.sb3 import FlexPPMSB3VecEnv
else:
    from envs.sb3 import FlexPPMSB3VecEnv

ENV_ID = "flexjax/FlexPPM-v1"
ALGOS = ("ppo", "sac", "td3")
TRAIN_POOL = ("train", 0)  # (scenario_split, scenario_seed) of the training pool
VALIDATION_POOL = ("validation", 0)  # those of the EvalCallback's held-out pool
DEFAULT_OUT = "results/rl"
AGENT_FILES = (
    "model.zip",
    "vecnormalize.pkl",
    "best_model.zip",
    "best_vecnormalize.pkl",
    "config.json",
    "metrics.json",
)
# The plant and sensing chain the agents train on (FlexPPMEnv's defaults, written out so
# config.json records them even if the env's defaults change).
PLANT_KWARGS: dict[str, Any] = {
    "control_period": 1e-3,
    "dt": 1e-4,
    "r_sim": 5,
    "saturation": 150.0,
    "action_scale": 20.0,
    "sensor_noise": 0.0,
    "history": 3,
}
# Mild per-episode plant spread of `--randomize` (relative, uniform).
RANDOMIZE = {"frequency": 0.05, "damping": 0.2, "sensor_gain": 0.05, "actuator_gain": 0.05}
INITIAL_ACTION_STD = 0.05  # 1 V (EMC needs under half a volt; 20 V would shake the links)
EPISODE_STEPS = 1300  # random-smooth: 1.0 s of motion + 0.3 s of rest at 1 ms


@dataclasses.dataclass(frozen=True)
class Profile:
    """Sizes of one run: environments, steps, scenario pools, callback periods (env
    steps, all environments together) and the algorithm's keyword arguments."""

    n_envs: int
    timesteps: int
    train_pool: int
    eval_pool: int
    eval_freq: int
    checkpoint_freq: int
    hyperparameters: dict[str, Any]


_PPO = {
    # One whole episode per environment per rollout (see the module docstring).
    "n_steps": EPISODE_STEPS,
    "batch_size": EPISODE_STEPS,
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "lr_schedule": "linear",
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "policy_kwargs": {
        "log_std_init": math.log(INITIAL_ACTION_STD),
        "net_arch": {"pi": [64, 64], "vf": [64, 64]},
    },
}
_OFF_POLICY = {
    "buffer_size": 200_000,
    "learning_starts": 0,  # SB3's warm-up acts uniformly in [-1, 1]: ±20 V noise
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 2,
    "policy_kwargs": {"net_arch": [128, 128]},
}
# SAC's target entropy: that of the initial policy (a Gaussian of std INITIAL_ACTION_STD
# per action), so the tuned temperature keeps exploration about that small.
_SAC = {
    **_OFF_POLICY,
    "learning_rate": 3e-4,
    "ent_coef": "auto_0.01",
    "target_entropy": round(
        9 * (0.5 * math.log(2 * math.pi * math.e) + math.log(INITIAL_ACTION_STD)), 3
    ),
}
_TD3 = {
    **_OFF_POLICY,
    "learning_rate": 3e-4,
    "policy_delay": 2,
    "target_policy_noise": 0.05,
    "target_noise_clip": 0.1,
    "action_noise_sigma": INITIAL_ACTION_STD,
}
_QUICK_OFF_POLICY = {
    "buffer_size": 10_000,
    "batch_size": 64,
    "gradient_steps": 1,
}

PROFILES: dict[tuple[str, str], Profile] = {
    ("ppo", profiles.DEFAULT): Profile(16, 60 * 16 * EPISODE_STEPS, 64, 16, 104_000, 416_000, _PPO),
    ("sac", profiles.DEFAULT): Profile(8, 150_000, 64, 16, 25_000, 50_000, _SAC),
    ("td3", profiles.DEFAULT): Profile(8, 150_000, 64, 16, 25_000, 50_000, _TD3),
    ("ppo", profiles.QUICK): Profile(
        4, 2_048, 4, 2, 1_024, 1_024, {**_PPO, "n_steps": 256, "batch_size": 256, "n_epochs": 2}
    ),
    ("sac", profiles.QUICK): Profile(4, 1_024, 4, 2, 1_024, 512, {**_SAC, **_QUICK_OFF_POLICY}),
    ("td3", profiles.QUICK): Profile(4, 1_024, 4, 2, 1_024, 512, {**_TD3, **_QUICK_OFF_POLICY}),
}


def env_kwargs_for(pool: int, split: tuple[str, int], randomize: bool = False) -> dict[str, Any]:
    """`FlexPPMEnv` kwargs of a random-smooth pool of `pool` trajectories of the sampler's
    `split` = (split name, seed) (plant as `PLANT_KWARGS`)."""
    return {
        "scenario": "random-smooth",
        "scenario_split": split[0],
        "scenario_seed": split[1],
        "scenario_pool": pool,
        "randomize": dict(RANDOMIZE) if randomize else None,
        **PLANT_KWARGS,
    }


# --------------------------------------------------------------------------- environments


def _adapter() -> type:

    class HeldOutVecEnv(FlexPPMSB3VecEnv):
        """Environment i starts pool member i % pool at every `reset()`, so evaluations
        (one episode per environment) always score the same episodes."""

        def reset(self) -> np.ndarray:
            super().reset()  # applies pending seeds
            members = np.arange(self.num_envs) % self.venv.params.pool.n_scenarios
            obs, _ = self.venv.reset(options={"scenario": members})
            return obs

    return HeldOutVecEnv


def _make_venv(n_envs: int, env_kwargs: dict[str, Any], held_out: bool) -> Any:

    cls = _adapter() if held_out else FlexPPMSB3VecEnv
    # VecMonitor below VecNormalize: episode returns are logged in raw reward units.
    return VecMonitor(cls(num_envs=n_envs, env_id=ENV_ID, **env_kwargs))


class _ZeroAgent:
    """The no-control policy with SB3's `predict` signature (for `evaluate_policy`)."""

    def __init__(self, n_actions: int):
        self.n_actions = n_actions

    def predict(
        self,
        obs: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        return np.zeros((len(obs), self.n_actions), np.float32), None


def _evaluate(agent: Any, eval_env: Any, episodes: int) -> list[float]:

    rewards, _ = evaluate_policy(
        agent,
        eval_env,
        n_eval_episodes=episodes,
        deterministic=True,
        return_episode_rewards=True,
        warn=False,
    )
    return [float(r) for r in rewards]


# ------------------------------------------------------------------------------ callbacks


def _callbacks(
    out: Path, algo: str, profile: Profile, n_envs: int, eval_env: Any, best_so_far: float
) -> tuple[list[Any], Any]:

    class SaveBestStats(BaseCallback):
        """On a new best evaluation: the VecNormalize statistics it was scored with."""

        def __init__(self) -> None:
            super().__init__()
            self.best_timestep: int | None = None

        def _on_step(self) -> bool:
            self.best_timestep = int(self.model.num_timesteps)
            stats = self.model.get_vec_normalize_env()
            if stats is not None:
                atomic_write(out / "best_vecnormalize.pkl", stats.save)
            return True

    class Checkpoints(CheckpointCallback):
        """`CheckpointCallback` that keeps only the newest replay buffer (~50 MB each)."""

        def _on_step(self) -> bool:
            saving = self.n_calls % self.save_freq == 0
            result = super()._on_step()
            if saving and self.save_replay_buffer:
                newest = Path(self._checkpoint_path("replay_buffer_", extension="pkl"))
                for old in newest.parent.glob(f"{self.name_prefix}_replay_buffer_*_steps.pkl"):
                    if old != newest:
                        old.unlink()
            return result

    class EvalClock(BaseCallback):
        """After each evaluation: the wall-clock seconds since this callback's creation
        (just before learning starts; evaluations included), for learning curves."""

        def __init__(self) -> None:
            super().__init__()
            self.start = time.perf_counter()
            self.wall_s: list[float] = []

        def _on_step(self) -> bool:
            self.wall_s.append(time.perf_counter() - self.start)
            return True

    best_stats = SaveBestStats()
    clock = EvalClock()
    evaluation = EvalCallback(
        eval_env,
        n_eval_episodes=eval_env.num_envs,
        eval_freq=max(profile.eval_freq // n_envs, 1),
        best_model_save_path=str(out),
        log_path=str(out),
        deterministic=True,
        callback_on_new_best=best_stats,
        callback_after_eval=clock,
        verbose=0,
    )
    evaluation.clock = clock
    evaluation.best_mean_reward = best_so_far
    checkpoints = Checkpoints(
        save_freq=max(profile.checkpoint_freq // n_envs, 1),
        save_path=str(out / "checkpoints"),
        name_prefix=algo,
        save_replay_buffer=algo != "ppo",
        save_vecnormalize=True,
    )
    return [checkpoints, evaluation], (evaluation, best_stats)


# --------------------------------------------------------------------------------- models


def _algo_class(algo: str) -> type:

    return {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]


def _new_model(
    algo: str, venv: Any, hyperparameters: dict[str, Any], seed: int, tensorboard: str | None
) -> Any:

    own = ("action_noise_sigma", "lr_schedule")  # ours, not SB3 keyword arguments
    kwargs = {k: v for k, v in hyperparameters.items() if k not in own}
    kwargs["policy_kwargs"] = dict(kwargs.get("policy_kwargs") or {})
    if hyperparameters.get("lr_schedule", "constant") == "linear":
        kwargs["learning_rate"] = _Linear(kwargs["learning_rate"])
    if "action_noise_sigma" in hyperparameters:
        n = venv.action_space.shape[0]
        sigma = hyperparameters["action_noise_sigma"]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n), np.full(n, sigma))
    model = _algo_class(algo)(
        "MlpPolicy",
        venv,
        seed=seed,
        device="cpu",
        verbose=0,
        tensorboard_log=tensorboard,
        **kwargs,
    )
    if algo in ("sac", "td3"):
        # Near-zero initial actions (SB3's default output layer gives |a| ~ 0.3, 6 V).
        with torch.no_grad():
            actor = model.actor
            if algo == "td3":
                layer = [m for m in actor.mu if isinstance(m, torch.nn.Linear)][-1]
            else:
                layer = actor.mu
                actor.log_std.weight.mul_(0.01)
                actor.log_std.bias.fill_(math.log(INITIAL_ACTION_STD))
            layer.weight.mul_(0.01)
            layer.bias.zero_()
            if algo == "td3":
                model.actor_target.load_state_dict(actor.state_dict())
    return model


class _Linear:
    """Learning rate falling linearly to 0 over the run (SB3's progress_remaining 1 → 0;
    a resumed run goes on from where it stopped). SB3 saves it with cloudpickle: by
    reference to this class, or by value where the class was defined in `__main__` (the
    committed agents, trained when this code was the `train.rl` command). `load_policy`
    replaces it (inference needs no schedule), so a policy loads under any module name."""

    def __init__(self, initial: float):
        self.initial = initial

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * progress_remaining


# -------------------------------------------------------------------------------- helpers


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-serialisable: {value!r}")


def _save_model(model: Any, path: Path) -> None:
    # SB3 adds ".zip" only to names without a suffix; the temporary name has ".tmp".
    atomic_write(path, lambda tmp: model.save(tmp))


def _versions() -> dict[str, str]:

    return {
        "python": platform.python_version(),
        "flexjax": flexjax_version,
        "jax": jax.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }


def _progress_available() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("tqdm", "rich"))


def _check_algo(algo: Any) -> str:
    if not isinstance(algo, str) or algo.lower() not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; choose one of {ALGOS}")
    return algo.lower()


def _check_count(name: str, value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class _Resume:
    model: Path
    stats: Path | None
    replay: Path | None
    config: dict[str, Any] | None
    run_dir: Path | None


def _resolve_resume(path: str | Path, algo: str) -> _Resume:
    """The files of a run directory or checkpoint to resume; checks the algorithm."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"resume path {str(path)!r} does not exist")
    if path.is_dir():
        run_dir, model = path, path / "model.zip"
        stats, replay = path / "vecnormalize.pkl", path / "replay_buffer.pkl"
        if not model.exists():
            raise FileNotFoundError(f"resume path {str(path)!r} has no model.zip")
    else:
        model = path
        stem = path.name.removesuffix(".zip")
        if stem.endswith("_steps"):  # checkpoints/<algo>_<N>_steps.zip
            prefix, steps = stem.removesuffix("_steps").rsplit("_", 1)
            stats = path.with_name(f"{prefix}_vecnormalize_{steps}_steps.pkl")
            replay = path.with_name(f"{prefix}_replay_buffer_{steps}_steps.pkl")
            run_dir = path.parent.parent
        else:  # model.zip or best_model.zip of a run directory
            stats = path.with_name(f"{stem.removesuffix('model')}vecnormalize.pkl")
            replay = path.with_name("replay_buffer.pkl")
            run_dir = path.parent
    config_path = run_dir / "config.json"
    config = read_json(config_path, "the run's configuration") if config_path.exists() else None
    if config is not None and config.get("algo") != algo:
        raise ValueError(
            f"resume path {str(path)!r} holds a {config.get('algo')!r} run "
            f"({config_path}), not {algo!r}"
        )
    return _Resume(
        model,
        stats if stats.exists() else None,
        replay if replay.exists() else None,
        config,
        run_dir if config is not None else None,
    )


def _load_for_resume(algo: str, resume: _Resume, venv: Any, tensorboard: str | None) -> Any:
    try:
        model = _algo_class(algo).load(
            str(resume.model), env=venv, device="cpu", tensorboard_log=tensorboard
        )
    except Exception as error:  # SB3 raises assorted errors for a foreign zip
        raise ValueError(f"cannot load {str(resume.model)!r} as {algo!r}: {error}") from error
    if resume.replay is not None and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(str(resume.replay))
    return model


# ---------------------------------------------------------------------------------- train


def train(
    algo: str = "ppo",
    out: str | Path | None = None,
    *,
    quick: bool = False,
    seed: int = 0,
    timesteps: int | None = None,
    n_envs: int | None = None,
    resume: str | Path | None = None,
    progress: bool = False,
    randomize: bool = False,
) -> Path:
    """Train `algo` on FlexPPM-v1 (profile `PROFILES[algo, profiles.name(quick)]`) and write the run
    directory `out` (default results/rl/<algo>); returns it.

    `timesteps` is the run's total (a resumed run trains the difference), `n_envs` the
    training environments. `torch` is set to one thread (a reproducible CPU run); JAX's
    configuration is the caller's (float64 if x64 is enabled).
    """

    algo = _check_algo(algo)
    timesteps = _check_count("timesteps", timesteps)
    n_envs = _check_count("n_envs", n_envs)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer ≥ 0, got {seed!r}")
    seed = int(seed)
    resumed = _resolve_resume(resume, algo) if resume is not None else None
    out = Path(out) if out is not None else Path(DEFAULT_OUT) / algo
    profile = PROFILES[algo, profiles.name(quick)]
    n_envs = n_envs or profile.n_envs
    total = timesteps or profile.timesteps
    if resumed is not None and resumed.config is not None:
        env_kwargs = resumed.config["env_kwargs"]
        eval_kwargs = resumed.config["eval_env_kwargs"]
    else:
        env_kwargs = env_kwargs_for(profile.train_pool, TRAIN_POOL, randomize)
        eval_kwargs = env_kwargs_for(profile.eval_pool, VALIDATION_POOL, randomize)

    torch.set_num_threads(1)  # deterministic and polite on a shared 2-core machine
    set_random_seed(seed)
    out.mkdir(parents=True, exist_ok=True)
    if resumed is None:  # a fresh run: stale checkpoints would be mistaken for its own
        for old in (out / "checkpoints").glob(f"{algo}_*_steps.*"):
            old.unlink()
        for name in ("best_model.zip", "best_vecnormalize.pkl", "replay_buffer.pkl"):
            (out / name).unlink(missing_ok=True)
    tensorboard = str(out / "tb") if importlib.util.find_spec("tensorboard") else None
    if tensorboard is None:
        print("tensorboard is not installed: no TensorBoard logs", file=sys.stderr)

    start = time.perf_counter()
    gamma = profile.hyperparameters["gamma"]
    train_env, eval_env = _environments(n_envs, env_kwargs, eval_kwargs, gamma, seed, resumed)

    if resumed is not None:
        model = _load_for_resume(algo, resumed, train_env, tensorboard)
        model.set_random_seed(seed)
        hyperparameters = (resumed.config or {}).get("hyperparameters", profile.hyperparameters)
    else:
        model = _new_model(algo, train_env, profile.hyperparameters, seed, tensorboard)
        hyperparameters = profile.hyperparameters
    done = int(model.num_timesteps)
    if total <= done:
        raise ValueError(f"timesteps={total} is not beyond the resumed run's {done} steps")
    metrics_path = out / "metrics.json"
    previous = {}
    if resumed is not None and metrics_path.exists():
        previous = read_json(metrics_path, "the run's metrics")
    best_so_far = previous.get("best_mean_reward", -np.inf)
    callbacks, (evaluation, best_stats) = _callbacks(
        out, algo, profile, n_envs, eval_env, best_so_far
    )
    build_s = time.perf_counter() - start

    config = _run_config(algo, seed, quick, total, n_envs, hyperparameters, gamma, train_env,
                         eval_env, env_kwargs, eval_kwargs, profile, resumed)  # fmt: skip
    write_json(out / "config.json", config, indent=2, default=_jsonable)

    learn_start = time.perf_counter()
    model.learn(
        total_timesteps=total - done,
        callback=callbacks,
        tb_log_name=algo,
        reset_num_timesteps=resumed is None,
        progress_bar=bool(progress) and _progress_available(),
    )
    learn_s = time.perf_counter() - learn_start
    trained = int(model.num_timesteps) - done

    _save_model(model, out / "model.zip")
    atomic_write(out / "vecnormalize.pkl", train_env.save)
    if algo != "ppo":
        atomic_write(out / "replay_buffer.pkl", lambda tmp: _save_replay(model, tmp))

    # Final held-out score with the final statistics, and no control on the same episodes.
    sync_envs_normalization(train_env, eval_env)
    episodes = eval_env.num_envs
    final = _evaluate(model, eval_env, episodes)
    zero = _evaluate(_ZeroAgent(eval_env.action_space.shape[0]), eval_env, episodes)
    best, best_step = evaluation.best_mean_reward, best_stats.best_timestep
    if not (out / "best_model.zip").exists() or float(np.mean(final)) > best:
        _save_model(model, out / "best_model.zip")
        atomic_write(out / "best_vecnormalize.pkl", train_env.save)
        best, best_step = float(np.mean(final)), int(model.num_timesteps)
    elif best_step is None:  # the best evaluation came from before the resume
        best_step = previous.get("best_timestep")
    metrics = _run_metrics(algo, model, final, zero, episodes, best, best_step, evaluation,
                           previous, trained, learn_s, build_s, start)  # fmt: skip
    write_json(out / "metrics.json", metrics, indent=2, default=_jsonable)
    train_env.close()
    eval_env.close()
    return out


def _environments(
    n_envs: int, env_kwargs: dict, eval_kwargs: dict, gamma: float, seed: int, resumed: Any
) -> tuple[Any, Any]:
    """The normalised training environments (statistics of a resumed run read back) and
    the held-out evaluation environments (one episode each, statistics frozen)."""
    train_env = _make_venv(n_envs, env_kwargs, held_out=False)
    if resumed is not None and resumed.stats is not None:
        train_env = VecNormalize.load(str(resumed.stats), train_env)
        train_env.training = True
    else:
        train_env = VecNormalize(train_env, norm_obs=True, norm_reward=True, gamma=gamma)
    train_env.seed(seed)
    eval_env = _make_venv(eval_kwargs["scenario_pool"], eval_kwargs, held_out=True)
    eval_env = VecNormalize(eval_env, training=False, norm_obs=True, norm_reward=False)
    eval_env.seed(seed + 1)
    return train_env, eval_env


def _run_config(
    algo: str, seed: int, quick: bool, total: int, n_envs: int, hyperparameters: dict,
    gamma: float, train_env: Any, eval_env: Any, env_kwargs: dict, eval_kwargs: dict,
    profile: Profile, resumed: Any,
) -> dict[str, Any]:  # fmt: skip
    """The run's `config.json`: what reproduces it."""
    return {
        "algo": algo,
        "env_id": ENV_ID,
        "seed": seed,
        "quick": bool(quick),
        "timesteps": total,
        "n_envs": n_envs,
        "hyperparameters": hyperparameters,
        "vecnormalize": {
            "norm_obs": True,
            "norm_reward": True,
            "gamma": gamma,
            "clip_obs": float(train_env.clip_obs),
        },
        "env_kwargs": env_kwargs,
        "eval_env_kwargs": eval_kwargs,
        "eval_episodes": eval_env.num_envs,
        "eval_freq": profile.eval_freq,
        "checkpoint_freq": profile.checkpoint_freq,
        "train_pool": list(TRAIN_POOL),
        "validation_pool": list(VALIDATION_POOL),
        "resumed_from": str(resumed.model) if resumed is not None else None,
        "jax_x64": _jax_x64(),
        "torch_threads": torch.get_num_threads(),
        "versions": _versions(),
    }


def _run_metrics(
    algo: str, model: Any, final: list[float], zero: list[float], episodes: int, best: float,
    best_step: int | None, evaluation: Any, previous: dict, trained: int, learn_s: float,
    build_s: float, start: float,
) -> dict[str, Any]:  # fmt: skip
    """The run's `metrics.json`: final and best held-out returns against the zero action,
    the evaluation history (the resumed run's before it) and the wall-clock."""
    steps, results = evaluation.evaluations_timesteps, evaluation.evaluations_results
    walls = evaluation.clock.wall_s
    walls = walls if len(walls) == len(steps) else [None] * len(steps)
    history = [
        {"timestep": int(t), "mean_reward": float(np.mean(r)), "wall_s": w}
        for t, r, w in zip(steps, results, walls, strict=True)
    ]
    return {
        "algo": algo,
        "timesteps": int(model.num_timesteps),
        "final_mean_reward": float(np.mean(final)),
        "final_std_reward": float(np.std(final)),
        "final_episode_rewards": final,
        "best_mean_reward": float(best),
        "best_timestep": best_step,
        "zero_action_mean_reward": float(np.mean(zero)),
        "zero_action_episode_rewards": zero,
        "final_improvement_vs_zero": 1.0 - float(np.mean(final)) / float(np.mean(zero)),
        "eval_episodes": episodes,
        "evaluations": previous.get("evaluations", []) + history,
        "trained_timesteps": trained,
        "train_wall_time_s": learn_s,
        "steps_per_s": trained / learn_s,
        "build_s": build_s,
        "wall_time_s": time.perf_counter() - start,
    }


def _save_replay(model: Any, tmp: str) -> None:
    # SB3 appends ".pkl" to names without it, so write through a file object.
    with open(tmp, "wb") as f:
        pickle.dump(model.replay_buffer, f)


def _jax_x64() -> bool:

    return bool(jax.config.jax_enable_x64)


def export_agent(run_dir: str | Path, dest: str | Path) -> Path:
    """Copy the files an agent needs (`AGENT_FILES` present in `run_dir`) to `dest`."""
    run_dir, dest = Path(run_dir), Path(dest)
    if not (run_dir / "model.zip").exists():
        raise FileNotFoundError(f"{str(run_dir)!r} has no model.zip")
    dest.mkdir(parents=True, exist_ok=True)
    for name in AGENT_FILES:
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, dest / name)
    return dest


# ------------------------------------------------------------------------------ load/act


@dataclasses.dataclass
class LoadedPolicy:
    """A trained agent: `act(obs)` is its deterministic action, with the saved
    observation normalisation (statistics frozen)."""

    algo: str
    config: dict[str, Any]
    env_kwargs: dict[str, Any]
    model: Any = dataclasses.field(repr=False)
    normalizer: Any = dataclasses.field(repr=False, default=None)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(B, n_obs) observations → (B, n_act) float32 actions in [−1, 1]."""
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        if self.normalizer is not None:
            batch = self.normalizer.normalize_obs(batch)
        action, _ = self.model.predict(batch, deterministic=True)
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        return action[0] if single else action


def load_policy(run_dir: str | Path, which: str = "model") -> LoadedPolicy:
    """The agent saved in `run_dir` (or an exported agent directory): `which` is
    "model" (final) or "best_model" (best held-out evaluation). Raises FileNotFoundError
    for a missing file and `train.files.FileFormatError` naming an unreadable
    config.json."""
    if which not in ("model", "best_model"):
        raise ValueError(f"which must be 'model' or 'best_model', got {which!r}")
    run_dir = Path(run_dir)
    path = run_dir / f"{which}.zip"
    config_path = run_dir / "config.json"
    for required in (path, config_path):
        if not required.exists():
            raise FileNotFoundError(f"{str(required)!r} does not exist")
    config = read_json(config_path, "the agent's configuration", fields=("env_kwargs",))
    algo = _check_algo(config.get("algo"))
    # No schedule for inference: the saved one may name a module of another install.
    no_schedule = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    model = _algo_class(algo).load(str(path), device="cpu", custom_objects=no_schedule)
    stats = run_dir / ("best_vecnormalize.pkl" if which == "best_model" else "vecnormalize.pkl")
    normalizer = None
    if config.get("vecnormalize", {}).get("norm_obs"):
        if not stats.exists():
            raise FileNotFoundError(f"{str(stats)!r} (observation statistics) does not exist")
        with open(stats, "rb") as f:
            normalizer = pickle.load(f)  # a VecNormalize without its venv: stats only
        normalizer.training = False
    return LoadedPolicy(algo, config, dict(config["env_kwargs"]), model, normalizer)
