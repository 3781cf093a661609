"""`python -m train.floor [--quick]`: solve the bound of every member of the frozen test
set into its cache (`train.benchmark.floor`)."""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from .benchmark import testset
from .benchmark.floor import cache_path, suite_bounds
from .harness import HarnessConfig, evaluate, make_suite, profiles


def main(argv: list[str] | None = None) -> int:
    """Build (or complete) the committed cache of the default suite's bound."""

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick profile's members only")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # a script may; the library never does

    suite = make_suite(HarnessConfig(**profiles.suite_sizes(args.quick)))
    testset.check(suite)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    none = evaluate(suite, {}).runs["none"]
    losses = {name: np.asarray([m["loss_vib"] for m in runs]) for name, runs in none.items()}
    suite_bounds(suite, losses, cache_path(testset.CURRENT), log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
