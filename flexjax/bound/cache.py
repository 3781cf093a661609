"""The disk cache of member fronts (`flexjax.bound.sweep.bound_front(..., cache_dir=path)`).

Each front is one `.npz` (`Front.to_arrays`) named by a SHA-256 (`member_key`) of the
member's arrays (every leaf of the constants, the drive, the initial state), the effort
list, the vibration weights, V_sat, `box`, the dtype and `VERSION`, written atomically
(a temporary file in the same folder, then a rename, so a reader never sees a partial
file). A front is read back only if every one of these matches; an unreadable file is
recomputed and overwritten. No cache unless a folder is given.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

from flexjax.bound.qp import Front, as_efforts
from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import PlantState

__all__ = ["VERSION", "front_path", "load_front", "member_key", "save_front"]

VERSION = "flexjax.bound/1"


def _hash_tree(digest, name: str, tree) -> None:
    digest.update(f"<{name}>".encode())
    if tree is None:
        digest.update(b"None")
        return
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    digest.update(str(treedef).encode())
    for path, leaf in leaves:
        a = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}:{a.dtype.str}:{a.shape}".encode())
        digest.update(np.ascontiguousarray(a).tobytes())


def member_key(
    constants: ModelConstants,
    drive: Drive,
    initial_state: PlantState | None,
    efforts,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    v_saturation: float | None = None,
    box: bool = True,
) -> str:
    """The cache key of a front: a SHA-256 of every leaf of the constants (and the static
    dt, substeps), the drive, the initial state, the efforts, the vibration weights,
    V_sat, `box`, the dtype and `VERSION`."""
    digest = hashlib.sha256(VERSION.encode())
    _hash_tree(digest, "constants", constants)
    _hash_tree(digest, "drive", drive)
    _hash_tree(digest, "initial_state", initial_state)
    digest.update(as_efforts(efforts).tobytes())
    digest.update(repr(weights.vibration_only()).encode())
    digest.update(repr((v_saturation, bool(box), str(constants.omega.dtype))).encode())
    return digest.hexdigest()


def front_path(cache_dir: str | os.PathLike, key: str) -> Path:
    """The file of the front whose `member_key` is `key` in the folder `cache_dir`."""
    return Path(cache_dir) / f"front-{key[:40]}.npz"


def load_front(path: Path) -> Front | None:
    """The front stored at `path` (`cached` True), or None when there is none or it is
    unreadable."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            return Front.from_arrays(data, cached=True)
    except (OSError, ValueError, KeyError):
        return None  # unreadable: recomputed and overwritten


def save_front(path: Path, front: Front) -> None:
    """Write `front` to `path` atomically (module docstring)."""
    _save_atomic(path, front.to_arrays())


def _save_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
