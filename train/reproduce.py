"""`python -m train.reproduce [--out results/reproduce] [--json table.json] [--quick]`:
the paper's simulation (§3.4) and experiment (§4) beside its printed numbers, the figures
and the table (`train.studies.reproduction`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from .files import finite_value
from .studies.reproduction import (
    QUICK_RAMPS_S,
    RAMPS_S,
    REST_S,
    build_rows,
    markdown_table,
    run_case,
    sweep_ratios,
    write_figures,
)

DEFAULT_OUT = "results/reproduce"


# --------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of `python -m train.reproduce`."""
    p = argparse.ArgumentParser(
        prog="python -m train.reproduce", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--json", default=None, help="also write the table's rows as JSON to this file")
    p.add_argument(
        "--quick", action="store_true", help="reduced run for CI: 1 revolution, t_ramp ∈ {1, 10} ms"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run both cases and the sweep; write figures, table.md and (with --json) JSON."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    # A script may set JAX's configuration; the library never does (MODEL.md §9).
    jax.config.update("jax_enable_x64", True)
    n_rev = 1 if args.quick else 5
    ramps = QUICK_RAMPS_S if args.quick else RAMPS_S
    t_ramp = ramps[0]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    sim = run_case("simulation", n_rev, t_ramp)
    exp = run_case("experiment", n_rev, t_ramp)
    sweep = sweep_ratios(ramps, n_rev, known={t_ramp: np.asarray(sim.description["emc_ratios"])})
    for case in (sim, exp):
        for run in (case.uncontrolled, case.controlled):
            if run.metrics["diverged"]:
                print(
                    f"error: the {case.name} case diverged at {run.metrics['diverged_at_s']} s",
                    file=sys.stderr,
                )
                return 1
    figures = write_figures(sim, exp, out)
    rows = build_rows(sim, exp, sweep)
    table = markdown_table(rows)
    elapsed = time.perf_counter() - start
    header = (
        f"# Reproduction of the paper ({'quick' if args.quick else 'full'} run: "
        f"{n_rev} revolution(s), t_ramp = {t_ramp * 1e3:g} ms, rest {REST_S} s, float64, "
        f"ideal modal velocity)\n"
    )
    (out / "table.md").write_text(header + "\n" + table + "\n")
    print(header)
    print(table)
    if args.json:
        payload = {
            "config": {
                "quick": args.quick,
                "n_rev": n_rev,
                "t_ramp_s": t_ramp,
                "rest_s": REST_S,
                "sweep_t_ramp_s": list(ramps),
                "velocity": "ideal",
                "dtype": "float64",
            },
            "rows": [{k: finite_value(v) for k, v in r.items()} for r in rows],
            "figures": [str(p) for p in figures],
            "runtime_s": elapsed,
        }
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")
    print(f"\nfigures and table.md in {out}/ ({len(figures)} figures); runtime {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
