"""Tune EMC gains by gradient descent through whole closed-loop trajectories.

    python -m train.tune [--out results/tune/gains.json] [--json table.json] [--quick]
    python -m train.tune --devices 2           # force 2 host devices (sets XLA_FLAGS)

Starting from the paper-simulation EMC (MODEL.md §6: λ = 3.39e−3, ratios from the
uncontrolled paper circle), it tunes the mode-1 gains of each link and the EMC ratios
(`flexjax.tuning.EMCTuning`, log-parametrised) with Adam on the loss of
`flexjax.objective` (default `ObjectiveWeights`), averaged over a robust batch:

- trajectories: circle variants, random smooth trajectories and point-to-point moves
  (`flexjax.trajectories.TrajectoryMix`, the project's one sampler; never the paper
  circle itself, a test member only), half of the members starting from a random modal
  velocity (`flexjax.tuning.InitialDisturbance`);
- plant draws: MODEL.md §5's spread (`flexjax.randomize.PlantSpread`: ω and ζ per link
  and mode, sensor and actuator gains per patch); every member's forcing uses its own
  plant.

Training, validation (early stopping) and held-out test sets are the sampler's splits of
those names, disjoint by content (checked on the trajectories' hashes). The held-out
table comes from the project's one evaluator (`train.harness`). The controller always
uses the *nominal* plant's modal filter
and synthesizer and the "ideal" modal velocity (exact sensor rate, MODEL.md §6) — for
paper EMC, IMSC and tuned EMC alike, so the comparison is like for like; the RL benchmark
uses "estimated" velocity instead. Float64.

Default profile: 1.3 s scenarios (1.0 s of motion, 0.3 s rest); training 12 scenarios
× 2 plant draws = 24 rollouts, validation 6 × 2, held-out test 8 × 2; 50 Adam steps at
learning rate 0.1 (cosine decay to 0.01), gradient norm clipped at 1, validation every 5
steps (patience 4), `checkpoint_every` = 50. About a minute on 2 CPU cores. `--quick`: 0.5 s
scenarios, 4 / 2 / 3 rollouts, 6 steps (about 40 s).

Writes the gains (`--out`, atomic JSON, `flexjax.gains_file`; load them with
`python -m flexjax.simulate --gains FILE`), `loss_curve.png` and `table.md` beside it,
and with `--json` the held-out table as {"held_out": {NAME: {METRIC: value}}} for NAME
in paper_emc, imsc, tuned_emc (tuned_imsc or tuned_weighting with `--parametrisation`)
and the metric keys of MODEL.md §7 (mean over the held-out members, spread as KEY.std)
plus `loss`. `bench_keys()` gives the benchmark's tuning keys.

Devices: with more than one local device (`--devices N` forces N host devices, by
XLA_FLAGS set before JAX starts its backend) the training and validation losses, value
and gradient, run sharded over a `jax.sharding.Mesh` of all of them (`make_loss(...,
mesh=)`), so those batch sizes must be multiples of the device count (the held-out
evaluation pads its set to whole shards). The numbers agree with one device to round-off.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.metrics import METRIC_KEYS

__all__ = [
    "CONTROLLER_NAMES",
    "DEFAULT_OUT",
    "Profile",
    "PROFILES",
    "bench_keys",
    "build_batches",
    "build_parser",
    "build_problem",
    "evaluate",
    "held_out_suite",
    "main",
    "markdown_table",
    "split_trajectories",
    "tune_gains",
]

DEFAULT_OUT = "results/tune/gains.json"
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
    from flexjax.trajectories import TrajectoryMix, sample_trajectories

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
    from flexjax.randomize import PlantSpread, draw_many
    from flexjax.trajectories import check_disjoint
    from flexjax.tuning import InitialDisturbance, build_batch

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
    import flexjax as fj
    from flexjax.control.emc import imsc_gains
    from flexjax.presets import SIMULATION_WEIGHTING, paper_simulation_emc
    from flexjax.randomize import PlantSpread
    from flexjax.trajectories import TrajectoryMix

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
    from flexjax.tuning import make_loss, optimize, shard_batch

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
    from flexjax.control import modal_filter_matrix
    from train.harness import HarnessConfig, MemberSet, Suite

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


def evaluate(controllers: dict[str, Any], suite: Any, mesh: Any = None) -> dict[str, dict]:
    """Metrics (MODEL.md §7) and `loss` of each controller (ModalGains) on the suite of
    `held_out_suite`, by `train.harness.evaluate` (references from "none" on the same
    members), summarised over the members (mean and KEY.std)."""
    from flexjax.control import modal_feedback
    from train.harness import Classical
    from train.harness import evaluate as harness_evaluate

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


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value > 0 else "-inf" if value < 0 else "nan"
    return value


def held_out_json(table: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """{"held_out": {NAME: {METRIC: value}}}: headline keys, their .std, n_runs, n_diverged."""
    keys = TABLE_KEYS
    out = {}
    for name, summary in table.items():
        row = {}
        for key in keys:
            row[key] = _json_value(summary.get(key))
            row[f"{key}.std"] = _json_value(summary.get(f"{key}.std"))
        row["n_runs"] = summary["n_runs"]
        row["n_diverged"] = summary["n_diverged"]
        out[name] = row
    return {"held_out": out}


def write_loss_curve(result, path: Path, title: str) -> Path:
    """Training loss per step, validation loss at its evaluations, rejected steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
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
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of `python -m train.tune`."""
    p = argparse.ArgumentParser(prog="python -m train.tune", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=DEFAULT_OUT, help=f"tuned gains JSON (default {DEFAULT_OUT})")
    p.add_argument("--json", default=None, help="also write the held-out table as JSON here")
    p.add_argument("--quick", action="store_true", help="tiny profile for CI (< 60 s)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the sampler's train, validation and test splits and of the plant draws",
    )
    p.add_argument(
        "--parametrisation",
        choices=("emc", "imsc", "weighting"),
        default="emc",
        help="what is tuned (flexjax.tuning): EMC gains and ratios, all IMSC gains, or λ",
    )
    p.add_argument("--steps", type=int, default=None, help="Adam steps (profile default)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (profile default)")
    p.add_argument(
        "--schedule",
        choices=("constant", "cosine", "exponential", "warmup_cosine"),
        default="cosine",
        help="learning-rate schedule",
    )
    p.add_argument("--warmup", type=int, default=0, help="warm-up steps (warmup_cosine)")
    p.add_argument(
        "--clip", type=float, default=1.0, help="gradient global-norm clip (0: no clipping)"
    )
    p.add_argument("--optimizer", choices=("adam", "sgd"), default="adam")
    p.add_argument("--horizon", type=float, default=None, help="scenario length in s")
    p.add_argument("--train-scenarios", type=int, default=None)
    p.add_argument("--plants", type=int, default=None, help="plant draws per training scenario")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        help="control samples per rematerialised chunk in reverse mode (0: off; must divide "
        "the samples of the horizon)",
    )
    p.add_argument("--eval-every", type=int, default=None, help="steps between validations")
    p.add_argument("--patience", type=int, default=None, help="validations without improvement")
    p.add_argument(
        "--devices",
        type=int,
        default=0,
        help="force this many host devices (sets XLA_FLAGS; 0: use what JAX finds); the "
        "losses are sharded over all local devices when there are several",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _force_host_devices(n: int) -> None:
    """Ask XLA for `n` host devices. Effective only before JAX starts its backend (the
    first device query or computation; importing jax does not start it)."""
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _mesh(devices_wanted: int):
    """A 1-D "batch" mesh of every local device, or None with one device. Raises
    ValueError when `--devices` asked for a count JAX did not start with."""
    from jax.sharding import Mesh

    devices = jax.devices()
    if devices_wanted and len(devices) != devices_wanted:
        raise ValueError(
            f"--devices {devices_wanted}: JAX runs with {len(devices)} device(s) "
            f"({devices[0].platform}); the flag must take effect before JAX starts its "
            "backend (run train.tune in a fresh process, on the CPU backend)"
        )
    return Mesh(np.array(devices), ("batch",)) if len(devices) > 1 else None


def _profile(args) -> Profile:
    profile = PROFILES["quick" if args.quick else "default"]
    changes = {
        "steps": args.steps,
        "learning_rate": args.lr,
        "horizon_s": args.horizon,
        "train_scenarios": args.train_scenarios,
        "train_plants": args.plants,
        "eval_every": args.eval_every,
        "patience": args.patience,
    }
    profile = dataclasses.replace(profile, **{k: v for k, v in changes.items() if v is not None})
    if args.checkpoint_every is not None:
        profile = dataclasses.replace(profile, checkpoint_every=args.checkpoint_every or None)
    return profile


def _parametrisation(name: str, ratios: np.ndarray):
    from flexjax.tuning import EMCTuning, IMSCTuning, WeightingTuning

    if name == "emc":
        return EMCTuning()
    if name == "imsc":
        return IMSCTuning()
    return WeightingTuning(ratios=tuple(map(tuple, ratios.tolist())))


def _check_divisible(profile: Profile, n_devices: int) -> None:
    """The sharded losses need training and validation sizes that are multiples of the
    device count; raise ValueError naming the set, its size and the count otherwise."""
    sizes = {
        "training": (profile.train_scenarios * profile.train_plants, "--train-scenarios, --plants"),
        "validation": (profile.validation_scenarios * profile.validation_plants, "the profile"),
    }
    for name, (size, knobs) in sizes.items():
        if size % n_devices:
            raise ValueError(
                f"the {name} batch of {size} members is not a multiple of the {n_devices} "
                f"devices (change --devices or {knobs})"
            )


def main(argv: list[str] | None = None) -> int:
    """Tune, write the gains, the loss curve and the held-out table."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    if args.devices < 0:
        print(f"error: --devices must be ≥ 0, got {args.devices}", file=sys.stderr)
        return 2
    if args.devices:
        _force_host_devices(args.devices)
    # A script may set JAX's configuration; the library never does (MODEL.md §9).
    jax.config.update("jax_enable_x64", True)
    import flexjax
    from flexjax.gains_file import save_gains
    from flexjax.objective import ObjectiveWeights
    from flexjax.trajectories import describe_trajectory
    from flexjax.tuning import OptimizerConfig

    try:
        mesh = _mesh(args.devices)
        profile = _profile(args)
        _check_divisible(profile, 1 if mesh is None else mesh.size)
        config = OptimizerConfig(
            steps=profile.steps,
            optimizer=args.optimizer,
            learning_rate=profile.learning_rate,
            schedule=args.schedule,
            warmup_steps=args.warmup,
            clip_norm=args.clip or None,
            eval_every=profile.eval_every,
            patience=profile.patience,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    n_devices = 1 if mesh is None else mesh.size
    log(
        f"building scenarios ({'quick' if args.quick else 'default'} profile, "
        f"{n_devices} device(s)) ..."
    )
    problem = build_problem(profile, args.seed)
    weights = ObjectiveWeights()
    parametrisation = _parametrisation(args.parametrisation, problem.paper_ratios)
    start_gains = problem.paper_emc
    train, validation = problem.batches["train"], problem.batches["validation"]
    log(
        f"train {train.size} members × {train.n_samples} samples, validation "
        f"{validation.size}, test {problem.batches['test'].size}; compiling ..."
    )
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, desc="tuning", unit="step", file=sys.stderr)
    rejected: list[str] = []

    def progress(record) -> None:
        if not record.accepted:
            message = (
                f"step {record.step} rejected: {record.reason} "
                f"(update scale now {record.step_scale * config.backtrack:g})"
            )
            rejected.append(message)
            (bar.write if bar is not None else log)(message)
        if bar is not None:
            bar.update(1)
            post = {"loss": f"{record.loss:.4g}"}
            if record.validation is not None:
                post["val"] = f"{record.validation:.4g}"
            bar.set_postfix(post)

    tune_start = time.perf_counter()
    try:
        tuned, result = tune_gains(
            profile, problem.batches, start_gains, parametrisation, weights, config, mesh,
            progress,
        )  # fmt: skip
    except ValueError as error:
        if bar is not None:
            bar.close()
        print(f"error: {error}", file=sys.stderr)
        return 2
    tune_s = time.perf_counter() - tune_start
    if bar is not None:
        bar.close()
    log(
        f"stopped: {result.stopped}; best step {result.best_step}; training loss "
        f"{result.initial_loss:.5g} → {result.final_loss:.5g}; validation "
        f"{result.initial_validation:.5g} → {result.best_validation:.5g}; "
        f"{len(result.rejected)} rejected step(s); {tune_s:.1f} s"
    )

    log("evaluating on held-out scenarios ...")
    test = problem.batches["test"]
    tuned_name = f"tuned_{args.parametrisation}"  # tuned_emc by default
    controllers = {"paper_emc": problem.paper_emc, "imsc": problem.imsc, tuned_name: tuned}
    table = evaluate(controllers, held_out_suite(problem, weights), mesh)

    configuration = {
        "command": "python -m train.tune " + " ".join(argv if argv is not None else sys.argv[1:]),
        "profile": dataclasses.asdict(profile),
        "seed": args.seed,
        "splits": ["train", "validation", "test"],
        "trajectory_hashes": problem.hashes,
        "velocity": "ideal",
        "dtype": "float64",
        "devices": n_devices,
        "plant_preset": "paper-simulation",
        "plant_spread": dataclasses.asdict(problem.spread),
        "trajectory_mix": dataclasses.asdict(problem.mix),
        "train_trajectories": [describe_trajectory(t) for t in problem.trajectories["train"]],
        "objective": dataclasses.asdict(weights),
        "optimizer": dataclasses.asdict(config),
        "start": {"name": "paper_emc", "ratios": problem.paper_ratios.tolist()},
        "result": {**result.summary(), "held_out": held_out_json(table)["held_out"]},
    }
    path = save_gains(
        out,
        tuned,
        problem.constants,
        name=tuned_name,
        parametrisation=parametrisation.describe(result.params),
        configuration=configuration,
    )
    curve = write_loss_curve(
        result,
        out.parent / "loss_curve.png",
        f"train.tune ({'quick' if args.quick else 'default'}): {train.size} training members, "
        f"{validation.size} validation",
    )
    text = markdown_table(table, tuned=tuned_name)
    elapsed = time.perf_counter() - start
    header = (
        f"# Held-out comparison ({test.size} members: {len(problem.trajectories['test'])} "
        f"trajectories of the test split × {profile.test_plants} plant draws, seed "
        f"{args.seed}; ideal modal velocity, float64)\n"
    )
    (out.parent / "table.md").write_text(header + "\n" + text + "\n")
    print(header)
    print(text)
    if rejected:
        print("\nrejected steps:\n" + "\n".join(rejected))
    if args.json:
        json_path = Path(args.json)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(held_out_json(table), indent=1, allow_nan=False) + "\n")
    print(
        f"\ngains → {path}; loss curve → {curve}; table → {out.parent / 'table.md'}; "
        f"runtime {elapsed:.1f} s (optimisation {tune_s:.1f} s), flexjax {flexjax.__version__}"
    )
    return 0


# --------------------------------------------------------------------------- benchmark


def _bench_problem(horizon_s: float, batch: int, seed: int = 0):
    """The benchmark's robust batch: one paper-circle drive (shared, nominal forcing),
    `batch` plant draws and initial disturbances; EMC with the paper's ratios (22)."""
    import flexjax as fj
    from flexjax.control.emc import emc_gains
    from flexjax.plant import PlantState
    from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
    from flexjax.randomize import draw_many
    from flexjax.tuning import RobustBatch

    params = fj.PlantParams()
    constants = fj.model_constants(params)
    n_rev = max(5, math.ceil(5 * horizon_s))
    motion = fj.sample_motion(
        fj.PaperCircle(n_rev=n_rev, rest=0.0), params.geometry, params.dt, params.substeps
    )
    drive = fj.rigid_drive(motion, constants)
    n_steps = int(round(horizon_s / params.dt))
    drive = jax.tree.map(lambda x: x[:n_steps], drive)
    plants = draw_many(jax.random.key(seed), constants, batch)
    rng = np.random.default_rng(seed)
    q_dot = jnp.asarray(rng.normal(scale=1e-3, size=(batch, *constants.omega.shape)))
    state = PlantState(q=jnp.zeros_like(q_dot), q_dot=q_dot)
    gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)
    robust = RobustBatch(constants=plants, drive=drive, initial_state=state, shared_drive=True)
    return robust, gains


def _grad_over_forward(horizon_s: float, batch: int, checkpoint_every, repeats: int) -> dict:
    from flexjax.bench import best_time, compiled_memory_mb
    from flexjax.tuning import EMCTuning, make_loss

    robust, gains = _bench_problem(horizon_s, batch)
    parametrisation = EMCTuning()
    params = parametrisation.init(gains)
    loss = make_loss(parametrisation, gains, checkpoint_every=checkpoint_every)
    forward = jax.jit(loss)
    both = jax.jit(jax.value_and_grad(loss))
    compiled = both.lower(params, robust).compile()
    forward(params, robust).block_until_ready()
    jax.block_until_ready(compiled(params, robust))
    t_forward = best_time(forward, params, robust, repeats=repeats)
    t_both = best_time(compiled, params, robust, repeats=repeats)
    mb = compiled_memory_mb(compiled)
    return {"ratio": t_both / t_forward, "forward_s": t_forward, "both_s": t_both, "mem_mb": mb}


def bench_keys(quick: bool = False) -> dict:
    """The benchmark's tuning keys (float64 when x64 is enabled, else float32):

    - `tune_grad_over_forward`: value-and-grad of the batched closed-loop loss
      (`flexjax.tuning.batch_loss`, EMC parametrisation) over its forward time, 1 s
      horizon, batch 256 (64 with `quick`);
    - `tune_grad_over_forward_10s`, `tune_peak_mem_mb`: the same at a 10 s horizon (2 s
      with `quick`), and the memory of that compiled value-and-grad, by the method
      named in `tune_peak_mem_method` (XLA's memory analysis); without `quick` also
      `tune_peak_rss_mb`, the peak RSS of a fresh subprocess running it once.

    The batch: 256 plant draws (MODEL.md §5's spread) with random initial
    modal velocities, on one shared paper-circle drive; `checkpoint_every` = 50, the
    tuner's default. Best of 3 (1 with `quick`), both timings in this process.
    """
    batch = 64 if quick else 256
    repeats = 1 if quick else 3
    long_s = 2.0 if quick else 10.0
    checkpoint = PROFILES["default"].checkpoint_every
    short = _grad_over_forward(1.0, batch, checkpoint, repeats)
    long = _grad_over_forward(long_s, batch, checkpoint, repeats)
    rss = None if quick else _peak_rss_subprocess(long_s, batch, checkpoint)
    return {
        "tune_grad_over_forward": short["ratio"],
        "tune_forward_s": short["forward_s"],
        "tune_value_and_grad_s": short["both_s"],
        "tune_grad_over_forward_10s": long["ratio"],
        "tune_forward_10s_s": long["forward_s"],
        "tune_value_and_grad_10s_s": long["both_s"],
        "tune_peak_mem_mb": long["mem_mb"],
        "tune_peak_mem_method": (
            "XLA memory analysis of the compiled value-and-grad "
            "(jax.jit(f).lower(...).compile().memory_analysis(): arguments + outputs + "
            "temporaries − aliased)"
        ),
        "tune_peak_rss_mb": rss,
        "tune_peak_rss_method": (
            None
            if rss is None
            else "peak RSS of a fresh Python subprocess that builds the batch and runs one "
            "value-and-grad (includes the interpreter and JAX runtime)"
        ),
        "tune_batch_size": batch,
        "tune_long_horizon_s": long_s,
        "tune_checkpoint_every": checkpoint,
        "tune_dtype": str(jnp.result_type(float)),
    }


def _peak_rss_subprocess(horizon_s: float, batch: int, checkpoint_every) -> float:
    """Peak resident memory (MB) of a fresh Python that runs one value-and-grad."""
    x64 = bool(jax.config.jax_enable_x64)
    code = (
        f"import jax, resource; jax.config.update('jax_enable_x64', {x64})\n"
        "from train.tune import _bench_problem\n"
        "from flexjax.tuning import EMCTuning, make_loss\n"
        f"robust, gains = _bench_problem({horizon_s!r}, {batch!r})\n"
        "p = EMCTuning(); x = p.init(gains)\n"
        f"f = jax.jit(jax.value_and_grad(make_loss(p, gains, checkpoint_every={checkpoint_every!r})))\n"
        "jax.block_until_ready(f(x, robust))\n"
        # VmHWM, not ru_maxrss: Linux carries ru_maxrss across exec, so a child of a large
        # process (a long pytest run) would report its parent's peak.
        "import os, re\n"
        "status = open('/proc/self/status').read() if os.path.exists('/proc/self/status') else ''\n"
        "hwm = re.search(r'VmHWM:\\s+(\\d+) kB', status)\n"
        "print(int(hwm.group(1)) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    from flexjax.bench import fresh_python

    return float(fresh_python(code, "memory subprocess"))


if __name__ == "__main__":
    sys.exit(main())
