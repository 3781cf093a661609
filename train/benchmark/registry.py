"""The one registry of the benchmark's controller families.

A `Family` is everything the stick knows of a family: its name, its knob and the knob's
grid (least voltage first) with the quick profile's grid, its declared preview P
(MODEL.md §6: at sample n it reads samples n … n+P of the plan; None: the whole plan),
whether it is privileged, whether its sweep stops at the first knob at which a member
diverges, and its builder. The sweep (`train.benchmark.compare.run`), its progress count,
the quick thinning, the report and the tests all read `FAMILIES`; adding a family is one
entry here and its builder.

A builder takes the run's `FamilyInputs` and returns knob → harness candidate, or None
where the run lacks what the family needs (the tuned artefacts under `--no-tune`).
Learned families (RL agents) are scored at one point that averages their seeds
(`train.benchmark.learned`); `LEARNED_PREVIEW` declares their previews.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any

from ..harness import Candidate, Suite
from ..harness.designs import lambda_family
from ..learners.fir_emc import FF_EFFORTS
from . import families

__all__ = [
    "DECLARED_PREVIEW",
    "FAMILIES",
    "LEARNED_PREVIEW",
    "Family",
    "FamilyInputs",
    "family",
]

Build = Callable[[float], Candidate]


@dataclasses.dataclass
class FamilyInputs:
    """What the builders read in one run: the suite, and the tuned candidates read from
    the committed artefacts (effort → candidate; family name → effort → candidate).
    Per-set plans and the privileged families' member problems are built once, on first
    use, and shared."""

    suite: Suite
    tuned_emc: Mapping[float, Candidate] = dataclasses.field(default_factory=dict)
    tuned_ff: Mapping[str, Mapping[float, Candidate]] = dataclasses.field(default_factory=dict)

    @functools.cached_property
    def problems(self) -> Callable[[Any], list[Any]]:
        """`families.nominal_problems(suite)`, shared by the privileged families."""
        return families.nominal_problems(self.suite)

    @functools.cached_property
    def horizon(self) -> dict[str, Build]:
        """`families.horizon_families` (replay_emc, lqg_full), built once for both."""
        return families.horizon_families(self.suite, self.problems)


@dataclasses.dataclass(frozen=True)
class Family:
    """One family of the fronts (see the module docstring)."""

    name: str
    knob: str  # "lambda", "ff_scale", "effort" or "multiplier"
    grid: tuple[float, ...]  # least voltage first
    quick_grid: tuple[float, ...]  # --quick's thinning of `grid`
    preview: int | None  # declared P; None: the whole plan
    privileged: bool
    build: Callable[[FamilyInputs], Build | None]
    stop_at_divergence: bool = True
    stop_reported: bool = False  # listed in the report's "where the sweeps stopped"

    def knobs(self, quick: bool) -> tuple[float, ...]:
        return self.quick_grid if quick else self.grid


def _tuned_ff(name: str) -> Callable[[FamilyInputs], Build | None]:
    def build(inputs: FamilyInputs) -> Build | None:
        per_effort = inputs.tuned_ff.get(name)
        return None if not per_effort else per_effort.__getitem__

    return build


def _descending(values: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(sorted(values, reverse=True))


FAMILIES: tuple[Family, ...] = (
    Family("paper_emc", "lambda", families.LAMBDAS, families.LAMBDAS, 0, False,
           lambda inputs: lambda_family(inputs.suite, "paper_emc"), stop_reported=True),
    Family("imsc", "lambda", families.LAMBDAS, families.LAMBDAS, 0, False,
           lambda inputs: lambda_family(inputs.suite, "imsc"), stop_reported=True),
    Family("ff_emc", "ff_scale", families.FF_SCALES, families.FF_SCALES, 0, False,
           lambda inputs: families.feedforward_family(inputs.suite)),
    Family("lqg_p0", "effort", families.LQG_EFFORTS, families.LQG_EFFORTS[::4], 0, False,
           lambda inputs: families.lqg_family(inputs.suite, 0), stop_reported=True),
    Family("lqg_p10", "effort", families.LQG_EFFORTS, families.LQG_EFFORTS[::4], 10, False,
           lambda inputs: families.lqg_family(inputs.suite, 10), stop_reported=True),
    Family("lqg_p10_allocated", "multiplier", families.LQG_MULTIPLIERS,
           families.LQG_MULTIPLIERS[::4], None, True,
           lambda inputs: families.lqg_allocated_family(inputs.suite, 10, inputs.problems),
           stop_reported=True),
    Family("replay_emc", "multiplier", families.PRIVILEGED_MULTIPLIERS,
           families.PRIVILEGED_MULTIPLIERS[::4], None, True,
           lambda inputs: inputs.horizon["replay_emc"]),
    Family("lqg_full", "multiplier", families.PRIVILEGED_MULTIPLIERS,
           families.PRIVILEGED_MULTIPLIERS[::4], None, True,
           lambda inputs: inputs.horizon["lqg_full"]),
    Family("tuned_emc", "effort", _descending(families.TUNING_EFFORTS),
           _descending(families.TUNING_EFFORTS), 0, False,
           lambda inputs: inputs.tuned_emc.__getitem__ if inputs.tuned_emc else None,
           stop_at_divergence=False),
    Family("tuned_ff_emc_p0", "effort", _descending(FF_EFFORTS), _descending(FF_EFFORTS[::2]),
           0, False, _tuned_ff("tuned_ff_emc_p0"), stop_at_divergence=False),
    Family("tuned_ff_emc_p10", "effort", _descending(FF_EFFORTS),
           _descending(FF_EFFORTS[::2]), 10, False, _tuned_ff("tuned_ff_emc_p10"),
           stop_at_divergence=False),
)  # fmt: skip

# The learned families' declared previews (their observation reads the current sample).
LEARNED_PREVIEW: dict[str, int] = {"ppo": 0}
# The preview P each family declares; None: the whole plan (privileged). A family with
# P = 0 is also a P = 10 controller.
DECLARED_PREVIEW: dict[str, int | None] = {f.name: f.preview for f in FAMILIES} | LEARNED_PREVIEW


def family(name: str) -> Family:
    """The registered family `name`."""
    for f in FAMILIES:
        if f.name == name:
            return f
    raise KeyError(f"no family {name!r}; registered: {', '.join(f.name for f in FAMILIES)}")
