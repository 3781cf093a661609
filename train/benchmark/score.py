"""`score(candidate)`: an outside controller on the frozen test set, exactly as the
benchmark scores its own (the harness, the bound, the same metrics); a `ScoreTable` of one
`SetRow` per set."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..files import plain
from ..harness import (
    NOMINAL_SETS,
    Classical,
    Evaluation,
    HarnessConfig,
    Policy,
    Suite,
    evaluate,
    make_suite,
    profiles,
)
from . import compare, floor, fronts, testset

ActFn = Callable[[np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True)
class SetRow:
    """One set's result; the numbers are None when `diverged` (then it names the first
    diverged member, its time and reason). `bound_fraction` is the set's, from its mean
    score at its pooled budget (None for the nominal aggregate, which has no floor)."""

    set_name: str
    n: int
    n_diverged: int
    score: float | None = None
    ci_low: float | None = None
    ci_high: float | None = None
    v_rms: float | None = None  # pooled over the members, V
    v_peak: float | None = None  # the largest over the members, V
    bound_fraction: float | None = None
    diverged: str | None = None
    scores: tuple[float, ...] | None = None  # per member, for paired comparisons
    member_v_rms: tuple[float, ...] | None = None
    member_bound_fractions: tuple[float, ...] | None = None


@dataclasses.dataclass(frozen=True)
class ScoreTable:
    """A candidate's rows on the frozen test set `version` (one per set, in the suite's
    order), the nominal sets' aggregate and the number of runs checked against the floor."""

    name: str
    version: str
    quick: bool
    sensor_noise: float
    privileged: bool
    rows: tuple[SetRow, ...]
    nominal: SetRow
    checked_runs: int

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only: dicts, lists, str, int, bool, finite floats and None."""
        return plain(dataclasses.asdict(self))

    def to_markdown(self) -> str:
        mark = " †" if self.privileged else ""
        lines = [
            f"Score of `{self.name}`{mark} on the frozen test set {self.version}"
            f"{' (quick profile)' if self.quick else ''}, sensor noise σ = {self.sensor_noise:g} V",
            "",
            "| set | n | diverged | score [95 % CI] | pooled v_rms (V) | v_peak (V) | bound_fraction |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in (*self.rows, self.nominal):
            if row.diverged is not None:
                cells = [f"diverged ({row.diverged}): no numbers", "—", "—", "—"]
            else:
                fraction = "—" if row.bound_fraction is None else f"{row.bound_fraction:.3f}"
                cells = [f"{row.score:.4g} [{row.ci_low:.4g}, {row.ci_high:.4g}]",
                         f"{row.v_rms:.4g}", f"{row.v_peak:.4g}", fraction]  # fmt: skip
            lines.append(
                f"| {row.set_name} | {row.n} | {row.n_diverged} | " + " | ".join(cells) + " |"
            )
        lines += ["", "score: loss_vib / loss_vib of no control on the same member (0 perfect, 1 no "
                  "control); bound_fraction: (1 − score) / (1 − the bound's score) at the pooled "
                  f"v_rms. {self.checked_runs} runs checked above the bound's floor."]  # fmt: skip
        return "\n".join(lines) + "\n"


def _row(set_name: str, point: fronts.FrontPoint, n: int, n_diverged: int) -> SetRow:
    if point.diverged is not None:
        return SetRow(set_name, n, n_diverged, diverged=point.diverged)
    low, high = point.interval()
    return SetRow(
        set_name, n, n_diverged, score=point.score, ci_low=low, ci_high=high,
        v_rms=point.budget, v_peak=point.v_peak, bound_fraction=point.set_bound_fraction,
        scores=point.scores, member_v_rms=point.v_rms, member_bound_fractions=point.bound_fractions,
    )  # fmt: skip


_REFERENCES: dict[tuple[bool, float], tuple[Suite, Evaluation, dict[str, Any]]] = {}
_KEPT = 4  # profiles kept per process


def _reference(
    quick: bool, sensor_noise: float, log: Callable[[str], None] | None = None
) -> tuple[Suite, Evaluation, dict[str, Any]]:
    """The checked suite, "none"'s evaluation and every set's bound (deterministic, so
    computed once per process and profile; the last `_KEPT` profiles are kept). `log`
    (None: silent) gets the progress of a computation, the bound's included (a member
    solved, not found in the committed cache). Raises ValueError if the suite drifted
    from the frozen test set, `train.files.FileFormatError` (a ValueError) naming an
    unreadable frozen test set or bound cache."""
    key = (bool(quick), float(sensor_noise))
    if key not in _REFERENCES:
        say = log or (lambda _: None)
        say(f"suite, no control and the bound ({'quick' if quick else 'default'} profile) ...")
        suite = make_suite(HarnessConfig(sensor_noise=sensor_noise, **profiles.suite_sizes(quick)))
        testset.check(suite)  # raises ValueError naming the first drifted member
        reference = evaluate(suite, {})
        none = reference.runs["none"]
        losses = {k: np.asarray([m["loss_vib"] for m in v]) for k, v in none.items()}
        bounds = floor.suite_bounds(suite, losses, floor.cache_path(testset.CURRENT), say)
        while len(_REFERENCES) >= _KEPT:
            del _REFERENCES[next(iter(_REFERENCES))]
        _REFERENCES[key] = suite, reference, bounds
    return _REFERENCES[key]


def _one_line(error: BaseException) -> str:
    """The exception's type and the first line of its message."""
    lines = str(error).strip().splitlines()
    return type(error).__name__ + (f": {lines[0]}" if lines else "")


def _as_candidate(candidate: Classical | Policy | ActFn) -> Classical | Policy:
    if isinstance(candidate, (Classical, Policy)):
        return candidate
    if not callable(candidate):
        raise TypeError(
            f"candidate must be a train.harness.Classical, a Policy or a callable "
            f"act(obs) -> actions, got {type(candidate).__name__}: {candidate!r}"
        )
    return Policy(act=candidate)  # the environment's defaults: 20 V per unit action


def score(
    candidate: Classical | Policy | ActFn,
    *,
    quick: bool = False,
    sensor_noise: float = 0.005,
    name: str = "candidate",
    log: Callable[[str], None] | None = None,
) -> ScoreTable:
    """Score `candidate` on the frozen test set (`train.testset.CURRENT`).

    Args:
        candidate: a `train.harness.Classical` (flexjax controller, params, state), a
            `train.harness.Policy`, or a plain callable act(obs) taking (B, 32) float32
            observations of the default environment (`envs.functional`, history 3) and
            returning (B, 9) actions in [−1, 1] (20 V each; clipped to [−1, 1]), wrapped
            as a `Policy` with the environment's defaults.
        quick: the quick profile (2 members in each drawn set, a prefix of the frozen set).
        sensor_noise: σ (V) of the white noise on every sensor (MODEL.md §7: 5 mV).
        name: the candidate's name in the table.
        log: progress messages (None: silent).

    Returns the `ScoreTable`. Raises RuntimeError unless JAX runs in float64 (the frozen
    set and its bound are float64), ValueError if the suite drifted from the frozen set
    (`train.files.FileFormatError`, a ValueError, if the frozen set or the bound's cache
    is unreadable), the candidate raises while it is scored (any exception, named with
    the candidate: the message's first line), a policy returns actions of another shape,
    or a run scores below the bound's floor; TypeError for a candidate of another kind.
    """
    candidate = _as_candidate(candidate)
    if jnp.result_type(float) != jnp.float64:
        # Also keeps a float32 run from replacing the committed bound cache (another key).
        raise RuntimeError(
            'the benchmark runs in float64: call jax.config.update("jax_enable_x64", True) first'
        )
    suite, reference, bounds = _reference(bool(quick), float(sensor_noise), log)
    label = name if name != "none" else "none (candidate)"  # "none" is the harness's reference
    try:
        runs = evaluate(suite, {label: candidate}, log=log, reference=reference).runs[label]
    except ValueError as error:  # e.g. actions of the wrong shape: say whose
        raise ValueError(f"candidate {name!r}: {error}") from error
    except Exception as error:  # the candidate's own code raised (the reference ran before)
        raise ValueError(
            f"candidate {name!r} raised while being scored: {_one_line(error)}"
        ) from error
    checked = compare.check_above_floor(runs, bounds, name)
    rows = []
    for point in fronts.points_of(name, float("nan"), runs, bounds):
        members = runs[point.set_name]
        rows.append(_row(point.set_name, point, len(members), sum(bool(m["diverged"]) for m in members)))  # fmt: skip
    nominal = [m for s in NOMINAL_SETS for m in runs.get(s, [])]
    n_bad = sum(bool(m["diverged"]) for m in nominal)
    bad = [r for r in rows if r.set_name in NOMINAL_SETS and r.diverged is not None]
    if bad:  # dropped whole, as its sets; name the set, not an index into the pooled list
        aggregate = SetRow("nominal (all)", len(nominal), n_bad, diverged=f"{bad[0].set_name} {bad[0].diverged}")  # fmt: skip
    else:
        (point,) = fronts.points_of(name, float("nan"), {"nominal": nominal})
        aggregate = _row("nominal (all)", point, len(nominal), n_bad)
    return ScoreTable(
        name=name, version=testset.CURRENT, quick=bool(quick), sensor_noise=float(sensor_noise),
        privileged=bool(candidate.privileged), rows=tuple(rows), nominal=aggregate,
        checked_runs=checked,
    )  # fmt: skip
