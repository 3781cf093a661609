"""`python -m train.rl --algo ppo|sac|td3 [--quick] [--resume DIR] [--export DIR]`:
train a stable-baselines3 agent on the native vector env (`train.learners.sb3`)."""

from __future__ import annotations

import argparse
import sys

import jax

from .files import read_json
from .learners.sb3 import ALGOS, export_agent, train

# ----------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of `python -m train.rl`."""
    parser = argparse.ArgumentParser(
        prog="python -m train.rl", description="Train SB3 agents on flexjax/FlexPPM-v1."
    )
    parser.add_argument("--algo", default="ppo", choices=ALGOS)
    parser.add_argument("--out", default=None, help="run directory (results/rl/<algo>)")
    parser.add_argument("--quick", action="store_true", help="CI profile (< 2 min)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, default=None, help="total env steps")
    parser.add_argument("--n-envs", type=int, default=None)
    parser.add_argument("--resume", default=None, help="run directory or checkpoint .zip")
    parser.add_argument("--randomize", action="store_true", help="mild domain randomisation")
    parser.add_argument("--export", default=None, help="copy the agent files here")
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=sys.stderr.isatty(),
        help="progress bar (default: on in a terminal; needs tqdm and rich)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Train, write the run directory, print its metrics."""
    args = build_parser().parse_args(argv)
    # A script may set JAX's configuration; the library never does (MODEL.md §9).

    jax.config.update("jax_enable_x64", True)
    try:
        run = train(
            args.algo,
            args.out,
            quick=args.quick,
            seed=args.seed,
            timesteps=args.timesteps,
            n_envs=args.n_envs,
            resume=args.resume,
            progress=args.progress,
            randomize=args.randomize,
        )
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    metrics = read_json(run / "metrics.json", "the run's metrics")
    print(
        f"{args.algo}: {metrics['timesteps']} steps in {metrics['wall_time_s']:.0f} s "
        f"({metrics['steps_per_s']:.0f} steps/s); held-out mean return "
        f"final {metrics['final_mean_reward']:.5g}, best {metrics['best_mean_reward']:.5g}, "
        f"no control {metrics['zero_action_mean_reward']:.5g} -> {run}"
    )
    if args.export:
        print(f"exported to {export_agent(run, args.export)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
