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
import json
import os
from pathlib import Path
from typing import Any

from flexjax.trajectories import describe_trajectory, trajectory_hash

from ..files import ARTEFACTS, plain, write_json

__all__ = ["CURRENT", "MEMBER_FIELDS", "SETS", "check", "freeze", "load"]

SETS = ARTEFACTS
CURRENT = "v1"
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
        "format": "flexjax-benchmark-members",
        "version": path.stem,
        "config": plain(dataclasses.asdict(suite.config)),
        "sets": _entries(suite),
    }
    write_json(path, payload)
    return path


def load(version: str = CURRENT) -> dict[str, Any]:
    """The frozen file of `version`."""
    path = SETS / f"{version}.json"
    if not path.is_file():
        raise FileNotFoundError(f"no frozen test set {version!r} at {path}")
    return json.loads(path.read_text())


def check(suite: Any, version: str = CURRENT) -> dict[str, int]:
    """Raise ValueError unless every member of `suite` is the frozen member of the same
    set and index (its id: trajectory content and plant); a smaller suite must be a
    prefix of each frozen set. Returns the number of members checked per set."""
    data = load(version)
    frozen = data["sets"]
    # The members' ids cover trajectory and plant; the drives and the bound also depend on
    # the timing and the amplifier, so those must match the frozen configuration too.
    config = plain(dataclasses.asdict(suite.config))
    for field in MEMBER_FIELDS:
        if config[field] != data["config"][field]:
            raise ValueError(
                f"{field}={config[field]!r} differs from the frozen test set {version}'s "
                f"{data['config'][field]!r}"
            )
    checked = {}
    for name, entries in _entries(suite).items():
        if name not in frozen:
            raise ValueError(f"set {name!r} is not in the frozen test set {version}")
        reference = frozen[name]
        if len(entries) > len(reference):
            raise ValueError(
                f"set {name!r} has {len(entries)} members, the frozen test set {version} "
                f"only {len(reference)}"
            )
        for i, (got, want) in enumerate(zip(entries, reference, strict=False)):
            if got["id"] != want["id"]:
                raise ValueError(
                    f"member {i} of set {name!r} drifted from the frozen test set {version}: "
                    f"{got['id']} (trajectory {got['trajectory_hash']}) is not "
                    f"{want['id']} (trajectory {want['trajectory_hash']})"
                )
        checked[name] = len(entries)
    return checked
