"""Every speed key of the project: `python -m train.bench --json [--quick] [--float32]`.

One JSON object with

- the plant's keys (`flexjax.bench.run`: rollout throughput on one and two devices, the
  NumPy and SciPy baselines, gradients), `plant_steps_per_s` the headline;
- the tuning keys (`train.learners.speed.bench_keys`: `tune_grad_over_forward` and its memory);
- the environment keys (`envs.bench.bench_keys`: the single env against Pendulum-v1, the
  native vector env, and `functional_env_steps_per_s` with its ratio to the plant,
  `functional_env_vs_plant`);
- the learners' keys (`apg_grad_over_forward`: value and gradient of a whole episode's
  return with respect to a linear policy, at batch 256, over the forward pass).

Each ratio is taken between two timings in this process (the machines are shared and
noisy); `docs/performance.md` says how each key is measured and lists the latest figures.
"""

from __future__ import annotations

import argparse
import json
import math

import jax

from .learners.speed import all_keys


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m train.bench", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--json", action="store_true", help="print the JSON object (the default)")
    parser.add_argument("--quick", action="store_true", help="smaller batches and repeats (CI)")
    parser.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    args = parser.parse_args(argv)
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", not args.float32)
    report = all_keys(quick=args.quick)
    clean = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in report.items()
    }
    print(json.dumps(clean, indent=1))


if __name__ == "__main__":
    main()
