"""The main job: the benchmark's fronts across voltage budgets against the bound.

    python -m train.benchmark [--out results/benchmark] [--quick] [--agents agents]

One command, no flags needed. It

1. builds the test suite (`train.harness`: the paper circle, held-out random smooth and
   point-to-point moves, and a perturbed-plant set; 1 ms control period, "estimated"
   modal velocity from the sensors, the same sensor noise for all, float64) and checks
   its members against the frozen test set (`train.benchmark.testset`);
2. designs the classical controllers at those conditions (IMSC, paper EMC, paper EMC
   with ideal velocity, privileged) and reads the tuned EMC gains and the tuned FIR
   feedforward + EMC from the committed artefacts (`--retune`: tune again into `--out`);
3. loads the RL agents of `python -m train.rl` (`agents/<algo>/…`), or trains a short
   PPO run when there are none;
4. evaluates everything with the harness and adds the clipped rows (`*_clipped`: voltage
   clipped, member by member, to paper EMC's peak voltage);
5. solves (or reads) the bound of every set (MODEL.md §7), sweeps every family of
   `train.benchmark.registry` over its knob, checks every run above its member's floor,
   and writes into `--out`: `fronts.csv`, `fronts.png`, `table.md`, `table.csv`,
   `table_perturbed.csv`, `results.json`, `report.md` and the plots.

`--quick` is the CI profile: the quick set sizes (a prefix of every frozen set) and the
registry's quick knob grids, with the same committed artefacts.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..files import FileFormatError, write_text
from ..harness import HarnessConfig, Suite, evaluate, make_suite, profiles
from ..learners import fir_emc as tune_ff
from ..learners.sb3 import train
from . import compare, families, floor, fronts, learned, registry, robustness, testset
from .candidates import (
    _agent_dirs,
    check_artefact_unseen,
    check_test_members_unseen,
    classical_candidates,
    rl_candidates,
)
from .plots import _plots, _save_figure
from .report import _fmt, csv_text, markdown_table, report_text, summaries

# This command: train.benchmark in a checkout, flexjax.train.benchmark where installed.
COMMAND = f"python -m {__package__}"
DEFAULT_OUT = "results/benchmark"
DEFAULT_AGENTS = "agents"


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, (np.floating, np.integer)):
        return _json_ready(value.item())
    return value


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n")[0])
    p.add_argument("--out", default=DEFAULT_OUT, help="output folder (default %(default)s)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="CI profile: small sets, quick knob grids, the committed artefacts",
    )
    p.add_argument(
        "--agents", default=DEFAULT_AGENTS, help="folder of train.rl runs, <algo>/model.zip"
    )
    p.add_argument("--train-timesteps", type=int, default=None, help="short run when no agent")
    p.add_argument("--noise", type=float, default=0.005, help="sensor noise σ (V) for all (0: off)")
    p.add_argument("--seed", type=int, default=0, help="seed of the test split's members")
    p.add_argument("--devices", type=int, default=None, help="shard classical rollouts")
    p.add_argument("--no-tune", action="store_true", help="skip tuned EMC")
    p.add_argument(
        "--retune", action="store_true", help="tune EMC again instead of reading the artefact"
    )
    p.add_argument("--no-fronts", action="store_true", help="skip the bound and the fronts")
    p.add_argument(
        "--robustness", action="store_true",
        help="score against σ (0, 5, 20, 50 mV) and a one-sample delay (robustness.png)",
    )  # fmt: skip
    p.add_argument("--no-rl", action="store_true", help="skip the RL agents")
    p.add_argument("--no-plots", action="store_true")
    return p


def _log(*parts: Any) -> None:
    print(*parts, file=sys.stderr, flush=True)


def _tuned(
    args: argparse.Namespace, suite: Suite, paper_emc: Any, out: Path, log: Callable
) -> tuple[dict[float, Any], dict[str, Any] | None, dict[str, dict[float, Any]]]:
    """Tuned EMC (effort → candidate) with its tuning summaries, and the tuned FIR
    feedforward + EMC (family → effort → candidate), read from the committed artefacts;
    with `--retune` tuned again (the quick profile's sizes with `--quick`) and written to
    `--out`, never over the committed files."""
    if args.no_tune:
        return {}, None, {}
    profile = "quick" if args.quick and args.retune else "default"
    tuned_emc, tuning = families.tuned_candidates(
        suite, paper_emc, efforts=tuple(sorted(registry.family("tuned_emc").knobs(args.quick))),
        profile=profile, artefact=None if args.retune else families.tuned_path(testset.CURRENT),
        retune=args.retune, write=out / "tuned_emc.json", log=log,
    )  # fmt: skip
    tuned_ff: dict[str, dict[float, Any]] = {}
    if not args.no_fronts:
        committed = families.tuned_ff_path(testset.CURRENT)
        for preview in tune_ff.PREVIEWS:
            name = f"tuned_ff_emc_p{preview}"
            tuned_ff[name] = tune_ff.tuned_ff_emc_candidates(
                suite, preview, tuple(sorted(registry.family(name).knobs(args.quick))),
                artefact=None if args.retune else committed,
                retune=args.retune, write=out / "tuned_ff_emc.json", log=log,
            )  # fmt: skip
        check_artefact_unseen(suite, committed if not args.retune else out / "tuned_ff_emc.json")
    return tuned_emc, tuning, tuned_ff


def _agents(
    args: argparse.Namespace, out: Path, log: Callable
) -> tuple[dict[str, list[Any]], dict[str, list[Any]], bool]:
    """The RL agents' harness policies (algo → one per seed), their training metadata, and
    whether a short PPO run was trained here because `--agents` held none."""
    if args.no_rl:
        return {}, {}, False
    agents = _agent_dirs(Path(args.agents))
    trained_here = False
    if not agents:
        log(f"no agent in {args.agents}/: a short PPO training run ...")
        path = train(
            "ppo", out / "agents" / "ppo", quick=args.quick, timesteps=args.train_timesteps
        )
        agents, trained_here = {"ppo": [Path(path)]}, True
    seeds, rl_meta = rl_candidates(agents, log)
    return seeds, rl_meta, trained_here


def _clipped(
    suite: Suite, evaluation: Any, candidates: Mapping[str, Any], policies: Mapping[str, Any]
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Paper EMC's peak voltage per set and member (V), and the clipped candidates: each
    RL agent and tuned EMC held, member by member, to it."""
    vmatch = {
        name: np.asarray(
            [m["v_peak"] or suite.config.saturation for m in evaluation.runs["paper_emc"][name]]
        )
        for name in evaluation.runs["paper_emc"]
    }
    matched = {f"{algo}_clipped": dataclasses.replace(policy, voltage_limit=vmatch)
               for algo, policy in policies.items()}  # fmt: skip
    if "tuned_emc" in candidates:
        matched["tuned_emc_clipped"] = dataclasses.replace(
            candidates["tuned_emc"], voltage_limit=vmatch
        )
    return vmatch, matched


def _header(args: argparse.Namespace, argv: list[str] | None, suite: Suite) -> str:
    config = suite.config
    return (
        f"# RL vs EMC benchmark{' (quick profile)' if args.quick else ''}\n\n"
        f"Nominal sets: {', '.join(f'{s.name} ({s.size})' for s in suite.sets if not s.perturbed)}; "
        f"perturbed: {suite.set('perturbed').size if any(s.perturbed for s in suite.sets) else 0} "
        f"members. Control period {suite.params.control_period * 1e3:g} ms, estimated velocity "
        f"(low-pass {config.velocity_cutoff_hz():g} Hz), {suite.config.controlled_modes(suite.nominal)} "
        f"controlled modes, sensor noise σ = {config.sensor_noise:g} V, float64, test seed "
        f"{config.seed}. Clipped rows (`*_clipped`, a clip, not an equal budget): voltage clipped, member by member, to "
        f"paper EMC's peak voltage on that member. Command: "
        f"`{' '.join([COMMAND, *(argv if argv is not None else sys.argv[1:])])}`."
    )  # fmt: skip


def _report(
    args: argparse.Namespace,
    out: Path,
    header: str,
    suite: Suite,
    evaluation: Any,
    names: list[str],
    privileged: set[str],
    policies: Mapping[str, Any],
    rl_meta: Mapping[str, Any],
    tuning: dict[str, Any] | None,
    comparison: compare.Comparison | None,
    studied: Any,
) -> tuple[dict, dict, dict]:
    """Write the tables, the report and the plots; returns the nominal, perturbed and
    per-set summaries."""
    nominal_sets = tuple(s.name for s in suite.sets if not s.perturbed)
    table = summaries(evaluation, names, nominal_sets)
    perturbed = summaries(evaluation, names, ("perturbed",))
    per_set = {s.name: summaries(evaluation, names, (s.name,)) for s in suite.sets}
    write_text(out / "table.md", header + "\n\n" + markdown_table(table, privileged) + "\n")
    write_text(out / "table.csv", csv_text(table, privileged))
    write_text(out / "table_perturbed.csv", csv_text(perturbed, privileged))
    rl_names = list(policies)
    report = report_text(table, perturbed, privileged, rl_names, header)
    report += "\n## Loss per set\n\n| controller | " + " | ".join(per_set) + " |\n"
    report += "|---|" + "---|" * len(per_set) + "\n"
    for name in names:
        report += (
            f"| {name} | " + " | ".join(_fmt(per_set[s][name]["loss"]) for s in per_set) + " |\n"
        )
    set_names = [s.name for s in suite.sets]
    if rl_meta and not args.no_plots:
        learned.learning_curves(rl_meta, out / "learning_curves.png", _save_figure)
        report += "\n![learning curves](learning_curves.png)\n"
    report += "\n## Compute budget\n\n| method | wall-clock (s) | env steps | gradient steps |\n"
    report += "|---|---|---|---|\n"
    for row in learned.compute_rows(rl_meta, tuning or {}):
        report += (f"| {row['method']} | {_fmt(row['wall_s'])} | {_fmt(row['env_steps'])} | "
                   f"{_fmt(row['gradient_steps'])} |\n")  # fmt: skip
    if comparison is not None:
        report += "\n" + compare.report_section(comparison, set_names)
        saver = None if args.no_plots else _save_figure
        written = compare.write_outputs(out, comparison, set_names, write_text, saver)
        if not args.no_plots:
            report += f"\n![fronts]({written[-1].name})\n"
    if studied is not None:
        report += "\n" + robustness.report_section(studied)
        if not args.no_plots:
            robustness.plot(studied, out / "robustness.png", _save_figure)
            report += "\n![robustness](robustness.png)\n"
    if not args.no_plots:
        best_rl = min(rl_names, key=lambda n: table[n]["loss"] or math.inf) if rl_names else None
        shown = ["none", "paper_emc", *(["tuned_emc"] if "tuned_emc" in table else [])]
        shown += [best_rl] if best_rl else []
        plots = _plots(out, suite, evaluation, table, shown)
        report += "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in plots) + "\n"
    write_text(out / "report.md", report)
    return table, perturbed, per_set


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (module docstring): 0, or 2 with a one-line error for a bad
    option, a suite that drifted from the frozen test set, a missing file, or an
    unreadable committed or input file (`train.files.FileFormatError`: the frozen test
    set, the bound's committed cache, the tuned artefacts, an agent's config.json or
    metrics.json). Nothing is written over a committed file; an unreadable cache in
    `--out` is moved aside and rebuilt (`train.benchmark.floor`)."""
    args = build_parser().parse_args(argv)
    try:
        return _run(args, argv)
    except (FileFormatError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace, argv: list[str] | None) -> int:
    if args.devices:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.devices}"
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", True)
    start = time.perf_counter()
    log = _log
    try:
        sizes = profiles.suite_sizes(args.quick)
        config = HarnessConfig(sensor_noise=args.noise, seed=args.seed, **sizes)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log("building the test suite ...")
    suite = make_suite(config)
    frozen = args.seed == 0
    if frozen:  # the default members are the frozen test set: refuse any drift
        try:
            checked = testset.check(suite)
        except (ValueError, OSError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        log(f"members match the frozen test set {testset.CURRENT}: {checked}")
    candidates = classical_candidates(suite)
    tuned_emc, tuning, tuned_ff = _tuned(args, suite, candidates["paper_emc"], out, log)
    if tuned_emc:
        candidates["tuned_emc"] = tuned_emc[suite.config.weights.effort]
    seeds, rl_meta, trained_here = _agents(args, out, log)
    policies = {algo: per_seed[0] for algo, per_seed in seeds.items()}  # the table: seed 0
    candidates.update(policies)
    profile = None if args.no_tune else ("quick" if args.quick and args.retune else "default")
    unseen = check_test_members_unseen(suite, profile, rl_meta)
    log(f"test members unseen in training: {unseen['test']} test trajectories against "
        f"{unseen['training']} training and validation ones (content hashes)")  # fmt: skip

    mesh = None
    if args.devices:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
    log("evaluating ...")
    evaluation = evaluate(suite, candidates, mesh=mesh, keep_records=True, log=log)
    vmatch, matched = _clipped(suite, evaluation, candidates, policies)
    extra = evaluate(suite, matched, mesh=mesh, keep_records=True, log=log, reference=evaluation)
    evaluation.runs.update(extra.runs)
    evaluation.records.update(extra.records)

    comparison = None
    if not args.no_fronts:
        cache = floor.cache_path(testset.CURRENT) if frozen else out / "bound.json"
        inputs = registry.FamilyInputs(suite, tuned_emc, tuned_ff)
        comparison = compare.run(suite, evaluation, seeds, cache, inputs, tuning or {},
                                 quick=args.quick, log=log)  # fmt: skip

    studied = None
    if args.robustness:
        # The front-runners at one budget: each family at its default knob (paper EMC's λ,
        # about 0.27 V on the paper circle; tuned EMC at the default effort; the agents).
        chosen = {n: c for n, c in candidates.items() if n != "none" and not c.privileged}
        log(f"robustness: {', '.join(chosen)} against σ and a one-sample delay ...")
        studied = robustness.run(config, chosen, log=log, suite=suite)

    names = list(candidates) + list(matched)
    privileged = {n for n, c in {**candidates, **matched}.items() if c.privileged}
    header = _header(args, argv, suite)
    table, perturbed, per_set = _report(args, out, header, suite, evaluation, names, privileged,
                                        policies, rl_meta, tuning, comparison, studied)  # fmt: skip
    results = {
        "command": " ".join([COMMAND, *(argv if argv is not None else sys.argv[1:])]),
        "harness": dataclasses.asdict(config) | {"weights": dataclasses.asdict(config.weights)},
        "member_ids": evaluation.member_ids,
        "table": table,
        "perturbed": perturbed,
        "per_set": per_set,
        "vmatch_v": {name: v.tolist() for name, v in vmatch.items()},
        "tuning": tuning,
        "fronts": None if comparison is None else fronts.csv_rows(comparison.sweeps),
        "qs_share": None if comparison is None else comparison.qs_share,
        "robustness": None if studied is None else robustness.to_rows(studied),
        "runs_checked_against_the_floor": None if comparison is None else comparison.checked_runs,
        "distinct_trajectories": unseen,
        "agents": rl_meta,
        "agents_trained_here": trained_here,
        "seconds": time.perf_counter() - start,
    }
    write_text(out / "results.json", json.dumps(_json_ready(results), indent=1) + "\n")
    print(header + "\n\n" + markdown_table(table, privileged))
    print(f"\nreport → {out / 'report.md'}; runtime {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
