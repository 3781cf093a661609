"""Learned controllers in the benchmark: several seeds per algorithm, two-level statistics,
learning curves and each method's compute budget (MODEL.md §7: "two levels for learned
controllers: seeds, then members; 'below' is judged on paired differences").

Agents live in `agents/<algo>/seed<k>/` (the files `python -m train.rl --export` writes);
a bare `agents/<algo>/model.zip` counts as one seed. A learned family's front point
averages each member's score over the seeds (its budget pools each member's v_rms over
the seeds), so that no seed is picked after the fact; its interval is the two-level
bootstrap (`two_level_interval`): resample the seeds, then within each drawn seed the
members, and take the mean.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from flexjax.metrics import BOOTSTRAP_RESAMPLES, CONFIDENCE, pooled_v_rms

from ..files import read_json

__all__ = [
    "compute_rows",
    "learning_curves",
    "seed_dirs",
    "seed_average",
    "two_level_difference",
    "two_level_interval",
]


def seed_dirs(root: Path, algo: str) -> list[Path]:
    """The run directories of `algo` under `root`: `root/algo/seed*/` in seed order, or
    `root/algo` itself when it holds one agent."""
    base = root / algo
    seeds = sorted(
        (p for p in base.glob("seed*") if (p / "model.zip").is_file()),
        key=lambda p: (0, int(p.name[4:]), "") if p.name[4:].isdigit() else (1, 0, p.name),
    )
    if seeds:
        return seeds
    return [base] if (base / "model.zip").is_file() else []


def seed_average(
    runs_by_seed: Sequence[Mapping[str, Sequence[Mapping[str, Any]]]],
) -> dict[str, list[dict[str, Any]]]:
    """Member metrics averaged over seeds (set → members): "score" and "loss_vib" the
    mean over the seeds, "v_rms" the root mean square, "v_peak" the maximum; a member
    that diverged under any seed is diverged (its first divergence is kept)."""
    out = {}
    for set_name in runs_by_seed[0]:
        members = []
        for b in range(len(runs_by_seed[0][set_name])):
            per_seed = [runs[set_name][b] for runs in runs_by_seed]
            bad = [m for m in per_seed if m["diverged"]]
            if bad:
                members.append(dict(bad[0]))
                continue
            members.append({
                "diverged": False, "diverged_at_s": None, "diverged_reason": None,
                "score": float(np.mean([m["score"] for m in per_seed])),
                "loss_vib": float(np.mean([m["loss_vib"] for m in per_seed])),
                "v_rms": float(np.sqrt(np.mean([m["v_rms"] ** 2 for m in per_seed]))),
                "v_peak": float(max(m["v_peak"] for m in per_seed)),
            })  # fmt: skip
        out[set_name] = members
    return out


def two_level_interval(
    values: np.ndarray, seed: int = 0, level: float = CONFIDENCE,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
) -> tuple[float, float, float]:  # fmt: skip
    """(mean, low, high) of `values` (S seeds, B members): the percentile interval of the
    mean over resamples that draw S seeds with replacement and, within each drawn seed,
    B members with replacement. One seed: the members' bootstrap alone."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 2 or not x.size or not np.isfinite(x).all():
        raise ValueError(f"values must be a finite (seeds, members) array, got shape {x.shape}")
    n_seeds, n_members = x.shape
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, n_seeds, size=(n_resamples, n_seeds))
    members = rng.integers(0, n_members, size=(n_resamples, n_seeds, n_members))
    means = x[seeds[..., None], members].mean(axis=(1, 2))
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(x.mean()), float(low), float(high)


def two_level_difference(
    runs_by_seed: Sequence[Sequence[Mapping[str, Any]]],
    reference_scores: Callable[[float], np.ndarray | None],
    seed: int = 0,
) -> tuple[float, float, float] | None:
    """Paired differences of one set (seeds → members' metrics) against a reference
    envelope: each seed's members' scores minus `reference_scores(budget)` (the members'
    scores of the reference envelope at that seed's pooled budget, None outside its range),
    with the two-level interval; None if a seed diverged or lies outside the range."""

    rows = []
    for members in runs_by_seed:
        if any(m["diverged"] for m in members):
            return None
        ref = reference_scores(pooled_v_rms([m["v_rms"] for m in members]))
        if ref is None:
            return None
        rows.append(np.asarray([m["score"] for m in members]) - ref)
    return two_level_interval(np.stack(rows), seed)


def learning_curves(
    meta: Mapping[str, Sequence[Mapping[str, Any]]], path: Path, save_figure: Callable
) -> Path:
    """`learning_curves.png`: each seed's held-out evaluation loss (minus its return)
    over the zero action's on the same episodes (the validation pool; the loss includes
    the effort term, so it is the score's analogue, not the test score) against env steps
    and against wall-clock seconds. `meta`: algo → per seed {"metrics": metrics.json}."""

    fig = Figure(figsize=(10, 3.8))
    axes = fig.subplots(1, 2)
    for i, (algo, seeds) in enumerate(meta.items()):
        for k, entry in enumerate(seeds):
            metrics = entry.get("metrics") or {}
            zero = metrics.get("zero_action_mean_reward")
            evaluations = metrics.get("evaluations") or []
            if not zero or not evaluations:
                continue
            steps = [e["timestep"] for e in evaluations]
            relative = [e["mean_reward"] / zero for e in evaluations]
            label = algo if k == 0 else None
            axes[0].plot(steps, relative, "-", color=f"C{i}", alpha=0.7, label=label)
            walls = [e.get("wall_s") for e in evaluations]
            if all(w is not None for w in walls):
                axes[1].plot(walls, relative, "-", color=f"C{i}", alpha=0.7, label=label)
    axes[0].set_xlabel("env steps")
    axes[1].set_xlabel("wall-clock s (training, evaluations included)")
    for ax in axes:
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_ylabel("held-out loss / zero-action loss (lower is better)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    return path


def compute_rows(rl_meta: Mapping[str, Sequence[Mapping[str, Any]]], tuning: Mapping[str, Any]):
    """Each method's compute budget: wall-clock s, env steps, gradient steps (per seed or
    per effort). PPO's gradient steps are epochs × minibatches per rollout × rollouts;
    tuning's env steps count control periods simulated for the training batch."""
    rows = []
    for algo, seeds in rl_meta.items():
        for k, entry in enumerate(seeds):
            metrics, config = entry.get("metrics") or {}, entry.get("config") or {}
            hp = config.get("hyperparameters", {})
            steps = metrics.get("trained_timesteps") or metrics.get("timesteps")
            grad = None
            if algo == "ppo" and steps and hp.get("n_steps"):
                per_rollout = hp["n_steps"] * config.get("n_envs", 1)
                grad = int(hp["n_epochs"] * (per_rollout // hp["batch_size"])
                           * (steps // per_rollout))  # fmt: skip
            rows.append({"method": f"{algo} seed {k}", "wall_s": metrics.get("train_wall_time_s"),
                         "env_steps": steps, "gradient_steps": grad})  # fmt: skip
    for effort, summary in tuning.items():
        steps = summary.get("steps_done")
        rows.append({"method": f"tuned_emc effort {effort}", "wall_s": summary.get("seconds"),
                     "env_steps": summary.get("env_steps"), "gradient_steps": steps})  # fmt: skip
    return rows


def read_meta(path: Path) -> dict[str, Any]:
    """config.json and metrics.json of one run directory (None for one absent; an
    unreadable one raises `train.files.FileFormatError` naming it)."""
    out = {"path": str(path)}
    for name in ("config", "metrics"):
        file = path / f"{name}.json"
        out[name] = read_json(file, f"the agent's {name}") if file.is_file() else None
    return out
