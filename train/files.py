"""Atomic file writes for train/: a file is either its old content or its new one, never
half written (a temporary file beside it, then a rename)."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["ARTEFACTS", "atomic_write", "plain", "write_json", "write_text"]

# The committed artefacts: the frozen test sets, the bound's cache, tuned gains and taps.
ARTEFACTS = Path(__file__).resolve().parent / "benchmark_sets"

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: Path, write: Callable[[str], Any]) -> None:
    """`write(tmp)` to a temporary file beside `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp's 0600 would differ from other outputs
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path: Path, text: str) -> None:
    """`text` to `path`, atomically."""
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_json(path: Path, payload: Any, indent: int = 1, default: Callable | None = None) -> None:
    """`payload` as JSON (and a final newline) to `path`, atomically."""
    write_text(path, json.dumps(payload, indent=indent, default=default) + "\n")


def plain(value: Any) -> Any:
    """`value` with tuples as lists, recursively through dicts and lists (JSON's types)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value
