"""EMC (or IMSC, or the modal weighting) tuned by gradient descent through whole
trajectories: the run's `Profile` sizes, the training, validation and test batches from
the sampler's splits (MODEL.md §5's plant spread), `tune_gains` (`flexjax.tuning`),
`tune_emc` at a suite's conditions for the benchmark, and the held-out table."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from matplotlib.figure import Figure

import flexjax as fj
from flexjax.control import modal_feedback, modal_filter_matrix
from flexjax.control.emc import imsc_gains
from flexjax.metrics import METRIC_KEYS
from flexjax.presets import SIMULATION_WEIGHTING, paper_simulation_emc
from flexjax.randomize import PlantSpread, draw_many
from flexjax.trajectories import TrajectoryMix, check_disjoint, sample_trajectories
from flexjax.tuning import (
    EMCTuning,
    InitialDisturbance,
    OptimizerConfig,
    build_batch,
    make_loss,
    optimize,
    shard_batch,
)

from ..files import finite_value
from ..harness import Classical, HarnessConfig, MemberSet, Suite
from ..harness import evaluate as harness_evaluate

CONTROLLER_NAMES = ("paper_emc", "imsc", "tuned_emc")
TABLE_KEYS = ("loss", *METRIC_KEYS)


@dataclasses.dataclass(frozen=True)
class Profile:
    """Sizes of one run: scenarios × plant draws per set, horizon, optimizer."""

    horizon_s: float
    rest_s: float
    train_scenarios: int
    train_plants: int
    validation_scenarios: int
    validation_plants: int
    test_scenarios: int
    test_plants: int
    steps: int
    learning_rate: float
    eval_every: int
    patience: int
    checkpoint_every: int | None


PROFILES = {
    "default": Profile(
        horizon_s=1.3,
        rest_s=0.3,
        train_scenarios=12,
        train_plants=2,
        validation_scenarios=6,
        validation_plants=2,
        test_scenarios=8,
        test_plants=2,
        steps=50,
        learning_rate=0.1,
        eval_every=5,
        patience=4,
        checkpoint_every=50,
    ),
    "quick": Profile(
        horizon_s=0.5,
        rest_s=0.2,
        train_scenarios=4,
        train_plants=1,
        validation_scenarios=2,
        validation_plants=1,
        test_scenarios=3,
        test_plants=1,
        steps=6,
        learning_rate=0.1,
        eval_every=2,
        patience=2,
        checkpoint_every=50,
    ),
}


# --------------------------------------------------------------------------- setup


@dataclasses.dataclass
class Problem:
    """Everything a run needs, built once."""

    params: Any  # PlantParams
    constants: Any  # ModelConstants, nominal
    paper_emc: Any  # ModalGains
    paper_ratios: np.ndarray  # (3, r_ctrl)
    imsc: Any  # ModalGains
    batches: dict[str, Any]  # "train", "validation", "test" → RobustBatch
    members: dict[str, list]  # same keys → list[Member]
    trajectories: dict[str, list]  # same keys → trajectories
    hashes: dict[str, list[str]]  # same keys → trajectory content hashes (disjoint)
    mix: Any  # TrajectoryMix
    spread: Any  # PlantSpread


def _sizes(profile: Profile) -> dict[str, tuple[int, int]]:
    """Split name → (trajectories, plant draws) of `profile`."""
    return {
        "train": (profile.train_scenarios, profile.train_plants),
        "validation": (profile.validation_scenarios, profile.validation_plants),
        "test": (profile.test_scenarios, profile.test_plants),
    }


def split_trajectories(profile: Profile, seed: int) -> dict[str, list]:
    """The trajectories of the training, validation and test sets of `profile`: draws of
    the sampler's split of that name with `seed` (`TrajectoryMix` with the profile's
    rest)."""

    mix = TrajectoryMix(rest_s=profile.rest_s)
    return {
        name: sample_trajectories(name, seed, n_trajectories, profile.horizon_s, mix)
        for name, (n_trajectories, _) in _sizes(profile).items()
    }


def build_batches(
    profile: Profile, seed: int, params: Any, constants: Any
) -> tuple[dict[str, Any], dict[str, list], dict[str, list], dict[str, list[str]]]:
    """The training, validation and test batches of `profile` for the plant `constants`
    (of `params`): the trajectories of `split_trajectories`, times plant draws of
    `flexjax.randomize` (MODEL.md §5's spread), half the members disturbed. Raises
    ValueError if two sets share a trajectory (content hashes)."""

    trajectories = split_trajectories(profile, seed)
    batches, members = {}, {}
    for index, (name, (_, n_plants)) in enumerate(_sizes(profile).items()):
        key = jax.random.fold_in(jax.random.key(seed), index)
        plants = draw_many(key, constants, n_plants, PlantSpread())
        batches[name], members[name] = build_batch(
            params.geometry, constants, trajectories[name], plants, seed * 3 + index,
            profile.horizon_s, InitialDisturbance(),
        )  # fmt: skip
    hashes = check_disjoint(trajectories)
    return batches, members, trajectories, hashes


def build_problem(profile: Profile, seed: int) -> Problem:
    """The nominal plant (the paper-simulation preset: 10 kHz, ideal velocity), the
    starting gains and the three batches."""

    params = fj.preset("paper-simulation")
    constants = fj.model_constants(params)
    r_ctrl = params.modal.r_ctrl
    motion = fj.sample_motion(fj.PaperCircle(), params.geometry, params.dt, params.substeps)
    paper_emc, ratios = paper_simulation_emc(constants, fj.rigid_drive(motion, constants), r_ctrl)
    imsc = imsc_gains(constants, r_ctrl, SIMULATION_WEIGHTING)
    batches, members, trajectories, hashes = build_batches(profile, seed, params, constants)
    return Problem(
        params, constants, paper_emc, np.asarray(ratios), imsc, batches, members, trajectories,
        hashes, TrajectoryMix(rest_s=profile.rest_s), PlantSpread(),
    )  # fmt: skip


def tune_gains(
    profile: Profile,
    batches: dict[str, Any],
    start: Any,
    parametrisation: Any,
    weights: Any,
    config: Any,
    mesh: Any = None,
    callback: Any = None,
):
    """Adam on the training batch's mean loss from the gains `start`, early stopping on
    the validation batch's (`flexjax.tuning.optimize`). Returns the tuned gains and the
    `OptimizationResult`."""

    loss = make_loss(parametrisation, start, weights, profile.checkpoint_every, mesh=mesh)
    train, validation = batches["train"], batches["validation"]
    if mesh is not None:
        train, validation = shard_batch(train, mesh), shard_batch(validation, mesh)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    forward = jax.jit(loss)
    result = optimize(
        lambda p: value_and_grad(p, train),
        parametrisation.init(start),
        config,
        validate=lambda p: forward(p, validation),
        callback=callback,
    )
    return parametrisation.gains(result.params, start), result


# --------------------------------------------------------------------------- evaluation


def held_out_suite(problem: Problem, weights: Any) -> Any:
    """The test batch as a `train.harness` suite of one set, "held_out" (its members
    start from their drawn disturbances), so that the one evaluator scores it."""

    params, batch = problem.params, problem.batches["test"]
    members = problem.members["test"]
    config = HarnessConfig(
        control_period=params.control_period, dt=params.dt, r_sim=params.modal.r_sim,
        saturation=params.v_saturation, r_ctrl=params.modal.r_ctrl, weights=weights,
    )  # fmt: skip
    trajectories = [problem.trajectories["test"][m.trajectory] for m in members]
    held_out = MemberSet(
        name="held_out",
        trajectories=trajectories,
        constants=batch.constants,
        perturbed=True,
        motion_end_s=np.asarray([m.motion_end_s for m in members]),
        n_samples=batch.n_samples,
        reset_keys=jax.random.split(jax.random.PRNGKey(0), batch.size),
        initial_state=batch.initial_state,
    )
    r_ctrl = params.modal.r_ctrl
    return Suite(
        config=config,
        params=params,
        nominal=problem.constants,
        sets=[held_out],
        drives={"held_out": batch.drive},
        modal_filter=np.asarray(modal_filter_matrix(problem.constants, r_ctrl)),
    )


def evaluate_held_out(controllers: dict[str, Any], suite: Any, mesh: Any = None) -> dict[str, dict]:
    """Metrics (MODEL.md §7) and `loss` of each controller (ModalGains) on the suite of
    `held_out_suite`, by `train.harness.evaluate` (references from "none" on the same
    members), summarised over the members (mean and KEY.std)."""

    candidates = {
        name: Classical(modal_feedback, gains, gains.init_state())
        for name, gains in controllers.items()
    }
    evaluation = harness_evaluate(suite, candidates, mesh=mesh)
    return {name: evaluation.summary(name, ("held_out",)) for name in controllers}


def _fmt(value: float | None) -> str:
    if value is None:
        return "—"
    if math.isinf(value):
        return "inf"
    return f"{value:.4g}"


def markdown_table(
    table: dict[str, dict[str, Any]], keys=TABLE_KEYS, tuned: str = "tuned_emc"
) -> str:
    """Rows: metric keys; columns: controllers, as mean ± std, then `tuned` vs paper EMC."""
    names = list(table)
    lines = [
        "| metric | " + " | ".join(names) + f" | {tuned} vs paper_emc |",
        "|---" * (len(names) + 2) + "|",
    ]
    for key in keys:
        cells = []
        for name in names:
            mean, std = table[name].get(key), table[name].get(f"{key}.std")
            cells.append(
                _fmt(mean) if std is None or mean is None else f"{_fmt(mean)} ± {_fmt(std)}"
            )
        a, b = table.get("paper_emc", {}).get(key), table.get(tuned, {}).get(key)
        change = "—"
        if a is not None and b is not None and math.isfinite(a) and math.isfinite(b) and a != 0:
            change = f"{100 * (b - a) / abs(a):+.1f} %"
        lines.append(f"| `{key}` | " + " | ".join(cells) + f" | {change} |")
    n = {name: (table[name]["n_runs"], table[name]["n_diverged"]) for name in names}
    lines.append("")
    lines.append(
        "held-out members (runs / diverged): "
        + ", ".join(f"{k} {r}/{d}" for k, (r, d) in n.items())
    )
    return "\n".join(lines)


def held_out_json(table: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """{"held_out": {NAME: {METRIC: value}}}: headline keys, their .std, n_runs, n_diverged."""
    keys = TABLE_KEYS
    out = {}
    for name, summary in table.items():
        row = {}
        for key in keys:
            row[key] = finite_value(summary.get(key))
            row[f"{key}.std"] = finite_value(summary.get(f"{key}.std"))
        row["n_runs"] = summary["n_runs"]
        row["n_diverged"] = summary["n_diverged"]
        out[name] = row
    return {"held_out": out}


def write_loss_curve(result, path: Path, title: str) -> Path:
    """Training loss per step, validation loss at its evaluations, rejected steps."""

    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    steps = [0] + [r.step for r in result.history if r.accepted]
    losses = [result.initial_loss] + [r.loss for r in result.history if r.accepted]
    ax.plot(steps, losses, "C0.-", lw=1, ms=3, label="training loss")
    val = [(0, result.initial_validation)] if result.initial_validation is not None else []
    val += [(r.step, r.validation) for r in result.history if r.validation is not None]
    if val:
        ax.plot(*zip(*val, strict=True), "C1o-", ms=4, label="validation loss")
    for r in result.rejected:
        ax.axvline(r.step, color="C3", lw=0.8, ls=":")
    if result.rejected:
        ax.plot([], [], color="C3", ls=":", label="rejected step (non-finite)")
    ax.axvline(
        result.best_step, color="k", lw=0.8, ls="--", label=f"best (step {result.best_step})"
    )
    ax.set_yscale("log")
    ax.set_xlabel("Adam step")
    ax.set_ylabel("loss (flexjax.objective, mean over batch)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


TUNING_SEED = 0  # of the sampler's train and validation splits (the harness draws the test split)


def tune_emc(
    suite: Any, start: Any, profile_name: str = "default", log: Callable[[str], None] = print
) -> tuple[Any, dict[str, Any]]:
    """EMC tuned from `start` (ModalGains at the suite's conditions) by `train.tune`'s
    tuning (`build_batches`, `tune_gains`): the profile's sizes, the sampler's training and
    validation splits with seed `TUNING_SEED`, MODEL.md §5's plant spread. Returns the
    gains and a JSON-able summary of the run."""

    profile = PROFILES[profile_name]
    batches, _, _, hashes = build_batches(profile, TUNING_SEED, suite.params, suite.nominal)
    config = OptimizerConfig(
        steps=profile.steps,
        learning_rate=profile.learning_rate,
        eval_every=profile.eval_every,
        patience=profile.patience,
    )
    log(
        f"tuning EMC ({profile_name} profile): {batches['train'].size} training members, "
        f"{batches['validation'].size} validation, {config.steps} steps"
    )
    t0 = time.perf_counter()
    parametrisation = EMCTuning()
    tuned, result = tune_gains(
        profile, batches, start, parametrisation, suite.config.weights, config
    )
    # Compute budget: control periods simulated by the gradient steps (forward; each also
    # runs the backward) and by the validation passes.
    periods = round(profile.horizon_s / suite.params.control_period)
    steps_done = len(result.history)
    validations = sum(r.validation is not None for r in result.history) + 1
    env_steps = periods * (
        steps_done * batches["train"].size + validations * batches["validation"].size
    )
    summary = {
        "profile": profile_name,
        "env_steps": env_steps,
        "seed": TUNING_SEED,
        "trajectory_hashes": {k: v for k, v in hashes.items() if k != "test"},
        **result.summary(),
        "seconds": time.perf_counter() - t0,
        "gains": parametrisation.describe(result.params),
    }
    log(
        f"  training loss {result.initial_loss:.4g} → {result.final_loss:.4g}, validation "
        f"{result.initial_validation:.4g} → {result.best_validation:.4g} "
        f"({summary['seconds']:.0f} s, {result.stopped})"
    )
    return tuned, summary
