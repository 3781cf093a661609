"""`python -m train.lqg_design [--quick]`: choose LQG's Kalman process noise σ_f on
validation members (`train.benchmark.lqg_design.select_force_noise`)."""

from __future__ import annotations

import argparse

import jax

from .benchmark.lqg_design import select_force_noise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the quick sizes (2 per set)")
    args = parser.parse_args(argv)

    jax.config.update("jax_enable_x64", True)  # the benchmark's dtype
    select_force_noise(args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
