"""Parameter sweep: λ × saturation × frequency error as one sharded batch, streamed to CSV.

    python -m train.sweep                      # the default grid, on every local device
    python -m train.sweep --devices 2          # force 2 host devices (sets XLA_FLAGS)
    python -m train.sweep --random 500 --seed 1

Each point runs EMC designed on the nominal plant (LQR mode-1 gains for λ, the paper's
ratios (22)) on a plant whose natural frequencies are scaled by (1 + frequency error) and
whose amplifier saturates at the given voltage, over the paper circle (5 revolutions,
1 ms ramp, 0.3 s rest). Points are evaluated in chunks, each one `rollout_batch` with the
batch sharded over a `jax.sharding.Mesh` of all local devices. Every finished chunk is
appended to the CSV and flushed; a rerun with the same settings skips the chunks already
in the file (a trailing partial chunk, e.g. from a kill, is dropped and recomputed), so an
interrupted sweep resumes and ends with the same CSV as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from tqdm import tqdm

from .studies.sweep import chunk_rows, evaluator

DEFAULT_OUT = "results/sweep/sweep.csv"
COLUMNS = (
    "point", "chunk", "weighting", "v_saturation", "frequency_error",
    "loss", "rms_motion_mm", "rms_residual_mm", "peak_residual_mm",
    "v_peak", "v_rms", "control_energy", "diverged", "diverged_at_s",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.sweep", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=DEFAULT_OUT, help=f"CSV file (default {DEFAULT_OUT})")
    p.add_argument("--weightings", default="1e-4,3e-4,1e-3,3.39e-3,1e-2,3e-2,1e-1,3e-1",
                   help="λ values, comma-separated")  # fmt: skip
    p.add_argument("--saturations", default="10,25,50,150", help="amplifier limits (V)")
    p.add_argument("--frequency-errors", default="-0.1,-0.05,-0.02,0,0.02,0.05,0.1,0.15",
                   help="relative error of the plant's natural frequencies")  # fmt: skip
    p.add_argument("--random", type=int, default=0,
                   help="instead of the grid, this many random points in the grid's ranges")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of --random")
    p.add_argument("--chunk", type=int, default=64, help="points per sharded batch")
    p.add_argument("--devices", type=int, default=0,
                   help="force this many host devices (0: use what JAX finds)")  # fmt: skip
    p.add_argument("--n-rev", type=int, default=5, help="paper circle revolutions")
    p.add_argument("--rest", type=float, default=0.3, help="rest after the motion (s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--stop-after-chunks", type=int, default=0, help=argparse.SUPPRESS)
    return p


def _floats(text: str, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"error: --{name} must be comma-separated numbers, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise SystemExit(f"error: --{name} needs finite numbers, got {text!r}")
    return values


def sweep_points(args) -> list[tuple[float, float, float]]:
    """(λ, V_sat, frequency error) per point, in file order."""
    weightings = _floats(args.weightings, "weightings")
    saturations = _floats(args.saturations, "saturations")
    errors = _floats(args.frequency_errors, "frequency-errors")
    if min(weightings) <= 0 or min(saturations) <= 0 or min(errors) <= -1:
        raise SystemExit("error: λ and saturations must be > 0 and frequency errors > -1")
    if args.random:
        rng = np.random.default_rng(args.seed)
        log_w = rng.uniform(math.log(min(weightings)), math.log(max(weightings)), args.random)
        sat = rng.uniform(min(saturations), max(saturations), args.random)
        err = rng.uniform(min(errors), max(errors), args.random)
        return [
            (float(math.exp(a)), float(b), float(c))
            for a, b, c in zip(log_w, sat, err, strict=True)
        ]
    return [(w, s, e) for w in weightings for s in saturations for e in errors]


def _settings(args) -> dict:
    keys = (
        "weightings",
        "saturations",
        "frequency_errors",
        "random",
        "seed",
        "chunk",
        "n_rev",
        "rest",
    )
    return {k: getattr(args, k) for k in keys}


def _completed_chunks(path: Path, settings: dict, chunk_sizes: list[int]) -> int:
    """Number of whole chunks already in `path` for the same settings; rewrites the file
    (atomically) without any trailing partial chunk."""
    if not path.exists():
        return 0
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if not lines or lines[0].strip() != "# " + json.dumps(settings, sort_keys=True):
        raise SystemExit(
            f"error: {path} holds a sweep with other settings; remove it or choose another --out"
        )
    rows = [ln for ln in lines[2:] if ln.endswith("\n")]  # a cut last line is incomplete
    by_chunk: dict[int, int] = {}
    for row in csv.DictReader(io.StringIO(lines[1] + "".join(rows))):
        by_chunk[int(row["chunk"])] = by_chunk.get(int(row["chunk"]), 0) + 1
    done = 0
    while done < len(chunk_sizes) and by_chunk.get(done, 0) == chunk_sizes[done]:
        done += 1
    keep = sum(chunk_sizes[:done])
    if keep != len(rows) or len(rows) != len(lines) - 2:
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(lines[:2] + rows[:keep]))
        os.replace(tmp, path)
    return done


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.devices:
        # XLA reads its flags when the backend starts, not when jax is imported.
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = (
            f"{flags} --xla_force_host_platform_device_count={args.devices}".strip()
        )

    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", True)

    points = sweep_points(args)
    devices = jax.devices()
    if args.chunk < 1 or args.chunk % len(devices):
        raise SystemExit(
            f"error: --chunk {args.chunk} must be a positive multiple of the {len(devices)} devices"
        )
    mesh = Mesh(np.array(devices), ("batch",))
    chunks = [points[i : i + args.chunk] for i in range(0, len(points), args.chunk)]
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    settings = _settings(args)
    done = _completed_chunks(path, settings, [len(c) for c in chunks])

    run, t, moving, period = evaluator(args.n_rev, args.rest, mesh)
    progress = _progress(len(chunks), done, args.quiet)
    with path.open("a", newline="") as handle:
        if done == 0 and handle.tell() == 0:
            handle.write("# " + json.dumps(settings, sort_keys=True) + "\n")
            handle.write(",".join(COLUMNS) + "\n")
        for index in range(done, len(chunks)):
            chunk = chunks[index]
            size = len(chunk)
            padded = chunk + [chunk[-1]] * (args.chunk - size)  # one shape: one compilation
            columns = [jnp.asarray([p[k] for p in padded]) for k in range(3)]
            out = jax.device_get(run(*columns))
            rows = chunk_rows(out, chunk, index * args.chunk, index, t, moving, period)
            handle.write("".join(_format_row(r) for r in rows))
            handle.flush()
            os.fsync(handle.fileno())
            progress(index + 1)
            if args.stop_after_chunks and index + 1 - done >= args.stop_after_chunks:
                os.kill(os.getpid(), 9)  # a real kill, for the resume test
    progress(None)
    print(f"{len(points)} points in {len(chunks)} chunks on {len(devices)} device(s) → {path}")
    return 0


def _format_row(row: dict) -> str:
    def text(value):
        if value is None:
            return ""
        if isinstance(value, float):
            return f"{value:.10g}"
        return str(value)

    return ",".join(text(row[c]) for c in COLUMNS) + "\n"


def _progress(total: int, done: int, quiet: bool):
    """A tqdm bar when available (the `train` extra), else a line per chunk on stderr."""
    start = time.perf_counter()
    bar = None
    if not quiet:
        try:
            bar = tqdm(total=total, initial=done, unit="chunk", desc="sweep")
        except ImportError:
            bar = None

    def update(n):
        if n is None:
            if bar is not None:
                bar.close()
            return
        if bar is not None:
            bar.update(1)
        elif not quiet:
            print(f"chunk {n}/{total} ({time.perf_counter() - start:.1f} s)", file=sys.stderr)

    return update


if __name__ == "__main__":
    sys.exit(main())
