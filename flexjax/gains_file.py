"""Tuned-gains files: modal gains as JSON, with the plant they were tuned for.

    {"format": "flexjax-gains", "format_version": 1,
     "library": "flexjax", "library_version": "0.1.0",
     "controller": {"name": ..., "velocity": "ideal", "r_ctrl": 3,
                    "g_q": [[...] × 3], "g_v": [[...] × 3], "parametrisation": {...}},
     "plant": {"n_links": 3, "r_sim": 5, "n_patches": 3, "dt": ..., "control_period": ...},
     "configuration": {...}}

Written atomically (temp file in the same folder, then `os.replace`). Floats are written
with Python's shortest round-trip repr, so `load_gains(save_gains(...))` gives the same
float64 gains bit for bit. `load_gains` refuses a file whose format or version is not
this library's, or whose plant does not match the plant it is loaded for (number of
links, simulated modes, patches, controlled modes), naming the mismatch.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flexjax.constants import ModelConstants
from flexjax.control.modal import DEFAULT_CUTOFF_HZ, ModalGains

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "GainsFileError",
    "TunedGains",
    "plant_signature",
    "save_gains",
    "load_gains",
]

FORMAT = "flexjax-gains"
FORMAT_VERSION = 1
N_LINKS = 3
_VERSION = re.compile(r"^\d+\.\d+\.\d+([.+-][0-9A-Za-z.+-]*)?$")


class GainsFileError(ValueError):
    """A gains file that cannot be used: unreadable, another format or version, or
    tuned for another plant."""


def plant_signature(constants: ModelConstants) -> dict[str, Any]:
    """What a gains file records of the plant: links, modes, patches, timing."""
    return {
        "n_links": int(constants.omega.shape[-2]),
        "r_sim": int(constants.r_sim),
        "n_patches": int(constants.n_patches),
        "dt": float(constants.dt),
        "control_period": float(constants.dt * constants.substeps),
    }


@dataclasses.dataclass(frozen=True)
class TunedGains:
    """The content of a gains file."""

    g_q: np.ndarray  # (3, r_ctrl) 1/s²
    g_v: np.ndarray  # (3, r_ctrl) 1/s
    name: str
    velocity: Literal["ideal", "estimated"]
    plant: dict[str, Any]
    library_version: str
    parametrisation: dict[str, Any] | None
    configuration: dict[str, Any]

    @property
    def r_ctrl(self) -> int:
        return int(self.g_q.shape[-1])

    def modal_gains(
        self,
        constants: ModelConstants,
        velocity: Literal["ideal", "estimated"] | None = None,
        cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    ) -> ModalGains:
        """`ModalGains` for `constants` (filter and synthesizer of that plant), with the
        file's velocity mode unless `velocity` is given. Refuses a mismatched plant."""
        check_plant(self.plant, constants, self.r_ctrl)
        return ModalGains.build(
            constants,
            self.g_q,
            self.g_v,
            velocity=velocity or self.velocity,
            cutoff_hz=cutoff_hz,
        )


def _json_ready(value: Any) -> Any:
    """NumPy/JAX values → plain JSON values (non-finite floats as strings)."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _json_ready(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return "inf" if value > 0 else "-inf" if value < 0 else "nan"
    return value


def save_gains(
    path: str | os.PathLike,
    gains: ModalGains,
    constants: ModelConstants,
    *,
    name: str = "tuned_emc",
    parametrisation: dict[str, Any] | None = None,
    configuration: dict[str, Any] | None = None,
) -> Path:
    """Write `gains` (tuned on the plant `constants`) to `path` atomically; returns the
    path. `configuration` is any JSON-able record of how they were obtained."""
    from flexjax import __version__

    g_q, g_v = np.asarray(gains.g_q, dtype=np.float64), np.asarray(gains.g_v, dtype=np.float64)
    if not (np.isfinite(g_q).all() and np.isfinite(g_v).all()):
        raise GainsFileError("refusing to write non-finite gains")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "library": "flexjax",
        "library_version": __version__,
        "controller": {
            "name": name,
            "velocity": gains.velocity,
            "r_ctrl": int(g_q.shape[-1]),
            "g_q": g_q.tolist(),
            "g_v": g_v.tolist(),
            "parametrisation": _json_ready(parametrisation),
        },
        "plant": plant_signature(constants),
        "configuration": _json_ready(configuration or {}),
    }
    text = json.dumps(payload, indent=1, allow_nan=False) + "\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _require(condition: bool, path: Path, message: str) -> None:
    if not condition:
        raise GainsFileError(f"gains file {path}: {message}")


def check_plant(plant: dict[str, Any], constants: ModelConstants, r_ctrl: int) -> None:
    """Raise `GainsFileError` unless the recorded `plant` matches `constants`."""
    mine = plant_signature(constants)
    for key, what in (
        ("n_links", "links"),
        ("r_sim", "simulated modes per link (r_sim)"),
        ("n_patches", "sensor/actuator patches per link"),
    ):
        if plant.get(key) != mine[key]:
            raise GainsFileError(
                f"the gains were tuned for a plant with {plant.get(key)!r} {what}, "
                f"this plant has {mine[key]}"
            )
    if not 1 <= r_ctrl <= min(mine["r_sim"], mine["n_patches"]):
        raise GainsFileError(
            f"r_ctrl={r_ctrl} controlled modes do not fit this plant "
            f"(r_sim={mine['r_sim']}, {mine['n_patches']} patches)"
        )


def load_gains(
    path: str | os.PathLike,
    constants: ModelConstants | None = None,
    r_ctrl: int | None = None,
) -> TunedGains:
    """Read a gains file. With `constants`, refuse it unless its plant matches (links,
    simulated modes, patches); with `r_ctrl`, unless it controls that many modes."""
    path = Path(path)
    try:
        payload = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise GainsFileError(f"gains file {path}: cannot be read as JSON ({error})") from None
    _require(isinstance(payload, dict), path, "not a JSON object")
    _require(
        payload.get("format") == FORMAT,
        path,
        f"format {payload.get('format')!r} is not {FORMAT!r}",
    )
    version = payload.get("format_version")
    _require(
        isinstance(version, int) and not isinstance(version, bool) and version == FORMAT_VERSION,
        path,
        f"format_version {version!r} is not supported (this library reads version {FORMAT_VERSION})",
    )
    library_version = payload.get("library_version")
    _require(
        isinstance(library_version, str) and bool(_VERSION.match(library_version)),
        path,
        f"library_version {library_version!r} is not a version string like '0.1.0'",
    )
    controller = payload.get("controller")
    plant = payload.get("plant")
    _require(isinstance(controller, dict), path, "no 'controller' object")
    _require(isinstance(plant, dict), path, "no 'plant' object")
    _require(
        plant.get("n_links") == N_LINKS,
        path,
        f"the gains were tuned for a plant with {plant.get('n_links')!r} links, not {N_LINKS}",
    )
    try:
        g_q = np.asarray(controller["g_q"], dtype=np.float64)
        g_v = np.asarray(controller["g_v"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as error:
        raise GainsFileError(f"gains file {path}: bad g_q/g_v ({error})") from None
    file_r = controller.get("r_ctrl")
    for name, g in (("g_q", g_q), ("g_v", g_v)):
        _require(
            g.ndim == 2 and g.shape[0] == N_LINKS and g.shape[1] == file_r,
            path,
            f"{name} has shape {g.shape}, expected (3, r_ctrl={file_r!r})",
        )
        _require(
            bool(np.isfinite(g).all() and (g >= 0).all()), path, f"{name} must be finite and ≥ 0"
        )
    velocity = controller.get("velocity", "ideal")
    _require(velocity in ("ideal", "estimated"), path, f"unknown velocity mode {velocity!r}")
    if r_ctrl is not None:
        _require(
            file_r == r_ctrl,
            path,
            f"the gains control {file_r} modes per link, this controller {r_ctrl}",
        )
    if constants is not None:
        try:
            check_plant(plant, constants, int(file_r))
        except GainsFileError as error:
            raise GainsFileError(f"gains file {path}: {error}") from None
    return TunedGains(
        g_q=g_q,
        g_v=g_v,
        name=str(controller.get("name", "tuned")),
        velocity=velocity,
        plant=plant,
        library_version=library_version,
        parametrisation=controller.get("parametrisation"),
        configuration=payload.get("configuration", {}),
    )
