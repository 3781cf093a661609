"""The frozen, versioned test set of the benchmark (`SETS/v1.json`).

The file holds, for every set of the benchmark's default suite, each member's id (set,
index, family, duration, and a digest of the trajectory's content hash and the member's
plant: `train.harness.MemberSet.member_ids`), its trajectory's content hash and its
description. `check(suite)` refuses a suite whose members differ from the file's — a
change of the sampler, the plant, the spread or the seed that would silently move the
benchmark — naming the first member that drifted; smaller suites (the quick profile)
must be prefixes of the frozen sets. `freeze(suite, path)` writes such a file (atomic),
for a new version.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from flexjax.trajectories import describe_trajectory, trajectory_hash

from ..files import ARTEFACTS, expect, plain, read_json, write_json

__all__ = ["CURRENT", "FORMAT", "MEMBER_FIELDS", "SETS", "check", "freeze", "load", "path_of"]

SETS = ARTEFACTS
CURRENT = "v1"
FORMAT = "flexjax-benchmark-members"
# Configuration fields that define the members or their drives (not the noise, the set
# sizes of a prefix, or the objective's weights).
MEMBER_FIELDS = ("control_period", "dt", "r_sim", "saturation", "spread", "point_to_point_s",
                 "seed")  # fmt: skip


def _entries(suite: Any) -> dict[str, list[dict[str, Any]]]:
    out = {}
    for s in suite.sets:
        ids = s.member_ids()
        out[s.name] = [
            {
                "id": member_id,
                "trajectory_hash": trajectory_hash(t),
                "trajectory": describe_trajectory(t),
            }
            for member_id, t in zip(ids, s.trajectories, strict=True)
        ]
    return out


def freeze(suite: Any, path: str | os.PathLike) -> Path:
    """Write the members of `suite` and its configuration to `path` (JSON, atomic)."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": path.stem,
        "config": plain(dataclasses.asdict(suite.config)),
        "sets": _entries(suite),
    }
    write_json(path, payload)
    return path


def path_of(version: str = CURRENT) -> Path:
    """The frozen file of `version` (`SETS/<version>.json`)."""
    return SETS / f"{version}.json"


def _validate(data: dict[str, Any]) -> None:
    expect(data["config"], dict, "config", MEMBER_FIELDS)
    for name, entries in expect(data["sets"], dict, "sets").items():
        for i, entry in enumerate(expect(entries, list, f"sets[{name!r}]")):
            entry = expect(entry, dict, f"sets[{name!r}][{i}]", ("id", "trajectory_hash"))
            for field in ("id", "trajectory_hash"):
                expect(entry[field], str, f"sets[{name!r}][{i}].{field}")


def load(version: str = CURRENT) -> dict[str, Any]:
    """The frozen file of `version`. Raises FileNotFoundError if there is none and
    `train.files.FileFormatError` (naming the file and the problem) if it is not a frozen
    test set: not JSON, another format, or a set, member or configuration field missing."""
    path = path_of(version)
    if not path.is_file():
        raise FileNotFoundError(f"no frozen test set {version!r} at {path}")
    return read_json(path, "the frozen test set", tag=FORMAT, fields=("config", "sets"),
                     validate=_validate)  # fmt: skip


def check(suite: Any, version: str = CURRENT) -> dict[str, int]:
    """Raise ValueError unless every member of `suite` is the frozen member of the same
    set and index (its id: trajectory content and plant; and its trajectory hash); a
    smaller suite must be a prefix of each frozen set. The messages name the frozen file
    (an edited file is refused as a drifted suite is; an unreadable one by `load`).
    Returns the number of members checked per set."""
    data = load(version)
    frozen = data["sets"]
    name_of = f"{version} ({path_of(version)})"
    # The members' ids cover trajectory and plant; the drives and the bound also depend on
    # the timing and the amplifier, so those must match the frozen configuration too.
    config = plain(dataclasses.asdict(suite.config))
    for field in MEMBER_FIELDS:
        if config[field] != data["config"][field]:
            raise ValueError(
                f"{field}={config[field]!r} differs from the frozen test set {name_of}'s "
                f"{data['config'][field]!r}"
            )
    checked = {}
    for name, entries in _entries(suite).items():
        if name not in frozen:
            raise ValueError(f"set {name!r} is not in the frozen test set {name_of}")
        reference = frozen[name]
        if len(entries) > len(reference):
            raise ValueError(
                f"set {name!r} has {len(entries)} members, the frozen test set {name_of} "
                f"only {len(reference)}"
            )
        for i, (got, want) in enumerate(zip(entries, reference, strict=False)):
            if (got["id"], got["trajectory_hash"]) != (want["id"], want["trajectory_hash"]):
                raise ValueError(
                    f"member {i} of set {name!r} drifted from the frozen test set {name_of}: "
                    f"{got['id']} (trajectory {got['trajectory_hash']}) is not "
                    f"{want['id']} (trajectory {want['trajectory_hash']})"
                )
        checked[name] = len(entries)
    return checked
