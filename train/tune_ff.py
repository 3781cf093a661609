"""`python -m train.tune_ff [--profile default|quick] [--previews 0 10] [--efforts ...]
[--retune] [--artefact PATH] [--evaluate]`: tune the FIR feedforward + EMC
(`train.learners.fir_emc`) into its artefact."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from .benchmark import families, testset
from .files import FileFormatError, array_value
from .harness import HarnessConfig, make_suite, profiles
from .learners.fir_emc import (
    FF_EFFORTS,
    PREVIEWS,
    PROFILES,
    TuningCache,
    _budgets,
    _tuned_entries,
    load_artefact,
    tuned_ff_emc_candidates,
    tuning_suite,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.tune_ff", description=__doc__.split("\n")[0])
    p.add_argument("--profile", default="default", choices=sorted(PROFILES))
    p.add_argument("--previews", type=int, nargs="+", default=list(PREVIEWS))
    p.add_argument("--efforts", type=float, nargs="+", default=list(FF_EFFORTS))
    p.add_argument(
        "--artefact",
        default=str(families.tuned_ff_path(testset.CURRENT)),
        help="read and write (default %(default)s)",
    )
    p.add_argument("--retune", action="store_true", help="tune again instead of reading")
    p.add_argument(
        "--evaluate", action="store_true",
        help="score the candidates on the benchmark's test suite (pooled v_rms and score)",
    )  # fmt: skip
    p.add_argument("--quick-suite", action="store_true", help="--evaluate on the quick sets")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # A script may set JAX's configuration; the library never does (MODEL.md §9).
    jax.config.update("jax_enable_x64", True)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    artefact = Path(args.artefact)
    try:
        load_artefact(artefact)  # an unreadable artefact stops here, before any tuning
    except FileFormatError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    suite = tuning_suite()
    cache = TuningCache()
    for preview in args.previews:
        _tuned_entries(suite, preview, args.efforts, args.profile, artefact, args.retune,
                       None, log, cache=cache)  # fmt: skip
    log(f"tuning done in {time.perf_counter() - t0:.0f} s → {artefact}")
    stored = load_artefact(artefact)
    for preview in args.previews:
        for effort in args.efforts:
            e = stored[str(preview)][repr(float(effort))]["tuning"]
            print(
                f"P={preview:2d} effort={effort:<8g} train {e['initial_train_loss']:.4g} → "
                f"{e['final_train_loss']:.4g}, validation {e['initial_validation_loss']:.4g} → "
                f"{e['best_validation_loss']:.4g}, {e['steps_done']} steps ({e['stopped']}), "
                f"{e['seconds']:.0f} s"
            )
    if args.evaluate:
        log("building the test suite ...")
        test = make_suite(HarnessConfig(**profiles.suite_sizes(args.quick_suite)))
        candidates = {}
        for preview in args.previews:
            family = tuned_ff_emc_candidates(
                test, preview, args.efforts, args.profile, artefact, log=log
            )
            candidates.update({f"tuned_ff_emc_P{preview}@{e:g}": c for e, c in family.items()})
        budgets = _budgets(test, candidates)
        for name, row in budgets.items():
            cells = ", ".join(
                f"{k} {v['v_rms_pooled']:.3g} V / {v['score']:.3g}"
                for k, v in row.items()
                if v["v_rms_pooled"] is not None
            )
            print(f"{name}: {cells}")
        print(json.dumps(budgets, indent=1, default=array_value))
    return 0


if __name__ == "__main__":
    sys.exit(main())
