"""The plant's speed keys: `python -m flexjax.bench --json` prints one JSON object
(`python -m train.bench --json` prints these and every other key of the project).

Workload (issue 2): 3 links × 5 modes, float64, 10 kHz plant and controller, 1 s of the
paper circle, the loop closed through the modal filter, per-mode gains on 3 modes and the
modal synthesizer. One step is one whole-plant step of one rollout. Baselines (NumPy RK4,
SciPy DOP853) run in the same process on the same equations, so the ratios are
meaningful on a noisy machine; absolute numbers are not.

The whole-machine number shards the batch over host devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N, one device per core), in a
subprocess, because XLA's device count is fixed when JAX starts.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

HORIZON_S = 1.0
DEFAULT_BATCHES = (256, 512, 1024, 2048)
SHARDED_BATCHES = (256, 1024, 2048, 4096)
SPEEDUP_BATCHES = (256, 1024)
SPEEDUP_REPEATS = 5  # interleaved single/sharded timings per speedup batch; median reported


def _log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


def fresh_python(code: str, what: str) -> str:
    """The last line that `python -c code` prints, run in a fresh interpreter with this
    checkout first on PYTHONPATH (a measurement that must not share this process's
    state); a RuntimeError naming `what`, with the end of its stderr, if it fails."""
    root = str(Path(__file__).resolve().parent.parent)
    path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=False,
        env=dict(os.environ, PYTHONPATH=path),
    )
    if out.returncode != 0:
        raise RuntimeError(f"{what} failed ({out.returncode}): {out.stderr[-2000:]}")
    return out.stdout.strip().splitlines()[-1]


def best_time(fn, *args, repeats: int = 3) -> float:
    """The shortest of `repeats` wall-clock times of `fn(*args)` (its result awaited), s."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return min(times)


def compiled_memory_mb(compiled) -> float | None:
    """XLA's memory analysis of a compiled function, MiB: arguments + outputs +
    temporaries − aliased (None where the backend gives none)."""
    memory = compiled.memory_analysis()
    if memory is None:
        return None
    total = (
        memory.argument_size_in_bytes
        + memory.output_size_in_bytes
        + memory.temp_size_in_bytes
        - memory.alias_size_in_bytes
    )
    return total / 2**20


def workload(horizon_s: float = HORIZON_S):
    """Constants, drive (1 s of the paper circle), modal gains and a record function."""
    from flexjax.constants import model_constants
    from flexjax.control.emc import emc_gains
    from flexjax.drive import rigid_drive, sample_motion
    from flexjax.params import PlantParams
    from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
    from flexjax.trajectories import PaperCircle

    params = PlantParams()
    constants = model_constants(params)
    scenario = sample_motion(PaperCircle(rest=0.0), params.geometry, params.dt, params.substeps)
    drive = rigid_drive(scenario, constants)
    n_steps = int(round(horizon_s / params.dt))
    drive = jax.tree.map(lambda x: x[:n_steps], drive)
    # EMC itself (MODEL.md §6): LQR mode-1 gains for λ, scaled by the paper's ratios (22).
    gains = emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING)
    return params, constants, drive, gains


def initial_states(constants, batch: int, seed: int = 0):
    from flexjax.plant import PlantState

    rng = np.random.default_rng(seed)
    q_dot = rng.normal(scale=1e-3, size=(batch, *constants.omega.shape))
    return PlantState(q=jnp.zeros_like(q_dot), q_dot=jnp.asarray(q_dot))


def _forward_fn(constants, drive, gains, mesh=None):
    from flexjax.control.modal import modal_feedback
    from flexjax.rollout import record_nothing, rollout_batch

    def forward(state0):
        result = rollout_batch(
            constants, drive, modal_feedback, gains, None, state0, record_nothing,
            in_axes={"initial_state": 0}, mesh=mesh,
        )  # fmt: skip
        return result.state

    return forward


def measure_plant(batches, devices: int = 1) -> dict:
    """Steps/s at each batch size on `devices` host devices (rollout_batch with a mesh)."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    _, constants, drive, gains = workload()
    n_steps = drive.dq.shape[0]
    mesh = Mesh(np.array(jax.devices()[:devices]), ("batch",)) if devices > 1 else None
    fn = jax.jit(_forward_fn(constants, drive, gains, mesh))
    results = {}
    for batch in batches:
        state0 = initial_states(constants, batch)
        if mesh is not None:
            state0 = jax.device_put(state0, NamedSharding(mesh, P("batch")))
        start = time.perf_counter()
        compiled = fn.lower(state0).compile()
        compile_s = time.perf_counter() - start
        seconds = best_time(compiled, state0)
        results[batch] = {
            "steps_per_s": batch * n_steps / seconds,
            "run_s": seconds,
            "compile_s": compile_s,
        }
        _log(f"  {devices} device(s), batch {batch}: {results[batch]['steps_per_s']:.3e} steps/s")
    return results


def measure_sharded(devices: int, batches) -> dict:
    """Run `measure_plant` in a subprocess with `devices` forced host devices."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    cmd = [
        sys.executable,
        "-m",
        "flexjax.bench",
        "--worker-devices",
        str(devices),
        "--batches",
        ",".join(map(str, batches)),
    ]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"sharded worker failed ({out.returncode}): {out.stderr[-2000:]}")
    sys.stderr.write(out.stderr)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    return {part: {int(k): v for k, v in rows.items()} for part, rows in report.items()}


def measure_speedups(devices: int, batches, repeats: int) -> dict:
    """Run time on one device over run time on `devices` (rollout_batch with a mesh), at
    each batch, `repeats` times: the two timed alternately, so that load elsewhere on
    the machine slows both sides of a ratio rather than one. Returns {batch: [ratio,
    ...]}; the caller reports the median."""
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    _, constants, drive, gains = workload()
    mesh = Mesh(np.array(jax.devices()[:devices]), ("batch",))
    one = jax.jit(_forward_fn(constants, drive, gains, None))
    many = jax.jit(_forward_fn(constants, drive, gains, mesh))
    ratios = {}
    for batch in batches:
        state0 = initial_states(constants, batch)
        state_sharded = jax.device_put(state0, NamedSharding(mesh, P("batch")))
        one_c, many_c = one.lower(state0).compile(), many.lower(state_sharded).compile()
        ratios[batch] = []
        for _ in range(repeats):
            single_s = best_time(one_c, state0, repeats=2)
            sharded_s = best_time(many_c, state_sharded, repeats=2)
            ratios[batch].append(single_s / sharded_s)
        _log(f"  speedup at batch {batch}: " + ", ".join(f"{r:.2f}" for r in ratios[batch]))
    return ratios


def measure_numpy(batch: int, n_steps: int = 200) -> float:
    from flexjax.reference import ReferencePlant, rigid_force_table
    from flexjax.trajectories import PaperCircle

    params, constants, _, gains = workload()
    plant = ReferencePlant(constants, gains)
    times = np.arange(2 * n_steps + 1) * params.dt / 2
    force, beta_d_sq = rigid_force_table(PaperCircle(rest=0.0), params.geometry, constants, times)
    state0 = initial_states(constants, batch)
    q = np.moveaxis(np.asarray(state0.q), 0, -1).copy()
    v = np.moveaxis(np.asarray(state0.q_dot), 0, -1).copy()
    start = time.perf_counter()
    plant.rk4(q, v, params.dt, force, beta_d_sq)
    return batch * n_steps / (time.perf_counter() - start)


def measure_scipy(n_samples: int = 100) -> float:
    from flexjax.reference import ReferencePlant, rigid_force_table
    from flexjax.trajectories import PaperCircle

    params, constants, drive, gains = workload()
    plant = ReferencePlant(constants, gains)
    duration = n_samples * params.control_period
    times = np.linspace(0.0, duration, int(round(duration / params.dt)) * 10 + 1)
    force, beta_d_sq = rigid_force_table(PaperCircle(rest=0.0), params.geometry, constants, times)
    state0 = initial_states(constants, 1)
    q, v = np.asarray(state0.q[0]), np.asarray(state0.q_dot[0])
    omega = np.asarray(constants.omega)
    q_scale = np.full(q.size, 1e-5)  # |q| of the paper circle is ~1e-5 (w ≈ 0.1 mm)
    scale = np.concatenate([q_scale, q_scale * omega.ravel()])
    start = time.perf_counter()
    plant.scipy_dop853(q, v, params.control_period, n_samples, times, force, beta_d_sq, scale)
    seconds = time.perf_counter() - start
    return n_samples * params.substeps / seconds


def measure_grad(batch: int = 256) -> dict:
    """Value-and-grad of a whole-trajectory loss w.r.t. the gains, over the forward time."""
    from flexjax.control.modal import modal_feedback
    from flexjax.plant import patch_deflection
    from flexjax.rollout import rollout_batch

    _, constants, drive, gains = workload()
    state0 = initial_states(constants, batch)

    def deflection_sq(c, sample):
        return jnp.sum(patch_deflection(c, sample.state.q) ** 2)

    def loss(gain_vector, state):
        g = gains.replace(g_q=gain_vector[0], g_v=gain_vector[1])
        result = rollout_batch(
            constants,
            drive,
            modal_feedback,
            g,
            None,
            state,
            deflection_sq,
            in_axes={"initial_state": 0},
        )
        return jnp.mean(jnp.sum(result.recorded, axis=-1))

    x = jnp.stack([gains.g_q, gains.g_v])
    forward = jax.jit(loss)
    both = jax.jit(jax.value_and_grad(loss))
    forward(x, state0).block_until_ready()
    jax.block_until_ready(both(x, state0))
    t_forward = best_time(forward, x, state0)
    t_both = best_time(both, x, state0)
    return {
        "grad_over_forward": t_both / t_forward,
        "grad_batch_size": batch,
        "grad_forward_s": t_forward,
        "grad_value_and_grad_s": t_both,
    }


def run(quick: bool = False) -> dict:
    report: dict = {"skipped": {}}
    report["dtype"] = str(jnp.result_type(float))
    report["horizon_s"] = HORIZON_S
    report["jax_version"] = jax.__version__
    report["cpu_count"] = os.cpu_count()
    start = time.perf_counter()
    workload()
    # Sampling the trajectory and integrating its forcing, compilation included (once).
    report["scenario_s"] = time.perf_counter() - start
    batches = (256, 1024) if quick else DEFAULT_BATCHES
    _log("JAX plant, one device:")
    single = measure_plant(batches, devices=1)
    best1 = max(single, key=lambda b: single[b]["steps_per_s"])
    report["plant_steps_per_s_1dev"] = single[best1]["steps_per_s"]
    report["batch_size_1dev"] = best1
    report["compile_s"] = single[best1]["compile_s"]
    report["batch_scan_1dev"] = {str(b): r["steps_per_s"] for b, r in single.items()}
    devices = max(1, os.cpu_count() or 1)
    report["plant_steps_per_s"], report["batch_size"] = report["plant_steps_per_s_1dev"], best1
    report["plant_steps_method"] = "one host device"
    if devices > 1:
        _log(f"JAX plant, {devices} host devices (subprocess):")
        worker = measure_sharded(devices, (256, 1024, 2048) if quick else SHARDED_BATCHES)
        sharded = worker["sharded"]
        best = max(sharded, key=lambda b: sharded[b]["steps_per_s"])
        if sharded[best]["steps_per_s"] > report["plant_steps_per_s"]:
            report["plant_steps_per_s"], report["batch_size"] = sharded[best]["steps_per_s"], best
            report["plant_steps_method"] = (
                f"batch sharded over {devices} host devices with rollout_batch(mesh=...) "
                f"(shard_map; --xla_force_host_platform_device_count={devices})"
            )
        report["batch_scan_sharded"] = {str(b): r["steps_per_s"] for b, r in sharded.items()}
        for batch, ratios in worker["speedups"].items():
            suffix = "" if batch == 1024 else f"_batch{batch}"
            report[f"sharded_speedup_{devices}dev{suffix}"] = float(np.median(ratios))
            report[f"sharded_speedup_{devices}dev{suffix}_runs"] = ratios
    _log("NumPy RK4 ...")
    report["numpy_rk4_steps_per_s"] = measure_numpy(
        report["batch_size"], n_steps=50 if quick else 200
    )
    report["numpy_batch_size"] = report["batch_size"]
    report["ratio_vs_numpy"] = report["plant_steps_per_s"] / report["numpy_rk4_steps_per_s"]
    try:
        import scipy  # noqa: F401

        _log("SciPy DOP853 ...")
        report["scipy_steps_per_s"] = measure_scipy(n_samples=30 if quick else 100)
        report["ratio_vs_scipy"] = report["plant_steps_per_s"] / report["scipy_steps_per_s"]
    except ImportError as error:
        report["skipped"]["scipy_steps_per_s"] = report["skipped"]["ratio_vs_scipy"] = (
            f"scipy not installed ({error}); pip install 'flexjax[dev]'"
        )
    _log("value-and-grad ...")
    # The headline is one trajectory, as issue 2 defines it; batch 256 is the tuning case.
    single_grad = measure_grad(1)
    report["grad_over_forward"] = single_grad["grad_over_forward"]
    report["grad_forward_s"] = single_grad["grad_forward_s"]
    report["grad_batch_size"] = 1
    batch_grad = measure_grad(64 if quick else 256)
    report[f"grad_over_forward_batch{batch_grad['grad_batch_size']}"] = batch_grad[
        "grad_over_forward"
    ]
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--json", action="store_true", help="print the JSON object only (the default output)"
    )
    parser.add_argument(
        "--quick", action="store_true", help="smaller batches and baselines (for CI)"
    )
    parser.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    parser.add_argument("--worker-devices", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--batches", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", not args.float32)
    if args.worker_devices:
        batches = tuple(int(b) for b in args.batches.split(","))
        sharded = measure_plant(batches, devices=args.worker_devices)
        # One device of the same process, for the speedup at equal batch (issue 8).
        speedup_batches = tuple(b for b in SPEEDUP_BATCHES if b in batches)
        speedups = measure_speedups(args.worker_devices, speedup_batches, SPEEDUP_REPEATS)
        print(json.dumps({"sharded": sharded, "speedups": speedups}))
        return
    report = run(quick=args.quick)
    print(
        json.dumps(
            {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in report.items()
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
