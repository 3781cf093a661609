"""The bound's floor of every benchmark set (MODEL.md §7 "The bound"), cached per member.

For one set of a `train.harness.Suite`, each member's non-causal optimum is swept at the
set multipliers μ_k (`MULTIPLIERS`, 1/V² on the pooled mean square): member i at effort
e_ik = μ_k loss_vib_none,i / n_i (`flexjax.bound.set_efforts`), so that the members'
fronts combine into the set floor of the mean score against the pooled budget
(`flexjax.bound.set_floor`). The members' own fronts give each run's `bound_fraction`
at its own budget; the set floor gives the set's.

The bound depends only on the members and the plant, so it is cached on disk: one JSON
file per frozen test-set version (`train/benchmark_sets/<version>_bound.json`, committed
for the default suite), holding each member's front without its voltages, in one section
per conditions key. A member is
found by its content (the digest of its trajectory and plant in
`train.harness.MemberSet.member_ids`, not its set or index: the paper circle's nominal
front serves the paper-circle set and nothing else, a perturbed member has its own
plant), under a conditions key (the multipliers, the vibration weights, V_sat, the
timing, `flexjax.bound.VERSION`); a member not in the file is solved by `flexjax.bound`
and written back (atomically). Keying on the member id rather than on the raw arrays
keeps the cache valid across batch sizes, whose round-off differs in the last bits.

The committed cache (a file under `train.files.ARTEFACTS`) is read-only unless
`rebuild`: a member missing there is solved and used but not written (a log line says
so; `python -m train.floor --rebuild` writes it), and an unreadable one stops the run
with a `train.files.FileFormatError` naming it. Any other cache file (e.g. one in a
benchmark's `--out` folder), or the committed one with `rebuild`, is a cache: an
unreadable file is moved aside (`train.files.move_aside`, its bytes kept), the log says
so, and the fronts are rebuilt into a fresh file.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from flexjax.bound import VERSION, Front, SetFloor, bound_front, set_efforts, set_floor
from flexjax.metrics import bound_fraction

from ..files import (
    FileFormatError,
    InvalidValue,
    expect,
    is_committed,
    move_aside,
    read_json,
    restore_hint,
    write_json,
)
from .testset import SETS

# μ_k of the set sweep, 1/V² on the pooled mean square: the slope of the floor runs from
# about 1e3 per V² near zero budget to 1e−4 per V² where the box binds (several volts).
MULTIPLIERS = np.logspace(-4.0, 3.0, 29)
_FORMAT = "flexjax-bound-cache/1"
_FIELDS = ("efforts", "loss_vib", "sum_sq", "v_rms", "v_peak", "objective", "lower", "kkt",
           "n_active")  # fmt: skip
_SCALARS = ("loss_vib_none", "n_values", "v_saturation")


def cache_path(version: str) -> Path:
    """The committed cache file of a frozen test-set version."""

    return SETS / f"{version}_bound.json"


def conditions_key(suite: Any, multipliers: np.ndarray = MULTIPLIERS) -> str:
    """A digest of what a front depends on besides the member: the multipliers, the
    vibration weights, V_sat, the timing, the plant's modes and `flexjax.bound.VERSION`."""
    p = suite.params
    text = repr((
        VERSION, np.asarray(multipliers, np.float64).tolist(),
        repr(suite.config.weights.vibration_only()), float(p.v_saturation),
        float(p.dt), int(p.substeps), int(suite.config.r_sim),
        str(np.asarray(suite.nominal.omega).dtype),
    ))  # fmt: skip
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _content(member_id: str) -> str:
    """The member id without its set and index: family, duration and content digest."""
    return "/".join(member_id.split("/")[2:])


def _validate(payload: dict[str, Any]) -> None:
    for key, section in expect(payload["conditions"], dict, "conditions").items():
        for content, entry in expect(section, dict, f"conditions[{key!r}]").items():
            where = f"conditions[{key!r}][{content!r}]"
            expect(entry, dict, where, (*_FIELDS, *_SCALARS))
            k = len(expect(entry["efforts"], list, f"{where}.efforts"))
            for name in _FIELDS:
                values = expect(entry[name], list, f"{where}.{name}")
                if len(values) != k:
                    raise InvalidValue(f"{where}.{name} has {len(values)} values, efforts {k}")
                for i, value in enumerate(values):
                    expect(value, float, f"{where}.{name}[{i}]")
            for name in _SCALARS:
                expect(entry[name], float, f"{where}.{name}")


def _read(path: Path, rebuild: bool, log: Callable[[str], None]) -> dict[str, Any]:
    """The sections of the cache `path` (conditions key → member content → entry), {}
    without the file. An unreadable committed cache raises unless `rebuild`; any other
    unreadable cache is moved aside (said in `log`) and {} returned (module docstring)."""
    if not path.is_file():
        return {}
    try:
        payload = read_json(
            path, "the bound cache", tag=_FORMAT, fields=("conditions",), validate=_validate,
            hint=f"{restore_hint(path)}, or python -m train.floor --rebuild rebuilds it"
            if is_committed(path) else None,
        )  # fmt: skip
    except FileFormatError as error:
        if is_committed(path) and not rebuild:
            raise
        aside = move_aside(path)
        log(f"{error.what} {path} is unreadable: {error.problem}; moved aside to {aside}, "
            f"rebuilt into a fresh {path.name}")  # fmt: skip
        return {}
    return payload["conditions"]


def _to_json(front: Front) -> dict[str, Any]:
    out = {name: np.asarray(getattr(front, name)).tolist() for name in _FIELDS}
    out.update(loss_vib_none=front.loss_vib_none, n_values=front.n_values,
               v_saturation=front.v_saturation)  # fmt: skip
    return out


def _from_json(entry: dict[str, Any], m: int) -> Front:
    arrays = {name: np.asarray(entry[name]) for name in _FIELDS}
    k = arrays["efforts"].shape[0]
    arrays["voltages"] = np.zeros((k, 0, 3, m))  # not kept in the cache
    arrays.update(loss_vib_none=entry["loss_vib_none"], n_values=entry["n_values"],
                  v_saturation=entry["v_saturation"])  # fmt: skip
    return Front.from_arrays(arrays, cached=True)


def set_bounds(
    suite: Any,
    name: str,
    loss_vib_none: np.ndarray,
    cache: Path | None,
    multipliers: np.ndarray = MULTIPLIERS,
    log: Callable[[str], None] = lambda _: None,
    rebuild: bool = False,
) -> tuple[SetFloor, list[Front]]:
    """The floor of set `name` and its members' fronts (module docstring).

    Args:
        suite: a `train.harness.Suite`.
        name: the set.
        loss_vib_none: (B,) each member's loss_vib without control (the harness's "none"
            run: its score denominators); the efforts e_ik follow from it.
        cache: the cache file (None: no cache, always solved).
        multipliers: (K,) μ_k.
        log: progress, and what happened to the cache file.
        rebuild: write the committed cache (a file under `train.files.ARTEFACTS`): solved
            members are added to it, an unreadable one is moved aside and rebuilt. Other
            cache files are always written so.

    Returns the `SetFloor` and the B `Front`s (voltages not kept when read from the cache).
    Raises `train.files.FileFormatError` naming the committed cache if it is unreadable
    and not `rebuild`; never changes that file then.
    """
    s = suite.set(name)
    drive = suite.drives[name]
    m = suite.nominal.actuator_matrix.shape[-2]
    n_values = 3 * m * s.n_samples
    efforts = set_efforts(multipliers, loss_vib_none, n_values)  # (B, K)
    key = conditions_key(suite, multipliers)
    # One section per conditions key: other conditions (another dtype, weights or grid)
    # add their own section (where the cache is writable), never overwriting others.
    sections = _read(cache, rebuild, log) if cache is not None else {}
    writable = cache is not None and (rebuild or not is_committed(cache))
    stored = dict(sections.get(key, {}))
    fronts, solved = [], 0
    for b, member_id in enumerate(s.member_ids()):
        content = _content(member_id)
        entry = stored.get(content)
        if entry is not None and np.allclose(entry["efforts"], efforts[b], rtol=1e-9, atol=0):
            fronts.append(_from_json(entry, m))
            continue
        log(f"  bound: solving {member_id} ({s.n_samples} periods, {len(multipliers)} efforts)")
        member_drive = jax.tree.map(lambda x: x[b], drive)  # noqa: B023
        initial = None if s.initial_state is None else jax.tree.map(lambda x: x[b], s.initial_state)  # noqa: B023
        front = bound_front(s.member(b), member_drive, initial, efforts[b], suite.config.weights)
        stored[content] = _to_json(front)
        fronts.append(front)
        solved += 1
        if writable:  # written after each member: an interrupted build keeps its work
            sections = {**sections, key: stored}
            write_json(cache, {"format": _FORMAT, "conditions": sections}, indent=0)
        elif cache is not None:
            where = "is not in" if entry is None else "has other efforts in"
            log(f"  bound: {member_id} {where} the committed cache {cache}: solved, not "
                "written (python -m train.floor --rebuild writes it)")  # fmt: skip
    none = np.asarray([f.loss_vib_none for f in fronts])
    if not np.allclose(none, loss_vib_none, rtol=1e-8, atol=0):
        raise ValueError(
            f"set {name!r}: the bound's uncontrolled loss_vib {none} differs from the "
            f"harness's {np.asarray(loss_vib_none)}: not the same members or objective"
        )
    return set_floor(fronts, loss_vib_none), fronts


def bound_fractions(scores, budgets, fronts: list[Front], loss_vib_none) -> np.ndarray:
    """Each member's `flexjax.metrics.bound_fraction` at its own budget b (V): the score's
    bound there is the certified floor of its front over loss_vib_none (0 where b = 0)."""
    return np.asarray([
        bound_fraction(score, front.floor_at(b) / none, b)
        for score, b, front, none in zip(scores, budgets, fronts, loss_vib_none, strict=True)
    ])  # fmt: skip


class SetBound(NamedTuple):
    """One set's bound: the set's floor, each member's front, and each member's loss_vib of
    no control (the floor's allocation and the bound fractions' reference)."""

    floor: SetFloor
    members: list[Front]  # (B,) one per member
    loss_vib_none: np.ndarray  # (B,)


def suite_bounds(
    suite: Any,
    loss_vib_none: Mapping[str, np.ndarray],
    cache: Path | None,
    log: Callable[[str], None] = lambda _: None,
    rebuild: bool = False,
) -> dict[str, SetBound]:
    """`set_bounds` of every set (with `cache`, `log` and `rebuild`): set name → its
    `SetBound`."""
    out = {}
    for s in suite.sets:
        t0 = time.perf_counter()
        floor, fronts = set_bounds(suite, s.name, loss_vib_none[s.name], cache, log=log,
                                   rebuild=rebuild)  # fmt: skip
        solved = sum(not f.cached for f in fronts)
        log(f"bound of {s.name}: {s.size} members ({solved} solved) in "
            f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
        out[s.name] = SetBound(floor, fronts, np.asarray(loss_vib_none[s.name]))
    return out
