"""The controller families of the benchmark's fronts, each with its effort knob.

- `paper_emc` and `imsc` over the LQR weighting λ (`LAMBDAS`: a log grid from 10 down to
  1e−6, half a decade apart, swept from the least voltage down to the first λ at which a
  member diverges, `train.fronts.sweep`). paper EMC's ratios come from the uncontrolled
  paper circle at the suite's conditions, as for the paper's λ.
- `ff_emc` over the feedforward's scale κ (`FF_SCALES`, 0.01 … 1): κ × the model-based
  canceller from the member's planned motion (P = 0) plus paper EMC at the paper's λ.
- `tuned_emc` over the objective's effort weight (`TUNING_EFFORTS`): EMC tuned by
  gradient descent through whole trajectories (`train.benchmark.tune_emc`) with the
  objective's `effort` set to each value, from paper EMC's gains. The tuned gains are a
  committed artefact (`train/benchmark_sets/<version>_tuned_emc.json`), read back
  exactly; `--retune` (or a missing entry) tunes again and writes the file given.

The objective's effort term is effort · mean((V/V_ref)²) per second; with V_ref = 10 V
and 1 ms periods it equals the bound's e ΣV² at e = effort × 1.1e−6 /V², i.e. a set
multiplier μ = e n / loss_vib_none ≈ 0.013 × effort / loss_vib_none on a 1.301 s member
(n = 11,709 values): about 0.004 × effort on the paper circle and 0.06 × effort on a
random smooth member. The default 0.1 barely prices voltage; 1e4 prices it about as the
bound's floor does near 0.03–0.1 V.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from train.files import write_json

__all__ = [
    "FF_SCALES",
    "LAMBDAS",
    "feedforward_family",
    "TUNING_EFFORTS",
    "lambda_candidate",
    "lambda_family",
    "load_tuned",
    "tuned_candidates",
    "tuned_path",
]

LAMBDAS = tuple(float(x) for x in np.logspace(1.0, -6.0, 15))
FF_SCALES = tuple(float(x) for x in np.logspace(-2.0, 0.0, 9))  # ff_emc's κ, least first
TUNING_EFFORTS = (0.1, 100.0, 1000.0, 10000.0)  # the first is the objective's default


def lambda_family(
    suite: Any, family: str, velocity: str = "estimated", privileged: bool = False
) -> Callable[[float], Any]:
    """λ → the `train.harness.Classical` of `family` ("paper_emc" or "imsc") with the
    suite's modes, `velocity` ("estimated", or the privileged "ideal") and filter cutoff.
    paper EMC's ratios (eq. 22, from the uncontrolled paper circle at the suite's
    conditions; `flexjax.presets.paper_simulation_emc`) do not depend on λ: they are
    computed once, here."""
    import flexjax as fj
    from flexjax.control import modal_feedback
    from flexjax.control.emc import emc_gains, emc_ratios, imsc_gains
    from flexjax.presets import uncontrolled_energies
    from train.harness import Classical

    c = suite.nominal
    r_ctrl = suite.config.controlled_modes(c)
    cutoff = suite.config.velocity_cutoff_hz()
    if family == "imsc":

        def gains(weighting: float) -> Any:
            return imsc_gains(c, r_ctrl, weighting, velocity, cutoff)
    elif family == "paper_emc":
        p = suite.params
        motion = fj.sample_motion(fj.PaperCircle(), p.geometry, p.dt, p.substeps)
        ratios = emc_ratios(uncontrolled_energies(c, fj.rigid_drive(motion, c), r_ctrl),
                            c.omega[:, :r_ctrl])  # fmt: skip

        def gains(weighting: float) -> Any:
            return emc_gains(c, ratios, weighting=weighting, velocity=velocity, cutoff_hz=cutoff)
    else:
        raise ValueError(f"no λ family {family!r}; choose 'paper_emc' or 'imsc'")

    def candidate(weighting: float) -> Any:
        g = gains(weighting)
        return Classical(modal_feedback, g, g.init_state(), privileged=privileged)

    return candidate


def lambda_candidate(suite: Any, family: str, weighting: float) -> Any:
    """`lambda_family(suite, family)` at λ = `weighting` ("estimated" velocity)."""
    return lambda_family(suite, family)(weighting)


def feedforward_family(suite: Any, r_ff: int = 3) -> Callable[[float], Any]:
    """`ff_emc` at scale κ: κ × the model-based canceller of modes 1 … `r_ff`
    (`flexjax.control.feedforward`, from each member's planned motion and the nominal
    plant, P = 0; κ scales its synthesizer, so its voltages) plus paper EMC's feedback at
    the paper's λ; returns κ → the `train.harness.Classical`. κ = 1 cancels the modelled
    forcing; smaller κ spend less voltage, which traces the family's front. The members'
    plans are built once per set."""
    import jax

    import flexjax as fj
    from flexjax.control import feedforward_params, modal_feedback, with_feedback
    from flexjax.presets import SIMULATION_WEIGHTING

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


def tuned_path(version: str) -> Path:
    """The committed tuned-gains artefact of a frozen test-set version."""
    from train.testset import SETS

    return SETS / f"{version}_tuned_emc.json"


def load_tuned(path: Path) -> dict[str, Any]:
    """The artefact's entries (effort as text → {"g_q", "g_v", "tuning"}), {} if absent."""
    if not path.is_file():
        return {}
    return json.loads(path.read_text()).get("efforts", {})


def _plain(value: Any) -> Any:
    """JSON for NumPy and JAX values in a tuning summary."""
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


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
    tuned ones are written (with those read) to `write` (None: `artefact`)."""
    from train.benchmark import tune_emc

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
        write_json(target, {"format": "flexjax-tuned-emc", "efforts": entries}, default=_plain)
    return out, {k: v["tuning"] for k, v in entries.items()}
