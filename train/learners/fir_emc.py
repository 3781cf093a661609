"""A FIR feedforward tuned jointly with EMC's feedback gains (`tuned_ff_emc`).

    python -m train.tune_ff [--profile default|quick] [--previews 0 10] [--efforts ...]
                            [--retune] [--artefact PATH] [--evaluate]

The controller is `flexjax.control.fir` (taps over the nominal plant's rigid forcing per
unit modal mass of modes 1 … `R_FF`, history `FIR_HISTORY` and the declared preview P)
plus EMC feedback (`flexjax.control.modal_feedback`), summed (`fir_with_feedback`). Tuned
together through whole closed-loop trajectories, for each effort weight e of the
objective (`ObjectiveWeights.effort`):

- the relative taps Θ (H + P + 1, 3, r_ff, r_ff) of `flexjax.control.fir.taps_from_relative`
  (Θ[H] = I is the model-based canceller), in units of `TAPS_UNIT` / (H + P + 1) (Θ =
  unit · θ, so that an Adam step of the profile's learning rate moves the taps' sum over
  the lags by a few per cent of the canceller's, whatever the window), and
- EMC's mode-1 gains and ratios (`flexjax.tuning.EMCTuning`, log-parametrised), from paper
  EMC at the benchmark's conditions (`train.families.lambda_family`, λ = 3.39e−3).

Start: paper EMC's gains and the canceller scaled by the best of `START_SCALES` on the
training batch (0 is no feedforward). Conditions: the benchmark's (`train.harness.
HarnessConfig`: 1 ms control period, "estimated" modal velocity, the suite's sensor noise
σ, 5 mV by default, drawn once per member — common random numbers, so the loss is a
deterministic function of the parameters), the training and validation splits of
`train.tune.build_batches` with `train.benchmark.TUNING_SEED` (MODEL.md §5's plant
spread, half the members disturbed; never a test member), early stopping on the
validation loss (`flexjax.tuning.optimize`).

Each member has its own plan (the features of its trajectory) while the taps and gains
are shared: `ff_emc_losses` is `flexjax.tuning.controller_losses` with the features
batched (`controller_axes`).

The tuned parameters are an artefact (`ARTEFACT`, `train/benchmark_sets/
v1_tuned_ff_emc.json`), keyed by preview and effort and read back unless `retune`;
`tuned_ff_emc_candidates` turns them into `train.harness.Classical` candidates whose
`member_inputs` build each member's features from its trajectory on the nominal plant
(as `train.families.feedforward_family`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

import flexjax as fj
from flexjax._pytree import pytree_dataclass
from flexjax.constants import model_constants
from flexjax.control import modal_filter_matrix
from flexjax.control.fir import (
    FIR,
    canceller_matrix,
    fir_features,
    fir_with_feedback,
    taps_from_relative,
)
from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.drive import sample_motion
from flexjax.loop import SensorNoise
from flexjax.objective import ObjectiveWeights
from flexjax.presets import SIMULATION_WEIGHTING
from flexjax.tuning import (
    EMCParams,
    EMCTuning,
    OptimizerConfig,
    RobustBatch,
    controller_losses,
    optimize,
)

from ..files import array_value, expect, read_json, write_json
from ..harness import Classical, HarnessConfig, Suite, evaluate
from ..harness.designs import lambda_family
from .emc import TUNING_SEED, Profile, build_batches

FIR_HISTORY = 4  # H: past samples each FIR reads (P = 0 can then extrapolate)
R_FF = 3  # modes whose forcing is a feature (as ff_emc's canceller; mode 3 lies above 1 ms Nyquist)
PREVIEWS = (0, 10)  # MODEL.md §7's headline previews, samples
# The effort grid, from the objective's default up (the budgets it spans: docs/benchmark.md).
FF_EFFORTS = tuple(float(x) for x in np.logspace(-1.0, 4.0, 11))  # half a decade apart
START_SCALES = (0.0, 0.1, 0.25, 0.5, 1.0)  # canceller scales tried as the start
TAPS_UNIT = 0.2  # Θ = TAPS_UNIT / (H + P + 1) · θ (`FFEMCTuning.tap_unit`)
ARTEFACT_FORMAT = "flexjax-tuned-ff-emc"
NOISE_STREAM = 0x7F  # folded into the tuning seed for the members' noise keys

PROFILES = {
    # 1.3 s members (1.0 s of motion, 0.3 s of rest) as train.tune's default, with fewer of
    # them (8 scenarios × 2 plant draws, validation 4 × 2) and 40 steps instead of 12 × 2,
    # 6 × 2 and 50, so that both previews at every effort tune in ≤ 12 min on 2 CPU cores.
    "default": Profile(
        horizon_s=1.3,
        rest_s=0.3,
        train_scenarios=8,
        train_plants=2,
        validation_scenarios=4,
        validation_plants=2,
        test_scenarios=1,
        test_plants=1,
        steps=40,
        learning_rate=0.1,
        eval_every=5,
        patience=4,
        checkpoint_every=50,
    ),
    # CI: 0.3 s members, 2 training and 1 validation rollouts, 4 steps.
    "quick": Profile(
        horizon_s=0.3,
        rest_s=0.1,
        train_scenarios=2,
        train_plants=1,
        validation_scenarios=1,
        validation_plants=1,
        test_scenarios=1,
        test_plants=1,
        steps=4,
        learning_rate=0.1,
        eval_every=2,
        patience=2,
        checkpoint_every=None,
    ),
}


# --------------------------------------------------------------------------- parametrisation


@pytree_dataclass
class FFEMCParams:
    """The unconstrained parameters tuned jointly."""

    relative: Array  # (H + P + 1, 3, r_ff, r_ff) θ; the relative taps are Θ = unit · θ
    emc: EMCParams  # EMC's log mode-1 gains and ratios (`flexjax.tuning.EMCTuning`)


@dataclasses.dataclass(frozen=True)
class FFEMCTuning:
    """FIR taps relative to the canceller, plus EMC (hashable: a static argument).

    Θ = unit · θ, taps = `taps_from_relative`(C, Θ) with C = W_a diag(m) of the nominal
    plant; gains = `EMCTuning.gains`. The unit defaults to `TAPS_UNIT` / (H + P + 1): an
    Adam step moves every tap by about the same amount, so the lags' sum (the filter's
    gain at low frequency, what the high effort weights shrink towards 0.01 of the
    canceller's) moves by about `TAPS_UNIT` × the learning rate whatever the window
    (with `TAPS_UNIT` per tap, P = 10's first step overshot a 1e4 effort's optimum 40-fold
    in the loss)."""

    history: int = FIR_HISTORY
    preview: int = 0
    r_ff: int = R_FF
    unit: float | None = None
    emc: EMCTuning = EMCTuning()

    @property
    def window(self) -> int:
        return self.history + self.preview + 1

    @property
    def tap_unit(self) -> float:
        """The unit of θ: `unit`, or `TAPS_UNIT` / (H + P + 1)."""
        return TAPS_UNIT / self.window if self.unit is None else float(self.unit)

    def init(self, gains: ModalGains, scale: float = 1.0) -> FFEMCParams:
        """θ of `scale` × the canceller (Θ[H] = scale · I, the other lags 0) and EMC's
        parameters of `gains`."""
        dtype = gains.g_q.dtype
        relative = jnp.zeros((self.window, 3, self.r_ff, self.r_ff), dtype)
        eye = jnp.broadcast_to(jnp.eye(self.r_ff, dtype=dtype), (3, self.r_ff, self.r_ff))
        relative = relative.at[self.history].set(scale / self.tap_unit * eye)
        return FFEMCParams(relative=relative, emc=self.emc.init(gains))

    def relative_taps(self, params: FFEMCParams) -> Array:
        """Θ (H + P + 1, 3, r_ff, r_ff)."""
        return self.tap_unit * params.relative

    def taps(self, params: FFEMCParams, canceller: Array) -> Array:
        """The FIR's taps (H + P + 1, 3, m, r_ff) from C (3, m, r_ff) (`canceller_matrix`)."""
        return taps_from_relative(canceller, self.relative_taps(params))

    def gains(self, params: FFEMCParams, base: ModalGains) -> ModalGains:
        return self.emc.gains(params.emc, base)

    def controller_params(
        self, params: FFEMCParams, canceller: Array, base: ModalGains, features: Array
    ) -> tuple[FIR, ModalGains]:
        """(FIR, gains) of `fir_with_feedback(modal_feedback)` for the plan `features`
        (N_c + 1, 3, r_ff), or (..., N_c + 1, 3, r_ff) with leading member axes."""
        fir = FIR(
            taps=self.taps(params, canceller),
            features=features,
            history=self.history,
            preview=self.preview,
        )
        return fir, self.gains(params, base)

    def describe(self, params: FFEMCParams) -> dict[str, Any]:
        theta = np.asarray(self.relative_taps(params))
        lag0 = theta[self.history]
        return {
            "history": self.history,
            "preview": self.preview,
            "r_ff": self.r_ff,
            "lag0_diagonal": np.diagonal(lag0, axis1=-2, axis2=-1).tolist(),
            "sum_over_lags_diagonal": np.diagonal(theta.sum(0), axis1=-2, axis2=-1).tolist(),
            "emc": self.emc.describe(params.emc),
        }


# --------------------------------------------------------------------------- the loss


@pytree_dataclass
class TuningData:
    """One set's members: their plants, drives and initial states, their plans and their
    sensor-noise draws."""

    batch: RobustBatch
    features: Array  # (B, N_c + 1, 3, r_ff) each member's plan (nominal plant)
    noise: SensorNoise | None  # σ (B,), keys (B, 2); None: noise-free


def _controller_axes(tuning: FFEMCTuning) -> tuple[FIR, None]:
    """in_axes of (FIR, gains): the features per member, the taps and gains shared."""
    return (FIR(taps=None, features=0, history=tuning.history, preview=tuning.preview), None)


def ff_emc_losses(
    params: FFEMCParams,
    tuning: FFEMCTuning,
    canceller: Array,
    base: ModalGains,
    data: TuningData,
    weights: ObjectiveWeights,
    effort: Array | float | None = None,
    checkpoint_every: int | None = None,
) -> Array:
    """The objective summed over each member's rollout, (B,), under the FIR of `params`
    (shared taps, each member's own features) plus EMC with the gains of `params`
    (filter, synthesizer and velocity estimate of `base`: the nominal plant's).

    The objective is `weights` with its effort weight replaced by `effort` (None:
    `weights.effort`), which may be traced (one compilation serves every effort): the
    kernel sums the objective with effort 0 on the plant grid, and the effort term, whose
    applied voltage is held over each period, is added as effort · T_c · Σ_n
    mean((V_a,n / V_ref)²) — the kernel's own sum to round-off."""
    fir, gains = tuning.controller_params(params, canceller, base, data.features)
    return controller_losses(
        fir_with_feedback(modal_feedback),
        (fir, gains),
        (fir.init_state(), gains.init_state()),
        data.batch,
        weights,
        controller_axes=_controller_axes(tuning),
        noise=data.noise,
        effort=weights.effort if effort is None else effort,
        checkpoint_every=checkpoint_every,
    )


def ff_emc_loss(
    params: FFEMCParams,
    tuning: FFEMCTuning,
    canceller: Array,
    base: ModalGains,
    data: TuningData,
    weights: ObjectiveWeights,
    effort: Array | float | None = None,
    checkpoint_every: int | None = None,
) -> Array:
    """Mean over the members of `ff_emc_losses`, ()."""
    losses = ff_emc_losses(params, tuning, canceller, base, data, weights, effort, checkpoint_every)
    return jnp.mean(losses)


def tuning_data(
    batch: RobustBatch,
    trajectories: Sequence[Any],
    members: Sequence[Any],
    params: Any,
    nominal: Any,
    horizon_s: float,
    r_ff: int,
    sigma: float,
    key: Array,
) -> TuningData:
    """The `TuningData` of a batch of `train.tune.build_batches`: each member's features
    from its trajectory (`members[b].trajectory` indexes `trajectories`) sampled over
    `horizon_s` on the nominal plant `nominal` (grid of `params`), and white noise σ =
    `sigma` with member b's key split from `key` (None when σ = 0)."""

    per_trajectory = [
        fir_features(nominal, sample_motion(t, params.geometry, params.dt, params.substeps,
                                            duration=horizon_s), r_ff)
        for t in trajectories
    ]  # fmt: skip
    index = np.asarray([m.trajectory for m in members])
    features = jnp.stack(per_trajectory)[index]
    noise = None
    if sigma > 0:
        dtype = nominal.omega.dtype
        noise = SensorNoise(
            sigma=jnp.full((batch.size,), sigma, dtype), key=jax.random.split(key, batch.size)
        )
    return TuningData(batch=batch, features=features, noise=noise)


# --------------------------------------------------------------------------- tuning


def tuning_suite(config: Any = None) -> Any:
    """A `train.harness.Suite` with the conditions of `config` (default `HarnessConfig()`)
    and no member set: what `tune_ff_emc` reads (params, nominal plant, noise, weights),
    without building the test members."""

    config = HarnessConfig() if config is None else config
    params = config.plant_params()
    nominal = model_constants(params, dtype=jnp.result_type(float))
    r_ctrl = config.controlled_modes(nominal)
    return Suite(config, params, nominal, [], {}, np.asarray(modal_filter_matrix(nominal, r_ctrl)))


def paper_emc_start(suite: Any) -> ModalGains:
    """Paper EMC's gains at the suite's conditions (λ = 3.39e−3, ratios from the
    uncontrolled paper circle, "estimated" velocity): the feedback's start."""

    return lambda_family(suite, "paper_emc")(SIMULATION_WEIGHTING).params


@dataclasses.dataclass
class TuningSets:
    """The training and validation data of a profile (they depend on neither the
    preview nor the effort): `TuningData` per split and the trajectories' hashes."""

    profile: str
    data: dict[str, TuningData]  # "train", "validation"
    hashes: dict[str, list[str]]  # "train", "validation" → content hashes


def tuning_sets(suite: Any, profile: str = "default") -> TuningSets:
    """The training and validation splits of `train.tune.build_batches` for `profile`'s
    sizes, seed `train.benchmark.TUNING_SEED`, on the suite's nominal plant (MODEL.md
    §5's spread, half the members disturbed), with each member's features and a noise
    draw of the suite's σ (keys from the tuning seed). The test split that
    `build_batches` also draws is dropped."""

    sizes = PROFILES[profile]
    batches, members, trajectories, hashes = build_batches(
        sizes, TUNING_SEED, suite.params, suite.nominal
    )
    root = jax.random.fold_in(jax.random.PRNGKey(TUNING_SEED), NOISE_STREAM)
    data = {
        name: tuning_data(
            batches[name],
            trajectories[name],
            members[name],
            suite.params,
            suite.nominal,
            sizes.horizon_s,
            R_FF,
            suite.config.sensor_noise,
            jax.random.fold_in(root, i),
        )
        for i, name in enumerate(("train", "validation"))
    }
    return TuningSets(profile, data, {k: v for k, v in hashes.items() if k != "test"})


@dataclasses.dataclass
class Problem:
    """One preview's tuning problem: the parametrisation, the nominal canceller matrix,
    the start gains, the data, and the jitted loss and its value-and-grad, functions of
    (params, data, effort) (one compilation per data shape, for every effort)."""

    tuning: FFEMCTuning
    canceller: Array  # (3, m, r_ff)
    base: ModalGains
    sets: TuningSets
    weights: ObjectiveWeights  # the suite's; the effort weight is an argument
    forward: Callable[[FFEMCParams, TuningData, Array], Array]
    value_and_grad: Callable[[FFEMCParams, TuningData, Array], tuple[Array, FFEMCParams]]


def build_problem(
    suite: Any,
    preview: int,
    profile: str = "default",
    history: int = FIR_HISTORY,
    start: ModalGains | None = None,
    sets: TuningSets | None = None,
    tuning: FFEMCTuning | None = None,
) -> Problem:
    """The `Problem` of `preview` on the suite's conditions (`tuning_sets(suite,
    profile)` unless `sets` is given; paper EMC's gains unless `start`; the
    parametrisation `FFEMCTuning(history, preview)` unless `tuning`)."""
    if isinstance(preview, bool) or not isinstance(preview, int) or preview < 0:
        raise ValueError(f"preview must be an integer ≥ 0 (samples), got {preview!r}")
    sets = tuning_sets(suite, profile) if sets is None else sets
    if sets.profile != profile:
        raise ValueError(f"the tuning sets are the {sets.profile!r} profile's, not {profile!r}")
    base = paper_emc_start(suite) if start is None else start
    if tuning is None:
        tuning = FFEMCTuning(history=history, preview=preview, r_ff=R_FF)
    if (tuning.history, tuning.preview, tuning.r_ff) != (history, preview, R_FF):
        raise ValueError(f"{tuning} is not for history {history}, preview {preview}, r_ff {R_FF}")
    canceller = canceller_matrix(suite.nominal, R_FF)
    weights = suite.config.weights
    checkpoint = PROFILES[profile].checkpoint_every

    def loss(p: FFEMCParams, d: TuningData, effort: Array) -> Array:
        return ff_emc_loss(p, tuning, canceller, base, d, weights, effort, checkpoint)

    return Problem(
        tuning, canceller, base, sets, weights, jax.jit(loss), jax.jit(jax.value_and_grad(loss))
    )


@dataclasses.dataclass
class TuningCache:
    """What several tunings in one process share: the start gains, the tuning sets per
    profile and the problems (their compilations) per (profile, preview)."""

    start: ModalGains | None = None
    sets: dict[str, TuningSets] = dataclasses.field(default_factory=dict)
    problems: dict[tuple[str, int], Problem] = dataclasses.field(default_factory=dict)

    def problem(self, suite: Any, profile: str, preview: int) -> Problem:
        """The `Problem` of (`profile`, `preview`) with `FIR_HISTORY`, built on first use
        (the start: paper EMC's gains unless `start` was given)."""
        if self.start is None:
            self.start = paper_emc_start(suite)
        if profile not in self.sets:
            self.sets[profile] = tuning_sets(suite, profile)
        key = (profile, preview)
        if key not in self.problems:
            self.problems[key] = build_problem(
                suite, preview, profile, FIR_HISTORY, self.start, self.sets[profile]
            )
        return self.problems[key]


def tune_ff_emc(
    suite: Any,
    preview: int,
    effort: float,
    profile: str = "default",
    history: int = FIR_HISTORY,
    start: ModalGains | None = None,
    log: Callable[[str], None] = print,
    problem: Problem | None = None,
) -> tuple[FIR, ModalGains, FFEMCParams, dict[str, Any]]:
    """Tune the FIR of `history` and `preview` samples and EMC's gains jointly at effort
    weight `effort` (the suite's objective otherwise) with `profile`'s sizes and optimizer
    (`problem`: a `build_problem` of the same preview and profile, to reuse its data and
    compilations across efforts).

    Returns the tuned FIR with empty features (taps (H + P + 1, 3, m, r_ff); give it a
    member's features with `.replace(features=...)`), the tuned gains, the unconstrained
    parameters and a JSON-able summary: env steps (control periods simulated, forward),
    wall time (s, the problem's construction included when it is built here), steps,
    start scale, training and validation losses (`OptimizationResult.summary`), the
    parameters' description and the training splits' trajectory hashes."""

    if not (math.isfinite(effort) and effort >= 0):
        raise ValueError(f"effort must be finite and ≥ 0, got {effort!r}")
    t0 = time.perf_counter()
    if problem is None:
        problem = build_problem(suite, preview, profile, history, start)
    tuning = problem.tuning
    if (tuning.preview, tuning.history, problem.sets.profile) != (preview, history, profile):
        raise ValueError(
            f"the problem is for preview {tuning.preview}, history {tuning.history}, profile "
            f"{problem.sets.profile!r}; asked for {preview}, {history}, {profile!r}"
        )
    sizes = PROFILES[profile]
    train, validation = problem.sets.data["train"], problem.sets.data["validation"]
    e = jnp.asarray(float(effort), problem.base.g_q.dtype)
    base = problem.base
    starts = {s: float(problem.forward(tuning.init(base, s), train, e)) for s in START_SCALES}
    finite = {s: v for s, v in starts.items() if math.isfinite(v)}
    if not finite:
        raise ValueError(f"every start scale gives a non-finite training loss: {starts}")
    scale = min(finite, key=finite.get)
    log(
        f"tuning FIR (H={history}, P={preview}) + EMC at effort {effort:g} ({profile}): "
        f"{train.batch.size} training members, {validation.batch.size} validation; start "
        f"scale {scale:g} (losses {', '.join(f'{s:g}: {v:.4g}' for s, v in starts.items())})"
    )
    config = OptimizerConfig(
        steps=sizes.steps,
        learning_rate=sizes.learning_rate,
        eval_every=sizes.eval_every,
        patience=sizes.patience,
    )
    result = optimize(
        lambda p: problem.value_and_grad(p, train, e),
        tuning.init(base, scale),
        config,
        validate=lambda p: problem.forward(p, validation, e),
    )
    seconds = time.perf_counter() - t0
    periods = round(sizes.horizon_s / suite.params.control_period)
    steps_done = len(result.history)
    validations = sum(r.validation is not None for r in result.history) + 1
    env_steps = periods * (
        (len(START_SCALES) + 1 + steps_done) * train.batch.size
        + validations * validation.batch.size
    )
    gains = tuning.gains(result.params, base)
    taps = tuning.taps(result.params, problem.canceller)
    summary = {
        "profile": profile,
        "preview": preview,
        "history": history,
        "effort": float(effort),
        "r_ff": R_FF,
        "taps_unit": tuning.tap_unit,
        "env_steps": env_steps,
        "seconds": seconds,
        "seed": TUNING_SEED,
        "sensor_noise": suite.config.sensor_noise,
        "start_scale": scale,
        "start_losses": {repr(s): v for s, v in starts.items()},
        "trajectory_hashes": problem.sets.hashes,
        **result.summary(),
        "parameters": tuning.describe(result.params),
    }
    log(
        f"  training loss {result.initial_loss:.4g} → {result.final_loss:.4g}, validation "
        f"{result.initial_validation:.4g} → {result.best_validation:.4g} ({seconds:.0f} s, "
        f"{result.stopped}, best step {result.best_step})"
    )
    empty = jnp.zeros((0, 3, R_FF), taps.dtype)
    fir = FIR(taps=taps, features=empty, history=history, preview=preview)
    return fir, gains, result.params, summary


# --------------------------------------------------------------------------- artefact


_ENTRY_FIELDS = ("profile", "history", "preview", "r_ff", "relative_taps", "g_q", "g_v", "tuning")
_WHAT = "the tuned FIR feedforward + EMC artefact"


def _entries(payload: dict[str, Any], fields: Sequence[str]) -> list[tuple[str, dict]]:
    """(where, entry) of every entry of `payload`, each checked to have `fields`."""
    out = []
    for preview, entries in expect(payload["previews"], dict, "previews").items():
        for key, entry in expect(entries, dict, f"previews[{preview!r}]").items():
            where = f"previews[{preview!r}][{key!r}]"
            out.append((where, expect(entry, dict, where, fields)))
    return out


def _validate_hashes(payload: dict[str, Any]) -> None:
    for where, entry in _entries(payload, ("tuning",)):
        tuning = expect(entry["tuning"], dict, f"{where}.tuning", ("trajectory_hashes",))
        for split, hashes in expect(tuning["trajectory_hashes"], dict,
                                    f"{where}.tuning.trajectory_hashes").items():  # fmt: skip
            expect(hashes, list, f"{where}.tuning.trajectory_hashes[{split!r}]")


def _validate(payload: dict[str, Any]) -> None:
    for where, entry in _entries(payload, _ENTRY_FIELDS):
        for name in ("relative_taps", "g_q", "g_v"):
            expect(entry[name], list, f"{where}.{name}")
    _validate_hashes(payload)


def tuning_hashes(path: Path) -> set[str]:
    """The trajectory content hashes that the artefact's entries record as tuned on (their
    `tuning.trajectory_hashes`, every split). Reads only those fields; raises
    FileNotFoundError without the file, `train.files.FileFormatError` naming it if they
    cannot be read."""
    payload = read_json(path, _WHAT, fields=("previews",), validate=_validate_hashes)
    return {h for _, entry in _entries(payload, ()) for hashes in
            entry["tuning"]["trajectory_hashes"].values() for h in hashes}  # fmt: skip


def load_artefact(path: Path) -> dict[str, dict[str, Any]]:
    """The artefact's entries: preview (text) → effort (`repr(float)`) → entry
    ({"profile", "history", "preview", "r_ff", "relative_taps", "g_q", "g_v", "tuning"});
    {} if the file is absent. Raises `train.files.FileFormatError` naming the file and
    the problem if it is not such an artefact (not JSON, another format tag, an entry or
    a field missing)."""
    path = Path(path)
    if not path.is_file():
        return {}
    return read_json(path, _WHAT, tag=ARTEFACT_FORMAT, fields=("previews",),
                     validate=_validate)["previews"]  # fmt: skip


def _entry(tuning: FFEMCTuning, params: FFEMCParams, gains: ModalGains, summary: dict) -> dict:
    return {
        "profile": summary["profile"],
        "history": tuning.history,
        "preview": tuning.preview,
        "r_ff": tuning.r_ff,
        "relative_taps": np.asarray(tuning.relative_taps(params)).tolist(),
        "g_q": np.asarray(gains.g_q).tolist(),
        "g_v": np.asarray(gains.g_v).tolist(),
        "tuning": summary,
    }


def _tuned_entries(
    suite: Any,
    preview: int,
    efforts: Sequence[float],
    profile: str,
    artefact: Path | None,
    retune: bool,
    write: Path | None,
    log: Callable[[str], None],
    cache: TuningCache | None = None,
) -> dict[float, dict[str, Any]]:
    """effort → artefact entry of `preview`, read from `artefact` (unless `retune`, a
    missing entry or one of another profile) or tuned; the file `write` (None:
    `artefact`) gets the union of the stored and the new entries. `cache` keeps the start
    gains, the tuning sets and the problems across calls (one process, several
    previews)."""
    cache = TuningCache() if cache is None else cache
    stored = {} if artefact is None else load_artefact(artefact)
    previews = {p: dict(e) for p, e in stored.items()}
    mine = previews.setdefault(str(preview), {})
    out, changed = {}, False
    for effort in efforts:
        key = repr(float(effort))
        entry = None if retune else mine.get(key)
        if entry is not None and (
            entry.get("profile") != profile
            or entry.get("r_ff") != R_FF
            or entry.get("history") != FIR_HISTORY
        ):
            entry = None  # another profile's sizes or another FIR: not this run's artefact
        if entry is None:
            problem = cache.problem(suite, profile, preview)
            _, gains, params, summary = tune_ff_emc(
                suite, preview, float(effort), profile, FIR_HISTORY, log=log, problem=problem
            )
            entry = _entry(problem.tuning, params, gains, summary)
            mine[key], changed = entry, True
        out[float(effort)] = entry
    target = artefact if write is None else write
    if target is not None and (changed or target != artefact):
        payload = {
            "format": ARTEFACT_FORMAT,
            "description": (
                "FIR feedforward (relative taps Θ, (H + P + 1, 3, r_ff, r_ff); taps = "
                "−W_a diag(m) Θ of the nominal plant) + EMC gains (g_q, g_v (3, r_ctrl)) "
                "tuned jointly by train.tune_ff, per preview P (samples) and effort weight"
            ),
            "previews": previews,
        }
        write_json(Path(target), payload, default=array_value)
    return out


def tuned_ff_emc_candidates(
    suite: Any,
    preview: int,
    efforts: Sequence[float] = FF_EFFORTS,
    profile: str = "default",
    artefact: Path | None = None,
    retune: bool = False,
    write: Path | None = None,
    log: Callable[[str], None] = print,
    cache: TuningCache | None = None,
) -> dict[float, Any]:
    """`tuned_ff_emc` at preview `preview` for each effort weight: effort →
    `train.harness.Classical` (`fir_with_feedback(modal_feedback)`), whose `member_inputs`
    give each member its FIR (the tuned taps and the features of its trajectory on the
    suite's nominal plant, built once per set) and the tuned EMC gains (with the nominal
    plant's filter and synthesizer and the suite's "estimated" velocity filter).

    The parameters are read from `artefact` unless `retune` or missing there (or tuned
    with another profile or FIR), then tuned (`tune_ff_emc`, from paper EMC's gains, or
    `cache.start`; `cache` shares the tuning data and compilations between calls) and
    written with the stored ones to `write` (None: `artefact`; pass another path to keep
    a committed file unchanged)."""

    entries = _tuned_entries(suite, preview, efforts, profile, artefact, retune, write, log, cache)
    canceller = canceller_matrix(suite.nominal, R_FF)
    dtype = canceller.dtype
    cutoff = suite.config.velocity_cutoff_hz()
    plans: dict[str, Array] = {}

    def features(s: Any) -> Array:
        if s.name not in plans:
            p = suite.params
            plans[s.name] = jnp.stack([
                fir_features(suite.nominal, fj.sample_motion(t, p.geometry, p.dt, p.substeps), R_FF)
                for t in s.trajectories
            ])  # fmt: skip
        return plans[s.name]

    controller = fir_with_feedback(modal_feedback)
    out = {}
    for effort, entry in entries.items():
        history = int(entry["history"])
        taps = taps_from_relative(canceller, jnp.asarray(entry["relative_taps"], dtype))
        gains = ModalGains.build(
            suite.nominal,
            jnp.asarray(entry["g_q"], dtype),
            jnp.asarray(entry["g_v"], dtype),
            velocity="estimated",
            cutoff_hz=cutoff,
        )

        def member_inputs(
            _suite: Any, s: Any, taps: Array = taps, gains: ModalGains = gains, history=history
        ) -> tuple[Any, Any]:
            def broadcast(x: Array) -> Array:
                return jnp.broadcast_to(x, (s.size, *jnp.shape(x)))

            fir = FIR(taps=broadcast(taps), features=features(s), history=history,
                      preview=preview)  # fmt: skip
            params = (fir, jax.tree.map(broadcast, gains))
            state = (jnp.zeros(s.size, jnp.int32), jax.tree.map(broadcast, gains.init_state()))
            return params, state

        out[effort] = Classical(controller, member_inputs=member_inputs)
    return out


# --------------------------------------------------------------------------- main


def _budgets(suite: Any, candidates: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per candidate: pooled v_rms and mean score of every set of the suite and of the
    nominal sets together (`train.harness.evaluate`)."""

    evaluation = evaluate(suite, candidates)
    nominal = tuple(s.name for s in suite.sets if not s.perturbed)
    out = {}
    for name in candidates:
        row = {}
        for label, sets in [("nominal", nominal), *((s.name, (s.name,)) for s in suite.sets)]:
            summary = evaluation.summary(name, sets)
            row[label] = {
                "v_rms_pooled": summary.get("v_rms.pooled"),
                "score": summary.get("score"),
                "n_diverged": summary.get("n_diverged"),
            }
        out[name] = row
    return out
