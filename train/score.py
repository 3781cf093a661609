"""Score an outside controller on the frozen benchmark test set (MODEL.md §7).

    python -m train.score --policy mypkg.mymodule:act [--quick] [--noise 0.005] [--json]
    python -m train.score --builtin paper_emc --quick

`score(candidate)` builds the benchmark's default suite (`train.harness`; with `quick`,
its 2-member prefix of each drawn set), refuses it unless it is the frozen test set
(`train.testset.check`), runs "none" and the candidate through the harness, reads each
set's bound (`train.floor`, the committed cache) and refuses any run that scores below
its member's floor (`train.compare.check_above_floor`). It returns a `ScoreTable` with,
per set, the row the benchmark's fronts report for one knob value (`train.fronts.
FrontPoint`): members, mean score and its 95 % bootstrap interval, pooled v_rms, peak
voltage, and the set's bound_fraction at its pooled budget. A set with a diverged member
is reported as diverged, with no numbers (MODEL.md §7: never averaged over the rest).
The suite, "none"'s runs and the bounds are computed once per process and profile.

The committed files are only read: a member missing from the bound's cache is solved and
said in the log, not written (`python -m train.floor --rebuild` writes it). An
unreadable frozen test set or bound cache, and a candidate that raises, stop the command
with a one-line error naming it (exit status 2).
"""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import json
import sys
from collections.abc import Callable

import jax

from flexjax.control import no_control
from flexjax.presets import SIMULATION_WEIGHTING

from .benchmark.families import lambda_candidate
from .benchmark.score import ActFn, _one_line, _reference, score
from .harness import (
    Classical,
    Policy,
    Suite,
    zero_policy,
)

# ---------------------------------------------------------------------------------------
# command line

BUILTINS = ("paper_emc", "imsc", "none", "zero")


def _builtin(which: str, suite: Suite) -> Classical | Policy:

    if which == "none":
        return Classical(no_control)
    if which == "zero":
        return zero_policy()
    return lambda_candidate(suite, which, SIMULATION_WEIGHTING)  # λ = 3.39e−3


def _load(spec: str) -> Callable[[Suite], Classical | Policy | ActFn]:
    """The candidate named by `module:name` (the forms of `build_parser`'s epilog), as a
    function of the suite: the name is resolved now, so that a bad one fails before the
    suite is built."""
    module_name, sep, attribute = spec.partition(":")
    if not (sep and module_name and attribute):
        raise ValueError(f"--policy must be module:function, got {spec!r}")
    try:
        target = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"--policy {spec!r}: cannot import module {module_name!r}: {error}") from error  # fmt: skip
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ValueError(f"--policy {spec!r}: {module_name!r} has no attribute {attribute!r}")
        target = getattr(target, part)
    if isinstance(target, (Classical, Policy)):
        return lambda _: target
    if not callable(target):
        raise ValueError(f"--policy {spec!r} is a {type(target).__name__}, not callable")
    try:
        parameters = inspect.signature(target).parameters.values()
    except (TypeError, ValueError):  # no signature (a builtin): taken as act(obs)
        return lambda _: target
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [p.name for p in parameters if p.default is p.empty and p.kind in kinds]
    if required not in ([], ["suite"]):
        return lambda _: target  # act(obs)

    def make(suite: Suite) -> Classical | Policy | ActFn:
        try:
            made = target(suite) if required else target()
        except Exception as error:  # the factory's own code: say whose
            raise ValueError(f"--policy {spec!r}: the factory raised {_one_line(error)}") from error
        if not (isinstance(made, (Classical, Policy)) or callable(made)):
            raise ValueError(f"--policy {spec!r}: the factory returned {type(made).__name__}, "
                             "not a Classical, a Policy or a callable act(obs)")  # fmt: skip
        return made

    return make


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python -m {__package__}.score",  # flexjax.train.score where installed
        description="Score a controller on the frozen benchmark test set.",
        epilog="--policy module:name accepts: a Classical or Policy object; a callable "
        "act(obs) -> (B, 9) actions; a factory with no required argument, or with one "
        "named `suite` (given the checked train.harness.Suite), returning a Classical, a "
        "Policy or an act callable.",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", metavar="MODULE:NAME", help="the candidate to score")
    which.add_argument("--builtin", choices=BUILTINS, help="a reference controller (demo)")
    p.add_argument("--quick", action="store_true", help="2 members per drawn set")
    p.add_argument("--noise", type=float, default=0.005, help="sensor noise σ in V")
    p.add_argument("--name", help="the name in the table (default: the --policy or --builtin)")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Score the candidate and print its table: 0, or 2 with a one-line error naming what
    is wrong (the candidate, a drifted suite, an unreadable or missing committed file)."""
    args = build_parser().parse_args(argv)

    jax.config.update("jax_enable_x64", True)  # a script may; the library never does
    log = lambda message: print(message, file=sys.stderr, flush=True)  # noqa: E731
    try:
        make = functools.partial(_builtin, args.builtin) if args.builtin else _load(args.policy)
        suite, _, _ = _reference(args.quick, float(args.noise), log)
        candidate = make(suite)
        name = args.name or args.builtin or args.policy
        table = score(candidate, quick=args.quick, sensor_noise=args.noise, name=name, log=log)
    except (ValueError, TypeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(
        json.dumps(table.to_dict(), indent=1, allow_nan=False) if args.json else table.to_markdown()
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
