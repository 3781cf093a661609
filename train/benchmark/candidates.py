"""The benchmark's candidates at their default knobs (none, IMSC, paper EMC, paper EMC with
ideal velocity), the saved RL agents as harness policies, and the checks that no test
member was seen in tuning or training (content hashes)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from flexjax.control import no_control
from flexjax.presets import SIMULATION_WEIGHTING
from flexjax.trajectories import check_disjoint, trajectory_hash

from ..environments import functional as F
from ..files import read_json
from ..harness import Classical, Policy
from ..harness.designs import lambda_family
from ..learners.emc import PROFILES, TUNING_SEED, split_trajectories
from ..learners.fir_emc import tuning_hashes
from ..learners.sb3 import load_policy
from .learned import seed_dirs

RL_ALGOS = ("ppo", "sac", "td3")


# --------------------------------------------------------------------------- candidates


def classical_candidates(suite: Any) -> dict[str, Any]:
    """none, IMSC, paper EMC ("estimated" velocity) and paper EMC with ideal velocity
    (privileged) at the paper's λ and the suite's control period, modes and velocity
    filter (`train.families.lambda_family`, the fronts' own families)."""

    return {
        "none": Classical(no_control),
        "imsc": lambda_family(suite, "imsc")(SIMULATION_WEIGHTING),
        "paper_emc": lambda_family(suite, "paper_emc")(SIMULATION_WEIGHTING),
        "paper_emc_ideal": lambda_family(suite, "paper_emc", "ideal", privileged=True)(
            SIMULATION_WEIGHTING
        ),
    }


def _agent_dirs(root: Path) -> dict[str, list[Path]]:
    """algo → its seeds' run directories under `root` (`train.learned.seed_dirs`)."""

    return {a: dirs for a in RL_ALGOS if (dirs := seed_dirs(root, a))}


def rl_candidates(
    agents: Mapping[str, Sequence[Path]], log: Callable[[str], None] = print
) -> tuple[dict[str, list[Any]], dict[str, list[Any]]]:
    """Harness policies of the saved agents (algo → one per seed) and their training
    metadata (algo → per seed {"path", "config", "metrics"}; "metrics" None without a
    metrics.json). An unreadable config.json or metrics.json raises
    `train.files.FileFormatError` naming it."""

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
                "metrics": read_json(metrics_path, "the agent's training metrics")
                if metrics_path.is_file() else None,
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

    seen: list[Any] = []
    if profile_name is not None:
        sets = split_trajectories(PROFILES[profile_name], TUNING_SEED)
        seen += sets["train"] + sets["validation"]
    for seeds in rl_meta.values():
        for meta in seeds:
            config = meta["config"]
            for key in ("env_kwargs", "eval_env_kwargs"):
                if config.get(key):
                    seen += F.EnvConfig(**config[key]).trajectories()
    test = [t for s in suite.sets for t in s.trajectories]
    hashes = check_disjoint({"test": test, "training": seen})
    return {name: len(set(values)) for name, values in hashes.items()}


def check_artefact_unseen(suite: Any, artefact: Path) -> int:
    """Raise ValueError if a trajectory that `train.tune_ff`'s artefact records as tuned
    on (its entries' training and validation content hashes) is a test member of
    `suite`. Returns the number of distinct hashes checked. Raises FileNotFoundError
    without the file and `train.files.FileFormatError` naming it if those hashes cannot
    be read (`train.learners.fir_emc.tuning_hashes`)."""

    seen = tuning_hashes(Path(artefact))
    test = {trajectory_hash(t) for s in suite.sets for t in s.trajectories}
    shared = seen & test
    if shared:
        raise ValueError(
            f"{artefact} was tuned on {len(shared)} test members: {sorted(shared)[:3]}"
        )
    return len(seen)
