"""The RL-vs-EMC benchmark: can a learned vibration controller beat efficient modal control?

    python -m train.benchmark [--out results/benchmark] [--quick] [--agents agents]

One command, no flags needed. It

1. builds the test suite (`train.harness`: the paper circle, held-out random smooth and
   point-to-point moves, and a perturbed-plant set; 1 ms control period, "estimated"
   modal velocity from the sensors, the same sensor noise for all, float64);
2. designs the classical controllers at those conditions: IMSC and paper EMC (MODEL.md
   §6, λ = 3.39e−3, ratios from the uncontrolled paper circle), and paper EMC with ideal
   velocity (privileged, marked);
3. tunes EMC by gradient descent through whole trajectories (`flexjax.tuning`, the
   `train.tune` profile sizes: "default", or "quick" with `--quick`) at the same
   conditions, on the sampler's training and validation splits (never a test member);
4. loads the RL agents produced by `python -m train.rl` (`agents/<algo>/model.zip` with
   its `config.json` and `metrics.json` beside it, for every algo present), or, when
   none is present, trains PPO for a short run (`--train-timesteps`);
5. evaluates everything with the harness (RL agents through the environment), adds the
   clipped rows — each RL agent and tuned EMC with their voltage clipped to
   paper EMC's peak voltage on each member (`*_clipped`) — and writes into `--out`: `table.md` and
   `table.csv` (one row per controller, `controller` column, mean and `.std` of every
   metric over the nominal sets), `table_perturbed.csv`, `results.json`, `report.md`
   (which controller wins which metric, plainly) and the plots `metrics.png`,
   `time_response.png` and `spectra.png`.

The metrics are MODEL.md §7's (`flexjax.metrics`) plus `loss`, the tuning objective that
is also minus the RL return (`flexjax.objective`). Lower is better except for the
reductions.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from flexjax.metrics import METRIC_KEYS
from train.files import write_text

__all__ = [
    "DEFAULT_OUT",
    "check_artefact_unseen",
    "check_test_members_unseen",
    "TABLE_KEYS",
    "build_parser",
    "classical_candidates",
    "main",
    "tune_emc",
    "winners",
]

DEFAULT_OUT = "results/benchmark"
DEFAULT_AGENTS = "agents"
RL_ALGOS = ("ppo", "sac", "td3")
TABLE_KEYS = ("loss", *METRIC_KEYS)
HIGHER_IS_BETTER = ("reduction_mode1_pct", "reduction_mode2_pct")
PRIVILEGED_MARK = "†"
TUNING_SEED = 0  # of the sampler's train and validation splits (the harness draws the test split)


# --------------------------------------------------------------------------- candidates


def classical_candidates(suite: Any) -> dict[str, Any]:
    """none, IMSC, paper EMC ("estimated" velocity) and paper EMC with ideal velocity
    (privileged) at the paper's λ and the suite's control period, modes and velocity
    filter (`train.families.lambda_family`, the fronts' own families)."""
    from flexjax.control import no_control
    from flexjax.presets import SIMULATION_WEIGHTING
    from train.families import lambda_family
    from train.harness import Classical

    return {
        "none": Classical(no_control),
        "imsc": lambda_family(suite, "imsc")(SIMULATION_WEIGHTING),
        "paper_emc": lambda_family(suite, "paper_emc")(SIMULATION_WEIGHTING),
        "paper_emc_ideal": lambda_family(suite, "paper_emc", "ideal", privileged=True)(
            SIMULATION_WEIGHTING
        ),
    }


def tune_emc(
    suite: Any, start: Any, profile_name: str = "default", log: Callable[[str], None] = print
) -> tuple[Any, dict[str, Any]]:
    """EMC tuned from `start` (ModalGains at the suite's conditions) by `train.tune`'s
    tuning (`build_batches`, `tune_gains`): the profile's sizes, the sampler's training and
    validation splits with seed `TUNING_SEED`, MODEL.md §5's plant spread. Returns the
    gains and a JSON-able summary of the run."""
    from flexjax.tuning import EMCTuning, OptimizerConfig
    from train.tune import PROFILES, build_batches, tune_gains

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


def _agent_dirs(root: Path) -> dict[str, list[Path]]:
    """algo → its seeds' run directories under `root` (`train.learned.seed_dirs`)."""
    from train.learned import seed_dirs

    return {a: dirs for a in RL_ALGOS if (dirs := seed_dirs(root, a))}


def rl_candidates(
    agents: Mapping[str, Sequence[Path]], log: Callable[[str], None] = print
) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
    """Harness policies of the saved agents (algo → one per seed) and their training
    metadata (algo → per seed {"path", "config", "metrics"})."""
    from train.harness import Policy
    from train.rl import load_policy

    out, meta = {}, {}
    for algo, paths in agents.items():
        out[algo], meta[algo] = [], []
        for path in paths:
            loaded = load_policy(path)
            out[algo].append(Policy(act=loaded.act, env_kwargs=loaded.env_kwargs))
            metrics_path = path / "metrics.json"
            meta[algo].append({
                "path": str(path),
                "config": loaded.config,
                "metrics": json.loads(metrics_path.read_text()) if metrics_path.is_file() else None,
            })  # fmt: skip
        log(
            f"loaded {algo}: {len(paths)} seed(s) from {paths[0].parent if len(paths) > 1 else paths[0]}"
        )
    return out, meta


def check_test_members_unseen(
    suite: Any, profile_name: str | None, rl_meta: Mapping[str, Any]
) -> dict[str, int]:
    """Raise ValueError unless the suite's test members share no trajectory (by content,
    `flexjax.trajectories.check_disjoint`) with anything a tuned or learned controller
    trained or was selected on: tuning's training and validation sets of `profile_name`
    (None: no tuning) and every agent's training and evaluation pools. Returns the number
    of distinct trajectories on each side."""
    from envs.functional import EnvConfig
    from flexjax.trajectories import check_disjoint
    from train.tune import PROFILES, split_trajectories

    seen: list[Any] = []
    if profile_name is not None:
        sets = split_trajectories(PROFILES[profile_name], TUNING_SEED)
        seen += sets["train"] + sets["validation"]
    for seeds in rl_meta.values():
        for meta in seeds:
            config = meta["config"]
            for key in ("env_kwargs", "eval_env_kwargs"):
                if config.get(key):
                    seen += EnvConfig(**config[key]).trajectories()
    test = [t for s in suite.sets for t in s.trajectories]
    hashes = check_disjoint({"test": test, "training": seen})
    return {name: len(set(values)) for name, values in hashes.items()}


def check_artefact_unseen(suite: Any, artefact: Path) -> int:
    """Raise ValueError if a trajectory that `train.tune_ff`'s artefact records as tuned
    on (its entries' training and validation content hashes) is a test member of
    `suite`. Returns the number of distinct hashes checked."""
    from flexjax.trajectories import trajectory_hash

    data = json.loads(Path(artefact).read_text())
    seen = {h for entries in data.get("previews", {}).values() for entry in entries.values()
            for hashes in entry["tuning"]["trajectory_hashes"].values() for h in hashes}  # fmt: skip
    test = {trajectory_hash(t) for s in suite.sets for t in s.trajectories}
    shared = seen & test
    if shared:
        raise ValueError(
            f"{artefact} was tuned on {len(shared)} test members: {sorted(shared)[:3]}"
        )
    return len(seen)


# --------------------------------------------------------------------------- tables


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf"
        return f"{value:.4g}"
    return str(value)


def summaries(evaluation: Any, names: list[str], sets: tuple[str, ...]) -> dict[str, dict]:
    return {name: evaluation.summary(name, sets) for name in names}


def markdown_table(table: Mapping[str, Mapping[str, Any]], privileged: set[str]) -> str:
    """Controllers as rows, mean ± std of TABLE_KEYS as columns."""
    head = ["controller", *TABLE_KEYS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in table.items():
        label = name + (f" {PRIVILEGED_MARK}" if name in privileged else "")
        cells = [label]
        for key in TABLE_KEYS:
            mean, std = row.get(key), row.get(f"{key}.std")
            cells.append(_fmt(mean) if std is None else f"{_fmt(mean)} ± {_fmt(std)}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def csv_text(table: Mapping[str, Mapping[str, Any]], privileged: set[str]) -> str:
    buffer = io.StringIO()
    columns = ["controller", "privileged", "n_runs", "n_diverged"]
    for key in TABLE_KEYS:
        columns += [key, f"{key}.std"]
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for name, row in table.items():
        values = [name, int(name in privileged), row["n_runs"], row["n_diverged"]]
        values += ["" if row.get(k) is None else repr(float(row[k])) for k in columns[4:]]
        writer.writerow(values)
    return buffer.getvalue()


def winners(table: Mapping[str, Mapping[str, Any]], exclude: set[str]) -> dict[str, str]:
    """The best controller per metric among those not in `exclude` (lower is better
    except for the reductions; "none" is excluded from the voltage metrics, where it
    trivially wins)."""
    out = {}
    for key in TABLE_KEYS:
        scores = {
            n: r[key]
            for n, r in table.items()
            if n not in exclude
            and r.get(key) is not None
            and not (n == "none" and key.startswith(("v_", "control")))
        }
        if scores:
            pick = max if key in HIGHER_IS_BETTER else min
            out[key] = pick(scores, key=scores.get)
    return out


# --------------------------------------------------------------------------- output


def _save_figure(fig: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def _plots(out: Path, suite: Any, evaluation: Any, table: dict, shown: list[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flexjax.metrics import amplitude_spectrum, probe_deflection

    paths = []
    keys = [k for k in TABLE_KEYS if k not in ("peak_residual_mm", "vib_energy")]
    names = list(table)
    fig, axes = plt.subplots(3, 3, figsize=(13, 9))
    for ax, key in zip(axes.flat, keys, strict=False):
        means = [table[n].get(key) for n in names]
        stds = [table[n].get(f"{key}.std") for n in names]
        x = np.arange(len(names))
        ax.bar(
            x,
            [np.nan if m is None else m for m in means],
            yerr=[0 if s is None or not np.isfinite(s) else s for s in stds],
            color=[f"C{i % 10}" for i in range(len(names))],
            capsize=2,
        )
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
        ax.set_title(key, fontsize=9)
        if key in HIGHER_IS_BETTER:
            # A controller that adds vibration can score −1000s of per cent (against a tiny
            # uncontrolled peak): keep the axis readable and print what falls outside it.
            ax.set_ylim(-100, 100)
            for xi, m in zip(x, means, strict=True):
                if m is not None and m < -100:
                    ax.annotate(f"{m:.0f}", (xi, -95), ha="center", fontsize=6, rotation=90)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.suptitle("Benchmark: mean ± std over the nominal scenario sets")
    fig.tight_layout()
    paths.append(out / "metrics.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)

    circle = suite.set("paper_circle")
    t = np.arange(circle.n_samples) * suite.params.control_period
    stop = float(circle.motion_end_s[0])
    probe = np.asarray(suite.nominal.probe_shapes)
    fig, (ax_w, ax_z, ax_v) = plt.subplots(3, 1, figsize=(10, 8))
    zoom = (t >= stop - 0.01) & (t <= stop + 0.15)  # the residual vibration after the stop
    for i, name in enumerate(shown):
        rec = evaluation.records[name]["paper_circle"]
        w = 1e3 * probe_deflection(rec.q[0], probe)[:, 0]
        ax_w.plot(t, w, lw=0.7, color=f"C{i}", label=name)
        ax_z.plot(t[zoom], w[zoom], lw=0.9, color=f"C{i}", label=name)
        ax_v.plot(t[zoom], rec.v_act[0, zoom, 0, 0], lw=0.9, color=f"C{i}", label=name)
    for ax in (ax_w, ax_z):
        ax.axvline(stop, color="k", ls=":", lw=0.8)
        ax.set_ylabel("link 1 w(3L/4) (mm)")
    ax_v.set_ylabel("link 1 patch 1 (V)")
    ax_v.set_xlabel("t (s)")
    ax_w.legend(fontsize=8, ncol=4)
    ax_w.set_title("Paper circle: link 1 deflection (whole run), after the stop, and voltage")
    fig.tight_layout()
    paths.append(out / "time_response.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, name in enumerate(shown):
        q_hat = suite.modal_estimate("paper_circle", evaluation.records[name]["paper_circle"])[0]
        for j, ax in enumerate(axes):
            if j >= q_hat.shape[-1]:
                break
            f, a = amplitude_spectrum(q_hat[:, 0, j], suite.params.control_period)
            ax.semilogy(f, a, lw=0.8, color=f"C{i}", label=name)
    omega = np.asarray(suite.nominal.omega)[0] / (2 * np.pi)
    for j, ax in enumerate(axes):
        ax.set_xlim(0.5 * omega[j], 1.5 * omega[j])
        ax.set_title(f"link 1, q̂_{j + 1} amplitude spectrum (f_{j + 1} = {omega[j]:.1f} Hz)")
        ax.set_xlabel("f (Hz)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "spectra.png")
    _save_figure(fig, paths[-1])
    plt.close(fig)
    return paths


def report_text(
    table: dict, perturbed: dict, privileged: set[str], rl: list[str], header: str
) -> str:
    """The report: winners per metric, the RL-vs-EMC verdict, equal-voltage rows."""
    fair = winners(table, exclude=privileged)
    lines = [header, "", "## Winners (non-privileged controllers, nominal sets)", ""]
    lines += [f"- `{key}`: **{name}** ({_fmt(table[name][key])})" for key, name in fair.items()]
    emc = table["paper_emc"]
    lines += ["", "## Does a learned controller beat paper EMC?", ""]
    if not rl:
        lines.append("No RL agent was evaluated.")
    for algo in rl:
        row = table[algo]
        better = [k for k in TABLE_KEYS if _better(row.get(k), emc.get(k), k)]
        worse = [k for k in TABLE_KEYS if _better(emc.get(k), row.get(k), k)]
        verdict = "beats" if _better(row.get("loss"), emc.get("loss"), "loss") else "does not beat"
        lines.append(
            f"- **{algo} {verdict} paper EMC on the loss** ({_fmt(row.get('loss'))} vs "
            f"{_fmt(emc.get('loss'))}), at v_peak {_fmt(row.get('v_peak'))} V vs "
            f"{_fmt(emc.get('v_peak'))} V. Better on: {', '.join(better) or 'nothing'}; "
            f"worse on: {', '.join(worse) or 'nothing'}."
        )
        matched = table.get(f"{algo}_clipped")
        if matched is not None:
            verdict = (
                "beats"
                if _better(matched.get("loss"), emc.get("loss"), "loss")
                else "does not beat"
            )
            lines.append(
                f"  - held to paper EMC's peak voltage member by member: {verdict} it on the "
                f"loss ({_fmt(matched.get('loss'))}), rms_residual_mm "
                f"{_fmt(matched.get('rms_residual_mm'))} vs {_fmt(emc.get('rms_residual_mm'))}."
            )
    tuned = table.get("tuned_emc")
    if tuned is not None:
        lines += [
            "",
            "## Tuned EMC",
            "",
            f"- loss {_fmt(tuned.get('loss'))} vs paper EMC {_fmt(emc.get('loss'))}, at v_peak "
            f"{_fmt(tuned.get('v_peak'))} V (paper EMC {_fmt(emc.get('v_peak'))} V).",
        ]
        if "tuned_emc_clipped" in table:
            m = table["tuned_emc_clipped"]
            lines.append(
                f"- held to paper EMC's peak voltage: loss {_fmt(m.get('loss'))}, rms_residual_mm "
                f"{_fmt(m.get('rms_residual_mm'))}."
            )
    lines += ["", "## Robustness (perturbed plants)", ""]
    lines.append("| controller | loss | rms_residual_mm | settling_s | v_peak | diverged |")
    lines.append("|---|---|---|---|---|---|")
    for name, row in perturbed.items():
        lines.append(
            f"| {name} | {_fmt(row.get('loss'))} | {_fmt(row.get('rms_residual_mm'))} | "
            f"{_fmt(row.get('settling_s'))} | {_fmt(row.get('v_peak'))} | "
            f"{row['n_diverged']}/{row['n_runs']} |"
        )
    if privileged:
        lines += [
            "",
            f"{PRIVILEGED_MARK} privileged: reads the exact sensor rate (ideal velocity).",
        ]
    return "\n".join(lines) + "\n"


def _better(a: Any, b: Any, key: str) -> bool:
    if a is None or b is None:
        return False
    return a > b if key in HIGHER_IS_BETTER else a < b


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
    p = argparse.ArgumentParser(
        prog="python -m train.benchmark", description=__doc__.split("\n")[0]
    )
    p.add_argument("--out", default=DEFAULT_OUT, help="output folder (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="CI profile: small sets, quick tuning")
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.devices:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.devices}"
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", True)
    from train import compare, families, floor, fronts, learned, robustness, testset
    from train.harness import HarnessConfig, evaluate, make_suite

    start = time.perf_counter()
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    try:
        sizes = testset.QUICK if args.quick else {}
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
        checked = testset.check(suite)
        log(f"members match the frozen test set {testset.CURRENT}: {checked}")
    candidates = classical_candidates(suite)
    tuning, tuned_family = None, {}
    if not args.no_tune:
        # The committed artefact holds the default profile's tuned gains; a quick run tunes
        # with the quick profile. Whatever is tuned is written to --out, never over the
        # committed file (copy it there to commit a retuning).
        read = None if args.quick or args.retune else families.tuned_path(testset.CURRENT)
        tuned_family, tuning = families.tuned_candidates(
            suite, candidates["paper_emc"], profile="quick" if args.quick else "default",
            artefact=read, retune=args.retune, write=out / "tuned_emc.json", log=log,
        )  # fmt: skip
        candidates["tuned_emc"] = tuned_family[suite.config.weights.effort]
    tuned_ff: dict[str, dict[float, Any]] = {}
    if not args.no_tune and not args.no_fronts:
        # FIR feedforward + EMC, tuned jointly (train.tune_ff): read from the committed
        # artefact (the default profile) in every run; --retune tunes again into --out.
        from train import tune_ff

        efforts = tune_ff.FF_EFFORTS[:: 2 if args.quick else 1]  # quick: a decade apart
        for preview in tune_ff.PREVIEWS:
            tuned_ff[f"tuned_ff_emc_p{preview}"] = tune_ff.tuned_ff_emc_candidates(
                suite, preview, efforts, artefact=None if args.retune else tune_ff.ARTEFACT,
                retune=args.retune, write=out / "tuned_ff_emc.json", log=log,
            )  # fmt: skip
        check_artefact_unseen(
            suite, tune_ff.ARTEFACT if not args.retune else out / "tuned_ff_emc.json"
        )

    agents = {} if args.no_rl else _agent_dirs(Path(args.agents))
    trained_here = False
    if not agents and not args.no_rl:
        from train.rl import train

        log(f"no agent in {args.agents}/: a short PPO training run ...")
        path = train(
            "ppo", out / "agents" / "ppo", quick=args.quick, timesteps=args.train_timesteps
        )
        agents, trained_here = {"ppo": [Path(path)]}, True
    seeds, rl_meta = rl_candidates(agents, log) if agents else ({}, {})
    policies = {algo: per_seed[0] for algo, per_seed in seeds.items()}  # the table: seed 0
    candidates.update(policies)
    profile = None if args.no_tune else ("quick" if args.quick else "default")
    unseen = check_test_members_unseen(suite, profile, rl_meta)
    log(f"test members unseen in training: {unseen['test']} test trajectories against "
        f"{unseen['training']} training and validation ones (content hashes)")  # fmt: skip

    mesh = None
    if args.devices:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
    log("evaluating ...")
    evaluation = evaluate(suite, candidates, mesh=mesh, keep_records=True, log=log)

    # Equal-voltage comparisons: RL agents and tuned EMC held, member by member, to the
    # peak voltage paper EMC used on that member.
    vmatch = {
        name: np.asarray(
            [m["v_peak"] or suite.config.saturation for m in evaluation.runs["paper_emc"][name]]
        )
        for name in evaluation.runs["paper_emc"]
    }
    matched = {}
    for algo, policy in policies.items():
        matched[f"{algo}_clipped"] = dataclasses.replace(policy, voltage_limit=vmatch)
    if "tuned_emc" in candidates:
        matched["tuned_emc_clipped"] = dataclasses.replace(
            candidates["tuned_emc"], voltage_limit=vmatch
        )
    extra = evaluate(suite, matched, mesh=mesh, keep_records=True, log=log, reference=evaluation)
    evaluation.runs.update(extra.runs)
    evaluation.records.update(extra.records)

    comparison = None
    if not args.no_fronts:
        cache = floor.cache_path(testset.CURRENT) if frozen else out / "bound.json"
        # The quick profile thins the knob grids: LQG's effort and the allocated LQG's μ a
        # decade apart, the privileged families' μ two decades apart.
        step = 4 if args.quick else 1
        comparison = compare.run(
            suite, evaluation, seeds, cache, tuned_family, tuning or {}, log=log,
            tuned_ff=tuned_ff, lqg_efforts=families.LQG_EFFORTS[::step],
            privileged_multipliers=families.PRIVILEGED_MULTIPLIERS[::step],
            lqg_multipliers=families.LQG_MULTIPLIERS[::step],
        )  # fmt: skip

    studied = None
    if args.robustness:
        # The front-runners at one budget: each family at its default knob (paper EMC's λ,
        # about 0.27 V on the paper circle; tuned EMC at the default effort; the agents).
        chosen = {n: c for n, c in candidates.items() if n != "none" and not c.privileged}
        log(f"robustness: {', '.join(chosen)} against σ and a one-sample delay ...")
        studied = robustness.run(config, chosen, log=log, suite=suite)

    names = list(candidates) + list(matched)
    privileged = {n for n, c in {**candidates, **matched}.items() if c.privileged}
    nominal_sets = tuple(s.name for s in suite.sets if not s.perturbed)
    table = summaries(evaluation, names, nominal_sets)
    perturbed = summaries(evaluation, names, ("perturbed",))
    per_set = {s.name: summaries(evaluation, names, (s.name,)) for s in suite.sets}

    header = (
        f"# RL vs EMC benchmark{' (quick profile)' if args.quick else ''}\n\n"
        f"Nominal sets: {', '.join(f'{s.name} ({s.size})' for s in suite.sets if not s.perturbed)}; "
        f"perturbed: {suite.set('perturbed').size if any(s.perturbed for s in suite.sets) else 0} "
        f"members. Control period {suite.params.control_period * 1e3:g} ms, estimated velocity "
        f"(low-pass {config.velocity_cutoff_hz():g} Hz), {suite.config.controlled_modes(suite.nominal)} "
        f"controlled modes, sensor noise σ = {config.sensor_noise:g} V, float64, test seed "
        f"{config.seed}. Clipped rows (`*_clipped`, a clip, not an equal budget): voltage clipped, member by member, to "
        f"paper EMC's peak voltage on that member. Command: "
        f"`{' '.join(['python -m train.benchmark', *(argv if argv is not None else sys.argv[1:])])}`."
    )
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
    plots = []
    if not args.no_plots:
        best_rl = min(rl_names, key=lambda n: table[n]["loss"] or math.inf) if rl_names else None
        shown = ["none", "paper_emc", *(["tuned_emc"] if "tuned_emc" in table else [])]
        shown += [best_rl] if best_rl else []
        plots = _plots(out, suite, evaluation, table, shown)
        report += "\n" + "\n".join(f"![{p.stem}]({p.name})" for p in plots) + "\n"
    write_text(out / "report.md", report)
    results = {
        "command": "python -m train.benchmark "
        + " ".join(argv if argv is not None else sys.argv[1:]),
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
