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
steps (patience 4), `checkpoint_every` = 50. `--quick`: 0.5 s scenarios, 4 / 2 / 3
rollouts, 6 steps (timings in docs/performance.md).

Writes the gains (`--out`, atomic JSON, `flexjax.gains_file`; load them with
`python -m flexjax.simulate --gains FILE`), `loss_curve.png` and `table.md` beside it,
and with `--json` the held-out table as {"held_out": {NAME: {METRIC: value}}} for NAME
in paper_emc, imsc, tuned_emc (tuned_imsc or tuned_weighting with `--parametrisation`)
and the metric keys of MODEL.md §7 (mean over the held-out members, spread as KEY.std)
plus `loss`. `train.learners.speed.bench_keys()` gives the tuning's speed keys.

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
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh
from tqdm import tqdm

import flexjax
from flexjax.gains_file import save_gains
from flexjax.objective import ObjectiveWeights
from flexjax.trajectories import describe_trajectory
from flexjax.tuning import EMCTuning, IMSCTuning, OptimizerConfig, WeightingTuning

from .files import write_text
from .harness import profiles
from .learners.emc import (
    PROFILES,
    Profile,
    build_problem,
    evaluate_held_out,
    held_out_json,
    held_out_suite,
    markdown_table,
    tune_gains,
    write_loss_curve,
)

DEFAULT_OUT = "results/tune/gains.json"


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

    devices = jax.devices()
    if devices_wanted and len(devices) != devices_wanted:
        raise ValueError(
            f"--devices {devices_wanted}: JAX runs with {len(devices)} device(s) "
            f"({devices[0].platform}); the flag must take effect before JAX starts its "
            "backend (run train.tune in a fresh process, on the CPU backend)"
        )
    return Mesh(np.array(devices), ("batch",)) if len(devices) > 1 else None


def _profile(args) -> Profile:
    profile = PROFILES[profiles.name(args.quick)]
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


def _progress(bar: Any, log: Callable, config: OptimizerConfig, rejected: list[str]) -> Callable:
    """The optimizer's per-step callback: the progress bar, and each rejected step's
    message (appended to `rejected` and shown)."""

    def progress(record: Any) -> None:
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

    return progress


def _configuration(
    argv: list[str] | None, args: argparse.Namespace, profile: Profile, problem: Any,
    n_devices: int, weights: ObjectiveWeights, config: OptimizerConfig, result: Any,
    table: dict,
) -> dict[str, Any]:  # fmt: skip
    """The gains file's record of how they were tuned."""
    return {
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
    bar = None if args.no_progress else tqdm(total=config.steps, desc="tuning", unit="step",
                                             file=sys.stderr)  # fmt: skip
    rejected: list[str] = []
    progress = _progress(bar, log, config, rejected)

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
    table = evaluate_held_out(controllers, held_out_suite(problem, weights), mesh)

    configuration = _configuration(argv, args, profile, problem, n_devices, weights, config,
                                   result, table)  # fmt: skip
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
    write_text(out.parent / "table.md", header + "\n" + text + "\n")
    print(header)
    print(text)
    if rejected:
        print("\nrejected steps:\n" + "\n".join(rejected))
    if args.json:
        write_text(
            Path(args.json), json.dumps(held_out_json(table), indent=1, allow_nan=False) + "\n"
        )
    print(
        f"\ngains → {path}; loss curve → {curve}; table → {out.parent / 'table.md'}; "
        f"runtime {elapsed:.1f} s (optimisation {tune_s:.1f} s), flexjax {flexjax.__version__}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
