"""Check, or with --rebuild build, the committed cache of the default suite's bound.

    python -m train.floor [--quick] [--rebuild]

It builds the default suite (with `--quick`, the quick profile's members), checks it
against the frozen test set, and reads every set's bound from the committed cache
(`train/benchmark_sets/<version>_bound.json`, `train.benchmark.floor`). The committed
cache is read-only unless `--rebuild`: a member missing from it is solved but not written
(a log line says so), and an unreadable cache stops the command with a one-line error
naming the file (exit status 2). With `--rebuild` the solved members are written to it
(after each member), and an unreadable cache is first moved aside (its bytes kept under
`<name>.bad-<time>`) and rebuilt from scratch.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from .benchmark import testset
from .benchmark.floor import cache_path, suite_bounds
from .harness import HarnessConfig, evaluate, make_suite, profiles


def main(argv: list[str] | None = None) -> int:
    """Read (with `--rebuild`: build or complete) the committed cache of the bound; 0 on
    success, 2 with a one-line error for a drifted suite or an unreadable file."""

    parser = argparse.ArgumentParser(prog="python -m train.floor",
                                     description=__doc__.splitlines()[0])  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="the quick profile's members only")
    parser.add_argument(
        "--rebuild", action="store_true",
        help="write solved members into the committed cache (an unreadable one is moved aside)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # a script may; the library never does

    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    try:
        suite = make_suite(HarnessConfig(**profiles.suite_sizes(args.quick)))
        testset.check(suite)
        none = evaluate(suite, {}).runs["none"]
        losses = {name: np.asarray([m["loss_vib"] for m in runs]) for name, runs in none.items()}
        suite_bounds(suite, losses, cache_path(testset.CURRENT), log, rebuild=args.rebuild)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
