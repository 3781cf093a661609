"""Command line: one scenario → trace file + summary.

    python -m flexjax.simulate --scenario paper-circle --controller none --out trace.npz

Every flag has a default (the paper circle, no control, float64). Lengths on the command
line and in the summary are labelled; the trace itself is SI.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

SCENARIOS = ("paper-circle", "point-to-point", "random-smooth")
CONTROLLERS = ("none", "imsc", "emc", "emc-online", "mimsc", "dvf", "ppf", "constant")
DEFAULT_OUT = "results/simulate/trace.npz"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m flexjax.simulate", description=__doc__.splitlines()[0]
    )
    p.add_argument("--scenario", choices=SCENARIOS, default="paper-circle")
    p.add_argument("--controller", choices=CONTROLLERS, default="none")
    p.add_argument(
        "--voltage", type=float, default=10.0, help="V on every actuator (--controller constant)"
    )
    p.add_argument(
        "--preset",
        default="paper-simulation",
        help="parameter preset (flexjax.params.PRESETS); paper-simulation and paper-experiment "
        "also select the controller preset of MODEL.md §6",
    )
    p.add_argument(
        "--velocity",
        choices=("ideal", "estimated"),
        default="ideal",
        help="modal velocity: exact sensor rate (privileged) or filtered difference",
    )
    p.add_argument("--weighting", type=float, default=3.39e-3, help="LQR weighting λ (IMSC, EMC)")
    p.add_argument(
        "--gains",
        default=None,
        metavar="FILE",
        help="tuned modal gains (JSON of flexjax.gains_file, e.g. from train.tune): modal "
        "feedback with these g_q, g_v (--controller none, emc or imsc)",
    )
    p.add_argument(
        "--noise", type=float, default=0.0, help="sensor noise σ in V (seeded by --seed)"
    )
    p.add_argument("--delay", type=int, default=0, help="controller delay in whole samples")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"trace file (.npz); default {DEFAULT_OUT}")
    p.add_argument(
        "--duration", type=float, default=None, help="run length in s (default: the scenario's)"
    )
    p.add_argument("--rsim", type=int, default=None, help="simulated modes per link (default 5)")
    p.add_argument("--dt", type=float, default=None, help="plant step in s (default 1e-4)")
    p.add_argument(
        "--control-period", type=float, default=None, help="controller period in s (default = dt)"
    )
    p.add_argument("--t-ramp", type=float, default=1e-3, help="paper circle start/stop ramp in s")
    p.add_argument("--n-rev", type=int, default=5, help="paper circle revolutions")
    p.add_argument("--rest", type=float, default=0.3, help="rest after the motion in s")
    p.add_argument("--seed", type=int, default=0, help="random-smooth trajectory seed")
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    return p


def _params(args):
    from flexjax.params import preset

    params = preset(args.preset)
    modal = params.modal
    if args.rsim is not None:
        modal = dataclasses.replace(modal, r_sim=args.rsim, r_ctrl=min(modal.r_ctrl, args.rsim))
    dt = params.dt if args.dt is None else args.dt
    period = dt if args.control_period is None else args.control_period
    return params.replace(modal=modal, dt=dt, control_period=period)


def _trajectory(args):
    from flexjax.geometry import HOME_POSE
    from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

    if args.scenario == "paper-circle":
        return PaperCircle(n_rev=args.n_rev, t_ramp=args.t_ramp, rest=args.rest)
    if args.scenario == "point-to-point":
        start = jnp.asarray(HOME_POSE)
        return PointToPoint(
            start=start, end=start + jnp.asarray([0.02, 0.01, 0.0]), move_time=0.1, rest=args.rest
        )
    return RandomSmooth.sample(jax.random.key(args.seed), rest=args.rest)


def _controller(args, constants, drive):
    """(controller, params, state, description, modal filter or None)."""
    from flexjax.control import ModalGains, constant_voltage, delayed, delayed_init
    from flexjax.control.emc import OnlineEMC
    from flexjax.presets import make_controller

    if args.gains is not None:
        return _tuned_controller(args, constants)
    if args.controller == "constant":
        volts = jnp.full((3, constants.n_patches), args.voltage, dtype=constants.omega.dtype)
        setup = (constant_voltage, volts, None, {"name": "constant", "voltage_V": args.voltage})
    else:
        preset = args.preset if args.preset == "paper-experiment" else "paper-simulation"
        made = make_controller(
            args.controller,
            constants,
            drive,
            r_ctrl=_r_ctrl(args),
            weighting=args.weighting,
            velocity=args.velocity,
            preset=preset,
        )
        setup = (made.controller, made.params, made.state, made.description)
    controller, params, state, description = setup
    modal = params.base if isinstance(params, OnlineEMC) else params
    modal_filter = modal.filter if isinstance(modal, ModalGains) else None
    if args.delay:
        state = delayed_init(state, args.delay, constants.n_patches, constants.omega.dtype)
        controller = delayed(controller)
        description = dict(description, delay_samples=args.delay)
    return controller, params, state, description, modal_filter


def _tuned_controller(args, constants):
    """Modal feedback with the gains of `args.gains` (refused if tuned for another plant)."""
    from flexjax.control import delayed, delayed_init, modal_feedback
    from flexjax.gains_file import load_gains

    if args.controller not in ("none", "emc", "imsc"):
        raise ValueError(
            f"--gains sets modal gains; it cannot be used with --controller {args.controller}"
        )
    tuned = load_gains(args.gains, constants)
    params = tuned.modal_gains(constants, velocity=args.velocity)
    state = params.init_state()
    description = {
        "name": tuned.name,
        "gains_file": str(args.gains),
        "gains_library_version": tuned.library_version,
        "velocity": args.velocity,
        "tuned_velocity": tuned.velocity,
        "r_ctrl": tuned.r_ctrl,
        "g_q": tuned.g_q.tolist(),
        "g_v": tuned.g_v.tolist(),
    }
    controller = modal_feedback
    if args.delay:
        state = delayed_init(state, args.delay, constants.n_patches, constants.omega.dtype)
        controller = delayed(controller)
        description = dict(description, delay_samples=args.delay)
    return controller, params, state, description, params.filter


def _r_ctrl(args) -> int:
    from flexjax.params import preset

    return preset(args.preset).modal.r_ctrl


def summary(trace: dict) -> str:
    w = np.abs(trace["w_patch"]) * 1e3  # (N, 3, m) mm
    vs = np.abs(trace["v_sensor"])
    lines = [f"t = 0 … {trace['t'][-1]:.4g} s, {len(trace['t'])} samples"]
    lines.append("max |w| at patch centres (mm):")
    header = "        " + "".join(f"  patch {k + 1:<6d}" for k in range(w.shape[2]))
    lines.append(header)
    for i in range(3):
        lines.append(
            f"  link {i + 1}" + "".join(f"  {w[:, i, k].max():<12.5f}" for k in range(w.shape[2]))
        )
    lines.append("max |V_s| per link (V): " + ", ".join(f"{vs[:, i].max():.4g}" for i in range(3)))
    lines.append(f"max |V_a| (V): {np.abs(trace['v_act']).max():.4g}")
    meta = trace["meta"] if isinstance(trace["meta"], dict) else {}
    if meta.get("diverged"):
        lines.append(f"DIVERGED at t = {meta['diverged_at_s']:.6g} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # A script may set JAX's configuration; the library never does.
    jax.config.update("jax_enable_x64", not args.float32)
    import flexjax
    from flexjax.constants import model_constants
    from flexjax.control.modal import modal_coordinates
    from flexjax.drive import rigid_drive, sample_motion
    from flexjax.kinematics import UnreachableError
    from flexjax.loop import SensorNoise
    from flexjax.plant import sensor_voltages
    from flexjax.rollout import rollout
    from flexjax.trace import build_trace, load_trace, save_trace
    from flexjax.trajectories import describe_trajectory

    try:
        params = _params(args)
    except ValueError as error:
        print(f"error: bad parameters: {error}", file=sys.stderr)
        return 2
    trajectory = _trajectory(args)
    constants = model_constants(params)
    try:
        motion = sample_motion(
            trajectory, params.geometry, params.dt, params.substeps, args.duration
        )
    except (UnreachableError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    drive = rigid_drive(motion, constants)
    try:
        controller, controller_params, controller_state, controller_meta, modal_filter = (
            _controller(args, constants, drive)
        )
    except ValueError as error:
        print(f"error: bad controller settings: {error}", file=sys.stderr)
        return 2
    noise = None
    if args.noise:
        if not (math.isfinite(args.noise) and args.noise > 0):
            print(f"error: --noise must be a positive σ in V, got {args.noise!r}", file=sys.stderr)
            return 2
        noise = SensorNoise(
            sigma=jnp.asarray(args.noise, constants.omega.dtype), key=jax.random.key(args.seed)
        )
    start = time.perf_counter()
    run = jax.jit(rollout, static_argnames=("controller", "record", "unroll"))
    result = run(constants, drive, controller, controller_params, controller_state, noise=noise)
    jax.block_until_ready(result)
    elapsed = time.perf_counter() - start
    meta = {
        "library": "flexjax",
        "version": flexjax.__version__,
        "jax_version": jax.__version__,
        "dtype": str(constants.omega.dtype),
        "scenario": {
            "name": args.scenario,
            "trajectory": describe_trajectory(trajectory),
            "duration_s": float(motion.t_samples[-1]),
        },
        "controller": dict(controller_meta, noise_sigma_V=args.noise),
        "params": dataclasses.asdict(params),
    }
    q_hat = None
    if modal_filter is not None:
        # The controller's estimate, from the trace's sensor voltages (measured, with noise,
        # at the samples; the final row is the noise-free end state).
        v_sensor = np.concatenate(
            [
                np.asarray(result.recorded.v_sensor),
                np.asarray(sensor_voltages(constants, result.state.q))[None],
            ]
        )
        q_hat = np.asarray(modal_coordinates(modal_filter, v_sensor))
    trace = build_trace(motion, constants, result, meta, q_hat=q_hat)
    path = save_trace(args.out, trace)
    print(summary(load_trace(path)))
    print(f"trace written to {path} ({elapsed:.2f} s incl. compilation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
