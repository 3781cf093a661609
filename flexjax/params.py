"""Parameter objects of the 3-PRR flexible manipulator, with the defaults of MODEL.md.

Parameters are frozen dataclasses of plain Python numbers and tuples: they describe a
machine and are validated once, at construction. They are turned into arrays by
`flexjax.constants.model_constants`, which is where JAX arrays first appear. Every
quantity is SI (m, s, kg, rad, V, Pa); degrees appear only in `Geometry.guide_angles_deg`,
which is labelled.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

__all__ = [
    "Geometry",
    "LinkParams",
    "PatchParams",
    "ModalParams",
    "PlantParams",
    "PRESETS",
    "preset",
]

EPSILON_0 = 8.8541878128e-12  # vacuum permittivity, F/m


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _positive(name: str, value: float) -> None:
    _require(
        isinstance(value, (int, float)) and math.isfinite(value) and value > 0,
        f"{name} must be a finite positive number, got {value!r}",
    )


@dataclass(frozen=True)
class Geometry:
    """Planar 3-PRR layout (MODEL.md §1).

    Guides start at the vertices A_i of an equilateral triangle of side `base_side`
    centred on the origin; the platform joints C_i form a triangle of side
    `platform_side`.
    """

    base_side: float = 0.600
    platform_side: float = 0.120
    guide_angles_deg: tuple[float, float, float] = (120.0, 240.0, 0.0)
    stroke: float = 0.250
    link_length: float = 0.200

    def __post_init__(self) -> None:
        for name in ("base_side", "platform_side", "stroke", "link_length"):
            _positive(name, getattr(self, name))
        _require(
            len(self.guide_angles_deg) == 3,
            f"guide_angles_deg needs 3 angles, got {self.guide_angles_deg!r}",
        )

    @property
    def guide_origins(self) -> tuple[tuple[float, float], ...]:
        """A_1, A_2, A_3 (m): ±s/2, −s/(2√3) and 0, s/√3."""
        s = self.base_side
        return (
            (s / 2, -s / (2 * math.sqrt(3))),
            (0.0, s / math.sqrt(3)),
            (-s / 2, -s / (2 * math.sqrt(3))),
        )

    @property
    def guide_angles(self) -> tuple[float, float, float]:
        """α_i (rad)."""
        return tuple(math.radians(a) for a in self.guide_angles_deg)  # type: ignore[return-value]

    @property
    def platform_radius(self) -> float:
        """|c_i| = platform_side/√3 (m)."""
        return self.platform_side / math.sqrt(3)


@dataclass(frozen=True)
class LinkParams:
    """One flexible link (all three are alike). Aluminium, 10 mm × 2 mm by default."""

    mass: float = 0.011
    length: float = 0.200
    youngs_modulus: float = 70e9
    width: float = 0.010
    thickness: float = 0.002

    def __post_init__(self) -> None:
        for name in ("mass", "length", "youngs_modulus", "width", "thickness"):
            _positive(name, getattr(self, name))

    @property
    def mass_per_length(self) -> float:
        """ρ_A = m_b / L (kg/m)."""
        return self.mass / self.length

    @property
    def bending_stiffness(self) -> float:
        """EI (N·m²) of the rectangular section."""
        return self.youngs_modulus * self.width * self.thickness**3 / 12


@dataclass(frozen=True)
class PatchParams:
    """PZT sensor/actuator pairs of one link (MODEL.md §5).

    Sensors sit on one face and actuators on the other, so a sensor may lie over an
    actuator, but patches of one face may not overlap each other. `sensor_gains` and
    `actuator_gains` scale λ_s and λ_a patch by patch (a patch's bonding and poling
    differ from its datasheet; the plant spread of `flexjax.randomize` draws them).
    """

    centers: tuple[float, ...] = (0.05, 0.10, 0.15)
    sensor_length: float = 0.010
    actuator_length: float = 0.030
    width: float = 0.010
    thickness: float = 0.0002
    youngs_modulus: float = 6.6e10
    d31: float = -180e-12
    relative_permittivity: float = 1700.0
    beam_thickness: float = 0.002
    sensor_gains: tuple[float, ...] | None = None  # per patch, × λ_s; None: all 1
    actuator_gains: tuple[float, ...] | None = None  # per patch, × λ_a; None: all 1

    def __post_init__(self) -> None:
        _require(len(self.centers) >= 1, f"centers needs at least one patch, got {self.centers!r}")
        for name in ("sensor_gains", "actuator_gains"):
            gains = getattr(self, name)
            if gains is None:
                object.__setattr__(self, name, (1.0,) * len(self.centers))
                continue
            gains = tuple(gains)
            _require(
                len(gains) == len(self.centers)
                and all(isinstance(g, (int, float)) and math.isfinite(g) and g > 0 for g in gains),
                f"{name} must hold one finite gain > 0 per patch ({len(self.centers)}), "
                f"got {gains!r}",
            )
            object.__setattr__(self, name, tuple(float(g) for g in gains))
        for name in (
            "sensor_length",
            "actuator_length",
            "width",
            "thickness",
            "youngs_modulus",
            "relative_permittivity",
            "beam_thickness",
        ):
            _positive(name, getattr(self, name))
        _require(
            math.isfinite(self.d31) and self.d31 != 0,
            f"d31 must be finite and non-zero, got {self.d31!r}",
        )

    def check_on_link(self, link_length: float) -> None:
        """Raise if a patch leaves [0, L] or two patches of one face overlap."""
        for face, length in (("sensor", self.sensor_length), ("actuator", self.actuator_length)):
            spans = sorted((c - length / 2, c + length / 2) for c in self.centers)
            for (lo, hi), c in zip(spans, sorted(self.centers), strict=True):
                _require(
                    lo >= 0 and hi <= link_length,
                    f"{face} patch centred at {c!r} m spans [{lo:.6g}, {hi:.6g}] m, "
                    f"outside the link [0, {link_length!r}] m",
                )
            for (lo0, hi0), (lo1, hi1) in zip(spans, spans[1:], strict=False):
                _require(
                    hi0 <= lo1,
                    f"{face} patches [{lo0:.6g}, {hi0:.6g}] m and [{lo1:.6g}, {hi1:.6g}] m "
                    "overlap on the same face",
                )

    @property
    def n_patches(self) -> int:
        return len(self.centers)

    @property
    def neutral_offset(self) -> float:
        """t_eq = (t_b + t_p)/2 (m): beam mid-plane to patch mid-plane."""
        return (self.beam_thickness + self.thickness) / 2

    @property
    def actuator_constant(self) -> float:
        """λ_a = E_p d31 b (t_b + t_p)/2 (N·m/V); −1.3068e−4 by default."""
        return self.youngs_modulus * self.d31 * self.width * self.neutral_offset

    @property
    def sensor_capacitance(self) -> float:
        """C_p = ε33 b l_s / t_p (F); 7.526e−9 by default."""
        eps33 = self.relative_permittivity * EPSILON_0
        return eps33 * self.width * self.sensor_length / self.thickness

    @property
    def sensor_constant(self) -> float:
        """λ_s = b E_p d31 t_eq / C_p (V/rad); −1.7364e4 by default."""
        return (
            self.width * self.youngs_modulus * self.d31 * self.neutral_offset
        ) / self.sensor_capacitance


RootsKind = Literal["exact", "paper"]
FrequencyKind = Literal["measured", "physical"]


@dataclass(frozen=True)
class ModalParams:
    """Assumed-mode discretisation, frequencies and damping (MODEL.md §3).

    `roots`: "exact" roots of tan θ = tanh θ, or "paper" θ_j = (j + 0.25)π.
    `frequencies`: "measured" (f_1, f_2 from the modal test; ω_j = ω_2 (θ_j/θ_2)² for
    j ≥ 3) or "physical" (ω_j² = EI ∫Y_j''² / m_j from the link's section).
    """

    r_sim: int = 5
    r_ctrl: int = 3
    roots: RootsKind = "exact"
    frequencies: FrequencyKind = "measured"
    f1: float = 92.5
    zeta1: float = 0.041
    f2: float = 241.3
    zeta2: float = 0.013
    zeta_high: float = 0.01
    quadrature_points: int = 64

    def __post_init__(self) -> None:
        _require(
            isinstance(self.r_sim, int) and self.r_sim >= 1,
            f"r_sim (simulated modes) must be an integer ≥ 1, got {self.r_sim!r}",
        )
        _require(
            isinstance(self.r_ctrl, int) and 1 <= self.r_ctrl,
            f"r_ctrl (controlled modes) must be an integer ≥ 1, got {self.r_ctrl!r}",
        )
        _require(
            self.r_ctrl <= self.r_sim,
            f"r_ctrl={self.r_ctrl!r} controlled modes exceed r_sim={self.r_sim!r} simulated modes",
        )
        _require(
            self.roots in ("exact", "paper"),
            f"roots must be 'exact' or 'paper', got {self.roots!r}",
        )
        _require(
            self.frequencies in ("measured", "physical"),
            f"frequencies must be 'measured' or 'physical', got {self.frequencies!r}",
        )
        for name in ("f1", "f2"):
            _positive(name, getattr(self, name))
        _require(self.f2 > self.f1, f"f2={self.f2!r} Hz must exceed f1={self.f1!r} Hz")
        for name in ("zeta1", "zeta2", "zeta_high"):
            value = getattr(self, name)
            _require(
                math.isfinite(value) and 0 <= value < 1,
                f"{name} must lie in [0, 1) (underdamped), got {value!r}",
            )
        _require(
            isinstance(self.quadrature_points, int) and self.quadrature_points >= 32,
            f"quadrature_points must be an integer ≥ 32, got {self.quadrature_points!r}",
        )


@dataclass(frozen=True)
class PlantParams:
    """Everything the plant needs: machine, discretisation and timing.

    `dt` is the plant step and `control_period` the controller's sample time, a whole
    multiple of `dt`. `v_saturation` is the amplifier limit (V).
    """

    geometry: Geometry = field(default_factory=Geometry)
    link: LinkParams = field(default_factory=LinkParams)
    patches: PatchParams = field(default_factory=PatchParams)
    modal: ModalParams = field(default_factory=ModalParams)
    dt: float = 1e-4
    control_period: float = 1e-4
    v_saturation: float = 150.0

    def __post_init__(self) -> None:
        _positive("dt", self.dt)
        _positive("control_period", self.control_period)
        _positive("v_saturation", self.v_saturation)
        ratio = self.control_period / self.dt
        _require(
            abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio) and round(ratio) >= 1,
            f"control_period={self.control_period!r} s is not a whole multiple of dt={self.dt!r} s",
        )
        _require(
            abs(self.link.length - self.geometry.link_length) < 1e-12,
            f"link.length={self.link.length!r} m differs from geometry.link_length="
            f"{self.geometry.link_length!r} m",
        )
        self.patches.check_on_link(self.link.length)

    @classmethod
    def timed(
        cls, r_sim: int, dt: float, control_period: float, v_saturation: float
    ) -> PlantParams:
        """The default machine with `r_sim` simulated modes (r_ctrl = min(3, r_sim)),
        plant step `dt`, control period and amplifier limit (validated)."""
        return cls(
            modal=ModalParams(r_sim=r_sim, r_ctrl=min(3, r_sim)),
            dt=dt,
            control_period=control_period,
            v_saturation=v_saturation,
        )

    @property
    def substeps(self) -> int:
        """Plant steps per control period."""
        return int(round(self.control_period / self.dt))

    def replace(self, **changes: object) -> PlantParams:
        """A copy with fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, PlantParams] = {
    "default": PlantParams(),
    "paper-simulation": PlantParams(modal=ModalParams(r_sim=5, r_ctrl=3)),
    "paper-experiment": PlantParams(modal=ModalParams(r_sim=5, r_ctrl=2)),
    "physical": PlantParams(modal=ModalParams(frequencies="physical")),
    "paper-roots": PlantParams(modal=ModalParams(roots="paper")),
}


def preset(name: str) -> PlantParams:
    """The named parameter set (see `PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
