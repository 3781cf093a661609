"""The files of train/: atomic writes, the one JSON reader, and bad files set aside.

A file is written either whole or not at all (`atomic_write`: a temporary file beside
it, then a rename). A JSON file is read by `read_json`, which names the file, what it
should hold and what is wrong with it (`FileFormatError`: truncated or invalid JSON with
its line and column, another top-level type, another format tag, a missing field) rather
than returning nothing or raising the parser's bare message. What a reader then does is
its own contract: a committed artefact (a file under `ARTEFACTS`, `is_committed`) is
never replaced by a reader, which stops with the error; an unreadable cache is moved
aside (`move_aside`: its bytes kept under a new name) and rebuilt into a fresh file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ARTEFACTS",
    "FileFormatError",
    "InvalidValue",
    "array_value",
    "atomic_write",
    "expect",
    "finite_value",
    "is_committed",
    "move_aside",
    "plain",
    "read_json",
    "restore_hint",
    "write_json",
    "write_text",
]

# The committed artefacts: the frozen test sets, the bound's cache, tuned gains and taps.
ARTEFACTS = Path(__file__).resolve().parent / "benchmark_sets"

_UMASK = os.umask(0)
os.umask(_UMASK)

# JSON's names of the Python types `json.loads` returns.
_JSON_TYPES = {dict: "an object", list: "an array", str: "a string", bool: "true or false",
               int: "an integer", float: "a number", type(None): "null"}  # fmt: skip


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


def array_value(value: Any) -> Any:
    """A NumPy or JAX value as JSON: a number for a scalar, nested lists for an array
    (`json.dumps`'s `default` for tuning summaries)."""
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


def finite_value(value: Any) -> Any:
    """A float that is not finite as the text "inf", "-inf" or "nan" (strict JSON has no
    such numbers); any other value unchanged."""
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value > 0 else "-inf" if value < 0 else "nan"
    return value


# --------------------------------------------------------------------------- reading


class FileFormatError(ValueError):
    """A file that does not hold what it should. The message is one line naming what the
    file should hold, the file and the problem, then what to do when known:
    "<what> <path> is unreadable: <problem>[; <hint>]"."""

    def __init__(self, path: str | os.PathLike, what: str, problem: str, hint: str = ""):
        self.path, self.what, self.problem, self.hint = Path(path), what, problem, hint
        super().__init__(f"{what} {path} is unreadable: {problem}" + (f"; {hint}" if hint else ""))

    def __reduce__(self) -> tuple:
        return type(self), (self.path, self.what, self.problem, self.hint)


class InvalidValue(ValueError):
    """A value of a JSON document that is not what its reader expects (`expect`, or a
    reader's own check), raised by `read_json`'s `validate`; `read_json` turns it into a
    `FileFormatError` naming the file."""


def _json_type(value: Any) -> str:
    return _JSON_TYPES.get(type(value), type(value).__name__)


def expect(
    value: Any, kind: type | tuple[type, ...], where: str, fields: Sequence[str] = ()
) -> Any:
    """`value` (at `where` in a JSON document, e.g. "sets['paper_circle'][0]") if it is
    of `kind` (for an object, with every key of `fields`); otherwise raise the error that
    `read_json`'s `validate` turns into a `FileFormatError`. An int is a float here, a
    bool is neither."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    accepted = (*kinds, int) if float in kinds else kinds
    if not isinstance(value, accepted) or (isinstance(value, bool) and bool not in kinds):
        wanted = " or ".join(_JSON_TYPES.get(k, k.__name__) for k in kinds)
        raise InvalidValue(f"{where} is {_json_type(value)}, not {wanted}")
    for field in fields:
        if field not in value:
            raise InvalidValue(f"{where} has no field {field!r}")
    return value


def _decode_error(error: json.JSONDecodeError, text: str) -> str:
    """The parser's error as a problem: truncated (the document is unfinished where the
    text ends) or invalid JSON at its line and column."""
    rest = text[error.pos :]
    if not rest.strip() or (error.msg.startswith("Unterminated string") and '"' not in rest[1:]):
        end = len(text.rstrip())
        line = text.count("\n", 0, end) + 1
        column = end - (text.rfind("\n", 0, end) + 1)  # of its last character
        return f"truncated: the JSON ends unfinished after line {line} column {column}"
    return f"invalid JSON at line {error.lineno} column {error.colno}: {error.msg}"


def is_committed(path: str | os.PathLike) -> bool:
    """Whether `path` is a committed artefact (a file under `ARTEFACTS`)."""
    return Path(path).resolve().is_relative_to(ARTEFACTS.resolve())


def restore_hint(path: str | os.PathLike) -> str:
    """What restores the committed file `path`: "it is committed: git checkout -- <path
    in the repository> restores it"."""
    root = ARTEFACTS.resolve().parent.parent  # the repository
    resolved = Path(path).resolve()
    name = resolved.relative_to(root) if resolved.is_relative_to(root) else resolved
    return f"it is committed: git checkout -- {name} restores it"


def read_json(
    path: str | os.PathLike,
    what: str,
    *,
    kind: type = dict,
    tag: str | None = None,
    fields: Sequence[str] = (),
    validate: Callable[[Any], None] | None = None,
    hint: str | None = None,
) -> Any:
    """The JSON document in `path`, which should hold `what` (e.g. "the bound cache").

    Args:
        kind: its top-level type (dict: an object).
        tag: the value its (an object's) "format" field must have (None: not checked).
        fields: the fields the top-level object must have.
        validate: a check of the document, raising `InvalidValue` (e.g. by `expect`).
        hint: what to do about a bad file, after the problem (None: for a committed
            file, `git checkout` restores it; for another, nothing).

    Raises FileNotFoundError if there is no such file, `FileFormatError` naming `what`,
    `path` and the problem if it cannot be read or is not such a document. Reads only.
    """
    path = Path(path)
    if hint is None:
        hint = restore_hint(path) if is_committed(path) else ""
    if not path.exists():
        raise FileNotFoundError(f"{what} {path} does not exist")
    try:
        data = path.read_bytes()
    except OSError as error:
        raise FileFormatError(path, what, f"cannot read it ({error.strerror})", hint) from error
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        problem = f"not UTF-8 text (byte {data[error.start]:#04x} at offset {error.start})"
        raise FileFormatError(path, what, problem, hint) from error
    if not text.strip():
        raise FileFormatError(path, what, "empty file" if not data else "blank file", hint)
    try:
        payload = json.loads(text)
    except json.JSONDecodeError as error:
        raise FileFormatError(path, what, _decode_error(error, text), hint) from None
    try:
        expect(payload, kind, "the top level")
        if tag is not None:  # an object's "format" field
            if "format" not in payload:
                raise InvalidValue(f"no format tag (expected {tag!r})")
            if payload["format"] != tag:
                raise InvalidValue(f"format tag {payload['format']!r}, expected {tag!r}")
        expect(payload, kind, "the top level", fields)
        if validate is not None:
            validate(payload)
    except InvalidValue as error:
        raise FileFormatError(path, what, str(error), hint) from None
    return payload


def move_aside(path: str | os.PathLike) -> Path:
    """Rename the (unreadable) file `path` to `<name>.bad-<local time>` beside it (with a
    counter when that name is taken), keeping its bytes; returns the new path."""
    path = Path(path)
    stem = f"{path.name}.bad-{time.strftime('%Y%m%dT%H%M%S')}"
    target, n = path.with_name(stem), 1
    while target.exists():
        target, n = path.with_name(f"{stem}-{n}"), n + 1
    os.rename(path, target)
    return target
