"""What is tuned: parametrisations of modal gains, each unconstrained parameters ↔
`ModalGains`.

- `EMCTuning`: the mode-1 gains of each link and the per-mode ratios c_ij of eq. (14);
- `IMSCTuning`: every g_q, g_v of every mode;
- `WeightingTuning`: the LQR weighting λ, with fixed EMC ratios or per-mode LQR.

Gains stay positive through a log (default) or a scaled softplus. The filter and
synthesizer of the result are those of the *nominal* plant: the controller does not know
the draw.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar, Literal, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass
from flexjax.control.lqr import lqr_gains
from flexjax.control.modal import ModalGains

__all__ = [
    "PARAMETRISATIONS",
    "EMCParams",
    "EMCTuning",
    "IMSCParams",
    "IMSCTuning",
    "Parametrisation",
    "Positivity",
    "WeightingParams",
    "WeightingTuning",
    "make_parametrisation",
]

Positivity = Literal["log", "softplus"]


# --------------------------------------------------------------------------- positivity


def _to_positive(x: Array, positivity: Positivity, unit: float) -> Array:
    """Unconstrained x → positive value: exp(x), or unit · softplus(x)."""
    if positivity == "log":
        return jnp.exp(x)
    return unit * jax.nn.softplus(x)


def _from_positive(value: Array, positivity: Positivity, unit: float, name: str) -> Array:
    """Inverse of `_to_positive`; raises unless every value is finite and > 0."""
    value = jnp.asarray(value)
    if not isinstance(value, jax.core.Tracer):
        bad = ~(np.isfinite(np.asarray(value)) & (np.asarray(value) > 0))
        if bad.any():
            raise ValueError(
                f"{name} must be finite and > 0 to be parametrised ({positivity}); got "
                f"{np.asarray(value).tolist()}"
            )
    if positivity == "log":
        return jnp.log(value)
    y = value / unit
    return y + jnp.log(-jnp.expm1(-y))  # softplus⁻¹(y), stable for large y


def _check_positivity(positivity: str) -> None:
    if positivity not in ("log", "softplus"):
        raise ValueError(f"positivity must be 'log' or 'softplus', got {positivity!r}")


# --------------------------------------------------------------------------- parametrisations


class Parametrisation(Protocol):
    """What is tuned: unconstrained parameters (a pytree) ↔ `ModalGains`.

    `init(gains)` gives the parameters of existing gains; `gains(params, base)` the
    gains of parameters, with the filter, synthesizer and velocity mode of `base`.
    `gains(init(g), g)` equals g (to rounding). Instances are hashable (static).
    """

    name: ClassVar[str]

    def init(self, gains: ModalGains) -> Any: ...

    def gains(self, params: Any, base: ModalGains) -> ModalGains: ...

    def describe(self, params: Any) -> dict[str, Any]: ...


@pytree_dataclass
class EMCParams:
    """Unconstrained EMC parameters (log or softplus⁻¹ of the positive values)."""

    g_q1: Array  # (3,) mode-1 position gain per link, 1/s²
    g_v1: Array  # (3,) mode-1 velocity gain per link, 1/s
    ratios: Array  # (3, r_ctrl − 1) c_ij of modes j ≥ 2


@dataclasses.dataclass(frozen=True)
class EMCTuning:
    """EMC (eq. 14): g_q^ij = c_ij g_q^i1 and g_v^ij = c_ij g_v^i1, c_i1 = 1; tuned: the
    mode-1 gains of each link and c_ij (j ≥ 2), 12 numbers for r_ctrl = 3.

    Softplus units (the value at which the softplus is ≈ linear): g_q 100 /s², g_v 10 /s,
    ratios 0.1."""

    positivity: Positivity = "log"
    units: tuple[float, float, float] = (100.0, 10.0, 0.1)
    name: ClassVar[str] = "emc"

    def __post_init__(self) -> None:
        _check_positivity(self.positivity)

    def init(self, gains: ModalGains) -> EMCParams:
        uq, uv, uc = self.units
        g_q, g_v = np.asarray(gains.g_q), np.asarray(gains.g_v)
        g_q1 = _from_positive(g_q[:, 0], self.positivity, uq, "mode-1 g_q")
        g_v1 = _from_positive(g_v[:, 0], self.positivity, uv, "mode-1 g_v")
        ratios = g_q[:, 1:] / g_q[:, :1]
        if not np.allclose(g_v[:, 1:] / g_v[:, :1], ratios, rtol=1e-9, atol=0):
            raise ValueError(
                "gains are not EMC-shaped: g_v^ij / g_v^i1 differs from g_q^ij / g_q^i1 "
                f"(g_q ratios {ratios.tolist()}, g_v ratios {(g_v[:, 1:] / g_v[:, :1]).tolist()})"
            )
        return EMCParams(
            g_q1=g_q1, g_v1=g_v1, ratios=_from_positive(ratios, self.positivity, uc, "EMC ratios")
        )

    def values(self, params: EMCParams) -> tuple[Array, Array, Array]:
        """Mode-1 g_q (3,), g_v (3,) and the full ratios (3, r_ctrl) with c_i1 = 1."""
        uq, uv, uc = self.units
        g_q1 = _to_positive(params.g_q1, self.positivity, uq)
        g_v1 = _to_positive(params.g_v1, self.positivity, uv)
        rest = _to_positive(params.ratios, self.positivity, uc)
        ratios = jnp.concatenate([jnp.ones_like(rest[:, :1]), rest], axis=-1)
        return g_q1, g_v1, ratios

    def gains(self, params: EMCParams, base: ModalGains) -> ModalGains:
        g_q1, g_v1, ratios = self.values(params)
        return base.replace(g_q=g_q1[:, None] * ratios, g_v=g_v1[:, None] * ratios)

    def describe(self, params: EMCParams) -> dict[str, Any]:
        g_q1, g_v1, ratios = (np.asarray(v).tolist() for v in self.values(params))
        return {
            "name": self.name,
            "positivity": self.positivity,
            "mode1_g_q": g_q1,
            "mode1_g_v": g_v1,
            "ratios": ratios,
        }


@pytree_dataclass
class IMSCParams:
    """Unconstrained per-mode gains."""

    g_q: Array  # (3, r_ctrl)
    g_v: Array  # (3, r_ctrl)


@dataclasses.dataclass(frozen=True)
class IMSCTuning:
    """Full IMSC gains: every g_q^ij and g_v^ij tuned independently (18 for r_ctrl = 3).
    Softplus units: g_q 100 /s², g_v 10 /s."""

    positivity: Positivity = "log"
    units: tuple[float, float] = (100.0, 10.0)
    name: ClassVar[str] = "imsc"

    def __post_init__(self) -> None:
        _check_positivity(self.positivity)

    def init(self, gains: ModalGains) -> IMSCParams:
        uq, uv = self.units
        return IMSCParams(
            g_q=_from_positive(gains.g_q, self.positivity, uq, "g_q"),
            g_v=_from_positive(gains.g_v, self.positivity, uv, "g_v"),
        )

    def gains(self, params: IMSCParams, base: ModalGains) -> ModalGains:
        uq, uv = self.units
        return base.replace(
            g_q=_to_positive(params.g_q, self.positivity, uq),
            g_v=_to_positive(params.g_v, self.positivity, uv),
        )

    def describe(self, params: IMSCParams) -> dict[str, Any]:
        uq, uv = self.units
        return {
            "name": self.name,
            "positivity": self.positivity,
            "g_q": np.asarray(_to_positive(params.g_q, self.positivity, uq)).tolist(),
            "g_v": np.asarray(_to_positive(params.g_v, self.positivity, uv)).tolist(),
        }


@pytree_dataclass
class WeightingParams:
    """Unconstrained LQR weighting."""

    weighting: Array  # () log λ (or softplus⁻¹ of λ / unit)


@dataclasses.dataclass(frozen=True)
class WeightingTuning:
    """The weighting λ of (12): per-mode LQR gains (IMSC) when `ratios` is None, else
    mode-1 LQR gains times the fixed `ratios` (3, r_ctrl) (EMC). One number.
    Softplus unit: 1e−3."""

    ratios: tuple[tuple[float, ...], ...] | None = None
    positivity: Positivity = "log"
    unit: float = 1e-3
    name: ClassVar[str] = "weighting"

    def __post_init__(self) -> None:
        _check_positivity(self.positivity)
        if self.ratios is not None:
            object.__setattr__(
                self, "ratios", tuple(tuple(float(c) for c in row) for row in self.ratios)
            )
            if len(self.ratios) != 3:
                raise ValueError(f"ratios must have 3 rows (links), got {len(self.ratios)}")

    def _lqr(self, weighting: Array, base: ModalGains) -> tuple[Array, Array]:
        if base.omega is None:
            raise ValueError("base gains carry no ω (build them with ModalGains.build)")
        if self.ratios is None:
            return lqr_gains(base.omega, weighting)
        ratios = jnp.asarray(self.ratios, base.g_q.dtype)
        if ratios.shape != base.g_q.shape:
            raise ValueError(f"ratios {ratios.shape} do not match the gains {base.g_q.shape}")
        g_q1, g_v1 = lqr_gains(base.omega[:, 0], weighting)
        return g_q1[:, None] * ratios, g_v1[:, None] * ratios

    def init(self, gains: ModalGains) -> WeightingParams:
        if gains.omega is None:
            raise ValueError("gains carry no ω (build them with ModalGains.build)")
        # g_q = ω (√(ω² + 1/λ) − ω) ⇒ 1/λ = (g_q/ω + ω)² − ω², from mode 1 of link 1.
        w = float(np.asarray(gains.omega)[0, 0])
        g_q = float(np.asarray(gains.g_q)[0, 0])
        inverse = (g_q / w + w) ** 2 - w**2
        if not (math.isfinite(inverse) and inverse > 0):
            raise ValueError(f"gains are not LQR gains of any λ > 0 (mode-1 g_q = {g_q!r})")
        weighting = 1.0 / inverse
        g_q_back, g_v_back = self._lqr(jnp.asarray(weighting), gains)
        if not (
            np.allclose(g_q_back, gains.g_q, rtol=1e-6)
            and np.allclose(g_v_back, gains.g_v, rtol=1e-6)
        ):
            raise ValueError(
                f"gains are not the LQR gains of one λ{'' if self.ratios is None else ' with these ratios'}"
                f" (λ from mode 1 of link 1 would be {weighting:.6g})"
            )
        return WeightingParams(
            weighting=_from_positive(jnp.asarray(weighting), self.positivity, self.unit, "λ")
        )

    def weighting(self, params: WeightingParams) -> Array:
        return _to_positive(params.weighting, self.positivity, self.unit)

    def gains(self, params: WeightingParams, base: ModalGains) -> ModalGains:
        g_q, g_v = self._lqr(self.weighting(params), base)
        return base.replace(g_q=g_q, g_v=g_v)

    def describe(self, params: WeightingParams) -> dict[str, Any]:
        return {
            "name": self.name,
            "positivity": self.positivity,
            "weighting": float(self.weighting(params)),
            "ratios": None if self.ratios is None else [list(r) for r in self.ratios],
        }


PARAMETRISATIONS = {"emc": EMCTuning, "imsc": IMSCTuning, "weighting": WeightingTuning}


def make_parametrisation(name: str, **options: Any) -> Parametrisation:
    """The parametrisation `name` (one of `PARAMETRISATIONS`) with its options."""
    if name not in PARAMETRISATIONS:
        raise ValueError(
            f"unknown parametrisation {name!r}; choose one of {sorted(PARAMETRISATIONS)}"
        )
    return PARAMETRISATIONS[name](**options)
