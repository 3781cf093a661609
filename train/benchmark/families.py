"""The builders of the benchmark's controller families and their knob grids (the
registry, `train.benchmark.registry`, names each family with its grid and builder):

- `lambda_family` (in `train.harness.designs`): paper EMC and IMSC over the LQR
  weighting λ (`LAMBDAS`, least voltage first);
- `feedforward_family`: κ × the model-based canceller from the member's planned motion
  (P = 0) plus paper EMC at the paper's λ, over κ (`FF_SCALES`);
- `lqg_family`: the stationary LQG with preview P over its effort e (`LQG_EFFORTS`,
  1/V² per period and patch, the bound's unit; one e for every member);
- `lqg_allocated_family` and `horizon_families`: the privileged families over the set
  multiplier μ (the bound's floor unit: member i's effort e_i = μ loss_vib_none,i / n_i);
- `tuned_candidates`: EMC tuned at each effort weight of the objective
  (`TUNING_EFFORTS`), read from the committed artefact (`tuned_path`) unless retuned.

How the objective's effort weight relates to the bound's effort: docs/benchmark.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import flexjax as fj
from flexjax.control import feedforward_params, modal_feedback, with_feedback
from flexjax.control.horizon import (
    Replay,
    horizon_gains,
    horizon_lqg,
    horizon_lqg_params,
    horizon_problem,
    optimal_voltages,
    replay,
)
from flexjax.control.lqg import LQGState, lqg, lqg_model, lqg_params, plan_forcing
from flexjax.presets import SIMULATION_WEIGHTING

from ..files import array_value, expect, read_json, write_json
from ..harness import Classical
from ..harness.designs import lambda_candidate
from ..learners.emc import tune_emc
from .testset import SETS

__all__ = [
    "FF_SCALES",
    "LAMBDAS",
    "LQG_EFFORTS",
    "LQG_FORCE_NOISE",
    "LQG_PREVIEWS",
    "LQG_MULTIPLIERS",
    "PRIVILEGED_MULTIPLIERS",
    "feedforward_family",
    "horizon_families",
    "nominal_problems",
    "TUNING_EFFORTS",
    "load_tuned",
    "lqg_allocated_family",
    "lqg_family",
    "tuned_candidates",
    "tuned_path",
]

LAMBDAS = tuple(float(x) for x in np.logspace(1.0, -6.0, 15))
FF_SCALES = tuple(float(x) for x in np.logspace(-2.0, 0.0, 9))  # ff_emc's κ, least first
TUNING_EFFORTS = (0.1, 100.0, 1000.0, 10000.0)  # the first is the objective's default
# The privileged families' set multiplier μ (per V², as the bound's floor), least voltage
# first.
PRIVILEGED_MULTIPLIERS = tuple(float(x) for x in np.logspace(2.0, -3.0, 11))
# LQG's effort e (1/V² per period and patch, the bound's unit), least voltage first, and
# its filter's process noise σ_f, chosen on validation members by `train.lqg_design`.
LQG_EFFORTS = tuple(float(x) for x in np.logspace(-2.0, -8.0, 25))  # a quarter decade apart
LQG_PREVIEWS = (0, 10)  # the headline previews P (MODEL.md §7)
LQG_FORCE_NOISE = 1e-4
# The allocated LQG's set multiplier μ (per V²), a quarter decade apart, least voltage first.
LQG_MULTIPLIERS = tuple(float(x) for x in np.logspace(2.0, -3.0, 21))


def feedforward_family(suite: Any, r_ff: int = 3) -> Callable[[float], Any]:
    """`ff_emc` at scale κ: κ × the model-based canceller of modes 1 … `r_ff`
    (`flexjax.control.feedforward`, from each member's planned motion and the nominal
    plant, P = 0; κ scales its synthesizer, so its voltages) plus paper EMC's feedback at
    the paper's λ; returns κ → the `train.harness.Classical`. κ = 1 cancels the modelled
    forcing; smaller κ spend less voltage, which traces the family's front. The members'
    plans are built once per set."""

    feedback = lambda_candidate(suite, "paper_emc", SIMULATION_WEIGHTING)
    plans: dict[str, Any] = {}

    def plan(s: Any) -> Any:
        if s.name not in plans:
            p = suite.params
            ff = [feedforward_params(suite.nominal, fj.sample_motion(t, p.geometry, p.dt, p.substeps), r_ff)
                  for t in s.trajectories]  # fmt: skip
            plans[s.name] = jax.tree.map(lambda *x: jnp.stack(x), *ff)
        return plans[s.name]

    def candidate(scale: float) -> Any:
        def member_inputs(_suite: Any, s: Any) -> tuple[Any, Any]:
            ff = plan(s)
            ff = ff.replace(synthesizer=scale * ff.synthesizer)
            fb_params, fb_state = jax.tree.map(
                lambda x: jnp.broadcast_to(x, (s.size, *jnp.shape(x))),
                (feedback.params, feedback.state),
            )
            return (ff, fb_params), (jnp.zeros(s.size, jnp.int32), fb_state)

        return dataclasses.replace(feedback, controller=with_feedback(modal_feedback),
                                   params=None, state=None, member_inputs=member_inputs)  # fmt: skip

    return candidate


def lqg_set_forcing(suite: Any, s: Any, modes: int | None = None) -> tuple[Any, Any]:
    """(w (B, N_c + 1, 3, 2r), w̃ (B, N_c + 1, 3, 2r)): `flexjax.control.lqg.plan_forcing`
    of each member of set `s`, from its planned motion on the suite's nominal plant."""

    c, p = suite.nominal, suite.params
    per = [plan_forcing(c, fj.sample_motion(t, p.geometry, p.dt, p.substeps), modes)
           for t in s.trajectories]  # fmt: skip
    return jnp.stack([w for w, _ in per]), jnp.stack([h for _, h in per])


def lqg_family(
    suite: Any, preview: int = 0, force_noise: float | None = None, modes: int | None = None
) -> Callable[[float], Any]:
    """`lqg` with declared preview P = `preview` at effort e (1/V² per period and patch,
    the bound's unit; one e for every member): the stationary LQG with preview of
    `flexjax.control.lqg`, designed on the nominal plant for the suite's objective and
    sensor noise, with process noise `force_noise` (None: `LQG_FORCE_NOISE`) and `modes`
    modelled modes (None: all simulated); its feedforward reads each member's planned
    motion (samples n … n+P).
    Returns e → the `train.harness.Classical`. The model (one compilation of the
    kernel's period map) and the members' forcing are built once."""

    c = suite.nominal
    sensor_noise = max(float(suite.config.sensor_noise), 1e-4)  # the filter needs σ > 0
    force_noise = LQG_FORCE_NOISE if force_noise is None else force_noise
    model = lqg_model(c, modes, suite.config.weights)
    forcing: dict[str, Any] = {}

    def plans(s: Any) -> Any:
        if s.name not in forcing:
            forcing[s.name] = lqg_set_forcing(suite, s, model.modes)
        return forcing[s.name]

    def candidate(effort: float) -> Any:
        shared = lqg_params(c, None, effort, preview=preview, modes=modes,
                            sensor_noise=sensor_noise, force_noise=force_noise,
                            model=model)  # fmt: skip

        def member_inputs(_suite: Any, s: Any) -> tuple[Any, Any]:
            w, w_held = plans(s)
            params = jax.tree.map(lambda x: jnp.broadcast_to(x, (s.size, *jnp.shape(x))), shared)
            params = params.replace(w=w, w_held=w_held)
            state = jax.tree.map(
                lambda x: jnp.broadcast_to(x, (s.size, *jnp.shape(x))), shared.init_state()
            )
            assert isinstance(state, LQGState)
            return params, state

        return Classical(lqg, None, None, member_inputs=member_inputs)

    return candidate


def nominal_problems(suite: Any) -> Callable[[Any], list[Any]]:
    """s → each member's `flexjax.control.horizon.HorizonProblem` on the nominal plant
    along its planned motion (the kernel's period maps; built once per set)."""

    c, p = suite.nominal, suite.params
    problems: dict[str, list[Any]] = {}

    def members(s: Any) -> list[Any]:
        if s.name not in problems:
            problems[s.name] = [
                horizon_problem(c, fj.rigid_drive(fj.sample_motion(t, p.geometry, p.dt, p.substeps), c),
                                None, suite.config.weights)
                for t in s.trajectories
            ]  # fmt: skip
        return problems[s.name]

    return members


def lqg_allocated_family(
    suite: Any, preview: int = 10, problems: Callable[[Any], list[Any]] | None = None
) -> Callable[[float], Any]:
    """`lqg_family` with the bound's allocation of effort over the members, at a set
    multiplier μ (per V²): member i's effort e_i = μ · loss_vib_none,i / n_i, the
    floor's own weights, with loss_vib_none,i of the member's whole plan on the nominal
    plant. Privileged (it knows the whole plan's uncontrolled loss; its gains are still
    the causal LQG's with preview P): it shows how much of a set's shortfall is the
    allocation of voltage between members rather than the controller.
    `problems`: a shared `nominal_problems(suite)` (None: built here)."""

    c = suite.nominal
    sensor_noise = max(float(suite.config.sensor_noise), 1e-4)
    model = lqg_model(c, None, suite.config.weights)
    members = nominal_problems(suite)

    forcing: dict[str, tuple[Any, Any]] = {}

    def plans(s: Any) -> tuple[Any, Any]:
        if s.name not in forcing:
            forcing[s.name] = lqg_set_forcing(suite, s, model.modes)
        return forcing[s.name]

    def candidate(multiplier: float) -> Any:
        def member_inputs(_suite: Any, s: Any) -> tuple[Any, Any]:
            per = [lqg_params(c, None, q.effort(multiplier), preview=preview,
                              sensor_noise=sensor_noise, force_noise=LQG_FORCE_NOISE,
                              model=model)
                   for q in members(s)]  # fmt: skip
            w, w_held = plans(s)
            stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
            return stack(per).replace(w=w, w_held=w_held), stack([x.init_state() for x in per])

        return Classical(lqg, None, None, privileged=True, member_inputs=member_inputs)

    return candidate


def horizon_families(
    suite: Any, problems: Callable[[Any], list[Any]] | None = None
) -> dict[str, Callable[[float], Any]]:
    """The two privileged families on the whole known trajectory, designed on the nominal
    plant (`flexjax.control.horizon`), at a set multiplier μ (per V², the bound's floor
    unit: member i's effort e_i = μ · loss_vib_none,i / n_i of the nominal problem):

    - "replay_emc": the nominal bound's voltages (the unconstrained optimum, open loop;
      the amplifier clips it where it exceeds ±V_sat) plus paper EMC at the paper's λ;
    - "lqg_full": the finite-horizon LQG with full preview (time-varying LQ gains, the
      stationary Kalman filter of `lqg_family`), which on the nominal plant without noise
      is the bound's optimum itself.

    Returns name → (μ → `train.harness.Classical`, privileged). Each member's problem
    (the kernel's period maps along its nominal drive) is built once per set
    (`problems`: a shared `nominal_problems(suite)`; None: built here)."""

    c = suite.nominal
    weights = suite.config.weights
    sensor_noise = max(float(suite.config.sensor_noise), 1e-4)
    feedback = lambda_candidate(suite, "paper_emc", SIMULATION_WEIGHTING)
    model = lqg_model(c, None, weights)
    members = nominal_problems(suite) if problems is None else problems

    def stack(trees: list[Any]) -> Any:
        return jax.tree.map(lambda *x: jnp.stack(x), *trees)

    def replay_candidate(multiplier: float) -> Any:

        def member_inputs(_suite: Any, s: Any) -> tuple[Any, Any]:
            volts = [optimal_voltages(q, q.effort(multiplier)) for q in members(s)]
            fb = jax.tree.map(lambda x: jnp.broadcast_to(x, (s.size, *jnp.shape(x))),
                              (feedback.params, feedback.state))  # fmt: skip
            params = Replay(voltages=jnp.asarray(np.stack(volts), c.omega.dtype), feedback=fb[0])
            return params, (jnp.zeros(s.size, jnp.int32), fb[1])

        return Classical(replay, None, None, privileged=True, member_inputs=member_inputs)

    def lqg_candidate(multiplier: float) -> Any:
        def member_inputs(_suite: Any, s: Any) -> tuple[Any, Any]:
            per = []
            for q in members(s):
                effort = q.effort(multiplier)
                per.append(horizon_lqg_params(
                    c, None, effort, weights=weights, sensor_noise=sensor_noise,
                    force_noise=LQG_FORCE_NOISE, problem=q, gains=horizon_gains(q, effort),
                    model=model,
                ))  # fmt: skip
            params = stack(per)
            return params, stack([x.init_state() for x in per])

        return Classical(horizon_lqg, None, None, privileged=True, member_inputs=member_inputs)

    return {"replay_emc": replay_candidate, "lqg_full": lqg_candidate}


def tuned_ff_path(version: str) -> Path:
    """The committed tuned FIR feedforward + EMC artefact of a frozen test-set version."""
    return SETS / f"{version}_tuned_ff_emc.json"


def tuned_path(version: str) -> Path:
    """The committed tuned-gains artefact of a frozen test-set version."""

    return SETS / f"{version}_tuned_emc.json"


TUNED_FORMAT = "flexjax-tuned-emc"
_TUNED_FIELDS = ("profile", "g_q", "g_v", "tuning")


def _validate_tuned(payload: dict[str, Any]) -> None:
    for key, entry in expect(payload["efforts"], dict, "efforts").items():
        where = f"efforts[{key!r}]"
        expect(entry, dict, where, _TUNED_FIELDS)
        for name in ("g_q", "g_v"):
            expect(entry[name], list, f"{where}.{name}")
        expect(entry["tuning"], dict, f"{where}.tuning")


def load_tuned(path: Path) -> dict[str, Any]:
    """The artefact's entries (effort as text → {"profile", "g_q", "g_v", "tuning"}), {}
    if absent. Raises `train.files.FileFormatError` naming the file and the problem if it
    is not such an artefact (not JSON, another format tag, an entry or field missing)."""
    if not path.is_file():
        return {}
    return read_json(path, "the tuned EMC gains", tag=TUNED_FORMAT, fields=("efforts",),
                     validate=_validate_tuned)["efforts"]  # fmt: skip


def tuned_candidates(
    suite: Any,
    start: Any,
    efforts: tuple[float, ...] = TUNING_EFFORTS,
    profile: str = "default",
    artefact: Path | None = None,
    retune: bool = False,
    write: Path | None = None,
    log: Callable[[str], None] = print,
) -> tuple[dict[float, Any], dict[str, Any]]:
    """Tuned EMC at each effort weight: effort → `train.harness.Classical`, and the
    tuning summaries. Gains are read from `artefact` unless `retune` or missing there;
    tuned ones are written (with those read) to `write` (None: `artefact`). An unreadable
    `artefact` raises `train.files.FileFormatError` (`load_tuned`) before anything is
    tuned or written."""

    stored = {} if retune or artefact is None else load_tuned(artefact)
    entries, out = {}, {}
    for effort in efforts:
        key = repr(float(effort))
        entry = stored.get(key)
        if entry is not None and entry.get("profile") != profile:
            entry = None  # tuned with another profile's sizes: not this run's artefact
        if entry is None:
            weights = dataclasses.replace(suite.config.weights, effort=float(effort))
            tuned_suite = dataclasses.replace(
                suite, config=dataclasses.replace(suite.config, weights=weights)
            )
            log(f"tuning EMC at effort weight {effort:g}")
            gains, summary = tune_emc(tuned_suite, start.params, profile, log)
            entry = {
                "profile": profile,
                "g_q": np.asarray(gains.g_q).tolist(),
                "g_v": np.asarray(gains.g_v).tolist(),
                "tuning": summary,
            }
        entries[key] = entry
        dtype = start.params.g_q.dtype
        params = start.params.replace(
            g_q=jnp.asarray(entry["g_q"], dtype), g_v=jnp.asarray(entry["g_v"], dtype)
        )
        out[float(effort)] = dataclasses.replace(start, params=params, state=params.init_state())
    target = artefact if write is None else write
    if target is not None and entries != stored:
        write_json(target, {"format": TUNED_FORMAT, "efforts": entries}, default=array_value)
    return out, {k: v["tuning"] for k, v in entries.items()}
