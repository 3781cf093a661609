"""Gradient-based tuning of modal gains through whole closed-loop trajectories.

The pieces, each usable on its own:

- **Parametrisations** of what is tuned, each mapping unconstrained parameters to
  `ModalGains` (and back, `init`): `EMCTuning` (mode-1 gains of each link and the
  per-mode ratios c_ij of eq. (14)), `IMSCTuning` (every g_q, g_v of every mode) and
  `WeightingTuning` (the LQR weighting λ, with fixed EMC ratios or per-mode LQR). Gains
  stay positive through a log (default) or a scaled softplus. The filter and synthesizer
  of the result are those of the *nominal* plant: the controller does not know the draw.
- **Robust batches** (`RobustBatch`, `build_batch`): scenarios (trajectories and initial
  disturbances) × plant draws (`draw_plants`, within `PlantTolerances`), each member's
  rigid forcing integrated with its own plant.
- **The loss** (`rollout_losses`, `batch_loss`, `make_loss`): the objective of
  `flexjax.objective` summed over each rollout, averaged over the batch; jit it, and
  differentiate it with `jax.value_and_grad`. `checkpoint_every` bounds the memory of
  reverse mode. The rollout (`rollout_draws`) is `rollout_batch` with only the drawn
  leaves of the constants batched (2× faster value-and-grad than batching them all).
  With `mesh=` (a `jax.sharding.Mesh`) the members are split over its batch axis, value
  and gradient alike (`docs/sharding.md`); `shard_batch` places a batch on the mesh once.
- **The loop** (`optimize`): optax Adam by default, learning-rate schedule and gradient
  clipping configurable, early stopping on a validation loss, and non-finite losses or
  gradients rejected (never applied) with a shrunken step retried instead. Needs optax
  (`pip install 'flexjax[train]'`), imported only there.

Default plant tolerances (uniform, independent per link and mode; relative half-widths):
natural frequencies ±5 %, damping ratios ±20 %, λ_s and λ_a ±10 % per link.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Literal, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.lqr import lqr_gains
from flexjax.control.modal import ModalGains, modal_feedback
from flexjax.drive import Drive, rigid_drive, sample_motion
from flexjax.geometry import HOME_POSE
from flexjax.objective import CostRecord, ObjectiveWeights
from flexjax.params import Geometry
from flexjax.plant import PlantState
from flexjax.rollout import RolloutResult, rollout_batch
from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

__all__ = [
    "Positivity",
    "Parametrisation",
    "EMCTuning",
    "EMCParams",
    "IMSCTuning",
    "IMSCParams",
    "WeightingTuning",
    "WeightingParams",
    "PARAMETRISATIONS",
    "make_parametrisation",
    "PlantTolerances",
    "draw_plants",
    "ScenarioMix",
    "sample_trajectories",
    "describe_trajectory",
    "Member",
    "DRAWN_LEAVES",
    "RobustBatch",
    "check_varying",
    "rollout_draws",
    "build_batch",
    "rollout_losses",
    "batch_loss",
    "make_loss",
    "shard_batch",
    "OptimizerConfig",
    "make_optimizer",
    "StepRecord",
    "OptimizationResult",
    "optimize",
    "tree_is_finite",
]

Positivity = Literal["log", "softplus"]
DEFAULT_WEIGHTS = ObjectiveWeights()  # the documented defaults of flexjax.objective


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


# --------------------------------------------------------------------------- plant draws


@dataclasses.dataclass(frozen=True)
class PlantTolerances:
    """Relative half-widths of the uniform plant draws, independent per link (and mode)."""

    frequency: float = 0.05  # ω_ij
    damping: float = 0.20  # ζ_ij
    sensor_constant: float = 0.10  # λ_s per link
    actuator_constant: float = 0.10  # λ_a per link

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and 0 <= value < 1):
                raise ValueError(f"tolerance {f.name} must lie in [0, 1), got {value!r}")


def draw_plants(
    constants: ModelConstants, key: Array, n: int, tolerances: PlantTolerances = PlantTolerances()
) -> ModelConstants:
    """`n` plants: ω, ζ (3, r), λ_s, λ_a (3,) of `constants` times 1 + U(−tol, tol);
    every other leaf shared. Returns constants with a leading axis of n."""
    keys = jax.random.split(key, 4)

    def factor(k: Array, shape: tuple[int, ...], tol: float) -> Array:
        u = jax.random.uniform(k, (n, *shape), constants.omega.dtype, minval=-1.0, maxval=1.0)
        return 1 + tol * u

    t = tolerances
    stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), constants)
    return stacked.replace(
        omega=stacked.omega * factor(keys[0], constants.omega.shape, t.frequency),
        zeta=stacked.zeta * factor(keys[1], constants.zeta.shape, t.damping),
        sensor_constant=stacked.sensor_constant
        * factor(keys[2], constants.sensor_constant.shape, t.sensor_constant),
        actuator_constant=stacked.actuator_constant
        * factor(keys[3], constants.actuator_constant.shape, t.actuator_constant),
    )


# --------------------------------------------------------------------------- scenarios


@dataclasses.dataclass(frozen=True)
class ScenarioMix:
    """How a scenario set is drawn (all of one `horizon_s`, seconds).

    Circles: eq. (21) variants, radius and centre offset uniform, revolution frequency
    from `circle_frequencies_hz` with n_rev revolutions filling `horizon_s − rest_s`,
    start ramp from `circle_ramps_s`. Random smooth: `RandomSmooth.sample`. Point to
    point: quintic moves between two poses uniform in a box around home, move time
    uniform, started after a uniform delay (both on a `p2p_time_grid_s` grid). Initial
    disturbance: every member gets q̇(0) ~ N(0, σ²) per mode with probability
    `disturbed_fraction`, σ = `disturbance_std` (q per unit √(m_b L), so w ≈ 0.1 mm at
    q ≈ 1e−5; q̇ ≈ ω q ≈ 6e−3 in the paper circle).
    """

    circles: float = 0.4  # fractions of the set; normalised
    random_smooth: float = 0.35
    point_to_point: float = 0.25
    rest_s: float = 0.3
    circle_radius_m: tuple[float, float] = (0.005, 0.012)
    circle_offset_m: float = 0.004
    circle_frequencies_hz: tuple[float, ...] = (4.0, 5.0, 6.0)
    circle_ramps_s: tuple[float, ...] = (1e-3, 2e-3, 5e-3, 10e-3)
    p2p_offset_m: float = 0.012
    p2p_rotation_rad: float = math.radians(2.0)
    p2p_move_s: tuple[float, float] = (0.1, 0.4)
    p2p_time_grid_s: float = 0.05  # move and delay times are rounded to it (fewer compilations)
    disturbed_fraction: float = 0.5
    disturbance_std: float = 1e-3


def sample_trajectories(
    seed: int,
    n: int,
    horizon_s: float,
    mix: ScenarioMix = ScenarioMix(),
    include_paper_circle: bool = False,
) -> list[Any]:
    """`n` trajectories of duration `horizon_s`, drawn from `seed` (NumPy's generator for
    the static timing fields, JAX's for `RandomSmooth`). With `include_paper_circle` the
    first is the paper circle itself (5 revolutions at 5 Hz, 1 ms ramp) when it fits."""
    motion = horizon_s - mix.rest_s
    if not motion > 0:
        raise ValueError(f"horizon_s={horizon_s!r} leaves no motion before the {mix.rest_s} s rest")
    rng = np.random.default_rng(seed)
    weights = np.array([mix.circles, mix.random_smooth, mix.point_to_point], dtype=float)
    counts = np.floor(weights / weights.sum() * n).astype(int)
    for i in np.argsort(-(weights / weights.sum() * n - counts))[: n - counts.sum()]:
        counts[i] += 1
    out: list[Any] = []
    paper = PaperCircle()
    if include_paper_circle and n > 0 and paper.motion_time <= horizon_s:
        out.append(PaperCircle(rest=horizon_s - paper.motion_time))
        counts[0] = max(counts[0] - 1, 0)
    for _ in range(counts[0]):
        f = float(rng.choice(mix.circle_frequencies_hz))
        ramp = float(rng.choice(mix.circle_ramps_s))
        n_rev = max(1, int(math.floor((motion - ramp) * f + 1e-9)))
        stop = n_rev / f + ramp
        angle = rng.uniform(0, 2 * math.pi)
        offset = rng.uniform(0, mix.circle_offset_m)
        out.append(
            PaperCircle(
                radius=float(rng.uniform(*mix.circle_radius_m)),
                center_x=-0.010 + offset * math.cos(angle),
                center_y=offset * math.sin(angle),
                frequency_hz=f,
                n_rev=n_rev,
                t_ramp=ramp,
                rest=horizon_s - stop,
            )
        )
    jax_key = jax.random.key(seed)
    for k in range(counts[1]):
        out.append(
            RandomSmooth.sample(
                jax.random.fold_in(jax_key, k), motion_time=motion, rest=horizon_s - motion
            )
        )
    home = np.asarray(HOME_POSE)
    box = np.array([mix.p2p_offset_m, mix.p2p_offset_m, mix.p2p_rotation_rad])
    grid = mix.p2p_time_grid_s
    for _ in range(counts[2]):
        move = min(max(grid * round(rng.uniform(*mix.p2p_move_s) / grid), grid), motion)
        delay = grid * math.floor(rng.uniform(0, motion - move) / grid)
        start = home + rng.uniform(-1, 1, 3) * box
        end = home + rng.uniform(-1, 1, 3) * box
        out.append(
            PointToPoint(
                start=jnp.asarray(start),
                end=jnp.asarray(end),
                move_time=move,
                delay=delay,
                rest=horizon_s - delay - move,
            )
        )
    return out


def describe_trajectory(trajectory: Any) -> dict[str, Any]:
    """A JSON-able description: family and fields."""
    out: dict[str, Any] = {"family": type(trajectory).__name__}
    for f in dataclasses.fields(trajectory):
        value = getattr(trajectory, f.name)
        out[f.name] = value if isinstance(value, (int, float)) else np.asarray(value).tolist()
    return out


# --------------------------------------------------------------------------- batches


@dataclasses.dataclass(frozen=True)
class Member:
    """What one batch member is (host-side bookkeeping, not traced)."""

    scenario: int  # index into the trajectory list
    plant: int  # index of the plant draw
    motion_end_s: float
    disturbed: bool


DRAWN_LEAVES = ("omega", "zeta", "sensor_constant", "actuator_constant")  # what draw_plants varies


@pytree_dataclass
class RobustBatch:
    """B closed-loop rollouts to average a loss over: scenario × plant members.

    `constants` has a leading axis B on every leaf, but only the leaves named in
    `varying` may differ between members (the others are read from member 0): the
    rollout then keeps A_s, A_a and the patch shapes shared, which is what makes the
    batched loss fast (`rollout_draws`). `varying=None` batches every leaf.

    With `shared_drive` the drive is one trajectory's forcing (N, ...), computed with the
    nominal plant and shared by all members (memory N instead of B·N; the forcing
    increments of a ±5 % frequency draw then differ by 0.04–1.4 % on modes 1–5).
    """

    constants: ModelConstants  # (B, ...) the plant of each member
    drive: Drive  # (B, N, ...), or (N, ...) with shared_drive
    initial_state: PlantState  # (B, 3, r)
    shared_drive: bool = static_field(default=False)
    varying: tuple[str, ...] | None = static_field(default=DRAWN_LEAVES)

    @property
    def size(self) -> int:
        return self.initial_state.q.shape[0]

    @property
    def n_samples(self) -> int:
        n = self.drive.dq.shape[0 if self.shared_drive else 1]
        return n // self.constants.substeps

    @property
    def batched(self) -> tuple[str, ...]:
        """The `rollout_batch` inputs that carry the batch axis."""
        names = ("constants", "initial_state")
        return names if self.shared_drive else (*names, "drive")


def _array_fields(constants: ModelConstants) -> list[str]:
    return [f.name for f in dataclasses.fields(constants) if not f.metadata.get("static", False)]


def check_varying(constants: ModelConstants, varying: Sequence[str]) -> None:
    """Raise unless every leaf of the batched `constants` outside `varying` is the same
    for all members (concrete arrays)."""
    names = _array_fields(constants)
    unknown = set(varying) - set(names)
    if unknown:
        raise ValueError(f"unknown constants leaves {sorted(unknown)}; choose among {names}")
    for name in names:
        if name in varying:
            continue
        value = np.asarray(getattr(constants, name))
        if not (value == value[:1]).all():
            raise ValueError(
                f"the plant draws differ in {name!r}, which is not among the varying leaves "
                f"{tuple(varying)}"
            )


def _draw_inputs(
    constants: ModelConstants, varying: Sequence[str], drive_batched: bool
) -> tuple[ModelConstants, tuple[str, ...]]:
    """`rollout_batch`'s constants and `batched` names for plant draws that differ only in
    the `varying` leaves (see `rollout_draws`)."""
    shared = jax.tree.map(lambda x: x[0], constants)
    plants = shared.replace(**{name: getattr(constants, name) for name in varying})
    batched = (
        *(f"constants.{name}" for name in varying),
        "initial_state",
        *(("drive",) if drive_batched else ()),
    )
    return plants, batched


def rollout_draws(
    constants: ModelConstants,
    varying: Sequence[str],
    drive: Drive,
    drive_batched: bool,
    controller: Any,
    controller_params: Any,
    controller_state: Any,
    initial_state: PlantState,
    record: Any,
    unroll: int = 1,
    checkpoint_every: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> RolloutResult:
    """`rollout_batch` over B plant draws that differ only in the `varying` leaves of
    `constants` (each leaf (B, ...); the others are taken from member 0 and stay shared
    inside the scan, so the per-link matrix products are shared-matrix products instead
    of B small batched ones): `rollout_batch` with `batched` = "constants.<leaf>" for the
    varying leaves, "initial_state", and "drive" when `drive_batched`.
    `controller_params` and `controller_state` are shared by all members. With a `mesh`,
    the members are split over its `mesh_axis` (see `rollout_batch`)."""
    plants, batched = _draw_inputs(constants, varying, drive_batched)
    return rollout_batch(
        plants,
        drive,
        controller,
        controller_params,
        controller_state,
        initial_state,
        record,
        batched=batched,
        unroll=unroll,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
        mesh_axis=mesh_axis,
    )


def build_batch(
    geometry: Geometry,
    constants: ModelConstants,
    trajectories: Sequence[Any],
    plants: ModelConstants,
    seed: int,
    horizon_s: float,
    mix: ScenarioMix = ScenarioMix(),
    varying: Sequence[str] = DRAWN_LEAVES,
) -> tuple[RobustBatch, list[Member]]:
    """The product batch trajectories × plants (B = S·P, member (s, p) at s·P + p), each
    member's forcing integrated with its own plant; initial disturbances drawn from
    `seed` (see `ScenarioMix`). `plants` has a leading axis P (`draw_plants`) and may
    differ only in the `varying` leaves."""
    n_plants = plants.omega.shape[0]
    scenarios = [
        sample_motion(t, geometry, constants.dt, constants.substeps, duration=horizon_s)
        for t in trajectories
    ]
    lengths = {s.since_stop.shape[0] for s in scenarios}
    if len(lengths) != 1:
        raise ValueError(f"trajectories disagree on the number of plant steps: {sorted(lengths)}")
    s_idx = np.repeat(np.arange(len(scenarios)), n_plants)
    p_idx = np.tile(np.arange(n_plants), len(scenarios))
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
    member_scenarios = jax.tree.map(lambda x: x[s_idx], stacked)
    member_plants = jax.tree.map(lambda x: x[p_idx], plants)
    drive = jax.jit(jax.vmap(rigid_drive))(member_scenarios, member_plants)
    size = len(s_idx)
    rng = np.random.default_rng(seed)
    disturbed = rng.uniform(size=size) < mix.disturbed_fraction
    q_dot = rng.normal(scale=mix.disturbance_std, size=(size, *constants.omega.shape))
    q_dot = q_dot * disturbed[:, None, None]
    dtype = constants.omega.dtype
    state = PlantState(q=jnp.zeros(q_dot.shape, dtype), q_dot=jnp.asarray(q_dot, dtype))
    members = [
        Member(int(s), int(p), float(trajectories[s].motion_time), bool(d))
        for s, p, d in zip(s_idx, p_idx, disturbed, strict=True)
    ]
    check_varying(plants, varying)
    batch = RobustBatch(
        constants=member_plants, drive=drive, initial_state=state, varying=tuple(varying)
    )
    return batch, members


# --------------------------------------------------------------------------- loss


def rollout_losses(
    gains: ModalGains,
    batch: RobustBatch,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """The loss of each member, (B,): Σ over samples of `sample_cost` under modal
    feedback with `gains` (shared by all members). With a `mesh` the members are split
    over its `mesh_axis` (B a multiple of its size) and the gains replicated; the result
    is then sharded along its axis."""
    if batch.varying is not None:
        constants, batched = _draw_inputs(batch.constants, batch.varying, not batch.shared_drive)
    else:
        constants, batched = batch.constants, batch.batched
    result = rollout_batch(
        constants,
        batch.drive,
        modal_feedback,
        gains,
        gains.init_state(),
        batch.initial_state,
        CostRecord(weights),
        batched=batched,
        unroll=unroll,
        checkpoint_every=checkpoint_every,
        mesh=mesh,
        mesh_axis=mesh_axis,
    )
    return jnp.sum(result.recorded, axis=-1)


def batch_loss(
    params: Any,
    batch: RobustBatch,
    parametrisation: Parametrisation,
    base: ModalGains,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Array:
    """Mean over the batch of `rollout_losses` with the gains of `params`. With a `mesh`
    the rollouts are sharded over its `mesh_axis` (B must be a multiple of its size) and
    the mean (and, under `jax.grad`, the sum of the members' gradients) is reduced across
    devices by XLA; with a one-device mesh it is the unsharded loss."""
    gains = parametrisation.gains(params, base)
    losses = rollout_losses(gains, batch, weights, checkpoint_every, unroll, mesh, mesh_axis)
    return jnp.mean(losses)


def make_loss(
    parametrisation: Parametrisation,
    base: ModalGains,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    checkpoint_every: int | None = None,
    unroll: int = 1,
    mesh: jax.sharding.Mesh | None = None,
    mesh_axis: str = "batch",
) -> Callable[[Any, RobustBatch], Array]:
    """`batch_loss` as a function of (params, batch) only, ready for `jax.jit` and
    `jax.value_and_grad` (the batch is an argument, not a baked-in constant); sharded
    over `mesh` when one is given."""

    def loss(params: Any, batch: RobustBatch) -> Array:
        return batch_loss(
            params, batch, parametrisation, base, weights, checkpoint_every, unroll, mesh, mesh_axis
        )

    return loss


def shard_batch(
    batch: RobustBatch, mesh: jax.sharding.Mesh, mesh_axis: str = "batch"
) -> RobustBatch:
    """`batch` placed on `mesh` once: every member-indexed array split along axis 0 over
    `mesh_axis` (`NamedSharding(mesh, P(mesh_axis))`), a shared drive replicated. Optional
    (a jitted sharded loss reshards unplaced inputs itself), but it saves that copy per
    call. B must be a multiple of the axis size."""
    from jax.sharding import NamedSharding, PartitionSpec

    devices = mesh.shape[mesh_axis]
    if batch.size % devices:
        raise ValueError(
            f"batch size {batch.size} is not a multiple of the {devices} devices of mesh "
            f"axis {mesh_axis!r}"
        )
    split = NamedSharding(mesh, PartitionSpec(mesh_axis))
    whole = NamedSharding(mesh, PartitionSpec())
    return batch.replace(
        constants=jax.device_put(batch.constants, split),
        drive=jax.device_put(batch.drive, whole if batch.shared_drive else split),
        initial_state=jax.device_put(batch.initial_state, split),
    )


# --------------------------------------------------------------------------- optimisation


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The tuning loop's settings.

    `schedule`: "constant", "cosine" (decay to `final_fraction` of the rate over
    `steps`), "exponential" (× `decay_rate` per step) or "warmup_cosine" (linear warm-up
    over `warmup_steps`, then cosine). `clip_norm`: clip the gradient's global norm
    (None: off). Early stopping: every `eval_every` steps the validation loss is
    computed; training stops after `patience` evaluations without a relative improvement
    of `min_improvement`. A non-finite loss or gradient rejects the step: the parameters
    stay, the step is retried `backtrack` times smaller, at most `max_rejections` times in
    a row.
    """

    steps: int = 40
    optimizer: Literal["adam", "sgd"] = "adam"
    learning_rate: float = 0.05
    schedule: Literal["constant", "cosine", "exponential", "warmup_cosine"] = "cosine"
    final_fraction: float = 0.1
    decay_rate: float = 0.98
    warmup_steps: int = 0
    clip_norm: float | None = 1.0
    eval_every: int = 5
    patience: int = 3
    min_improvement: float = 1e-3
    backtrack: float = 0.5
    max_rejections: int = 6

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ValueError(f"steps must be an integer ≥ 0, got {self.steps!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        if self.schedule not in ("constant", "cosine", "exponential", "warmup_cosine"):
            raise ValueError(f"unknown schedule {self.schedule!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0 or None, got {self.clip_norm!r}")
        if not (isinstance(self.eval_every, int) and self.eval_every >= 1):
            raise ValueError(f"eval_every must be an integer ≥ 1, got {self.eval_every!r}")
        if not (isinstance(self.patience, int) and self.patience >= 1):
            raise ValueError(f"patience must be an integer ≥ 1, got {self.patience!r}")
        if not 0 < self.backtrack < 1:
            raise ValueError(f"backtrack must lie in (0, 1), got {self.backtrack!r}")


def make_optimizer(config: OptimizerConfig):
    """The optax transformation of `config`: clipping, then Adam (or SGD) with the
    learning-rate schedule."""
    import optax

    lr, n = config.learning_rate, max(config.steps, 1)
    if config.schedule == "constant":
        schedule = optax.constant_schedule(lr)
    elif config.schedule == "cosine":
        schedule = optax.cosine_decay_schedule(lr, n, alpha=config.final_fraction)
    elif config.schedule == "exponential":
        schedule = optax.exponential_decay(lr, 1, config.decay_rate)
    else:
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, lr, max(config.warmup_steps, 1), n, end_value=lr * config.final_fraction
        )
    base = optax.adam(schedule) if config.optimizer == "adam" else optax.sgd(schedule)
    if config.clip_norm is None:
        return base
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), base)


def tree_is_finite(tree: Any) -> bool:
    """Whether every leaf of `tree` is finite (concrete arrays)."""
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


@dataclasses.dataclass
class StepRecord:
    """One iteration of `optimize`."""

    step: int
    loss: float  # training loss at the parameters after this step (if accepted)
    grad_norm: float
    accepted: bool
    step_scale: float  # multiplier of the optimizer's update (< 1 after rejections)
    validation: float | None = None
    reason: str | None = None  # why a step was rejected


@dataclasses.dataclass
class OptimizationResult:
    """The best parameters (lowest validation loss, else the last accepted) and the run."""

    params: Any
    best_step: int
    initial_loss: float
    final_loss: float  # training loss at `params`
    initial_validation: float | None
    best_validation: float | None
    history: list[StepRecord]
    stopped: str  # "steps", "early stopping" or "rejections"

    @property
    def rejected(self) -> list[StepRecord]:
        return [r for r in self.history if not r.accepted]

    def summary(self) -> dict[str, Any]:
        """The run in JSON-able numbers (for configuration records)."""
        return {
            "stopped": self.stopped,
            "best_step": self.best_step,
            "initial_train_loss": self.initial_loss,
            "final_train_loss": self.final_loss,
            "initial_validation_loss": self.initial_validation,
            "best_validation_loss": self.best_validation,
            "rejected_steps": [{"step": r.step, "reason": r.reason} for r in self.rejected],
        }


def _global_norm(tree: Any) -> float:
    return float(np.sqrt(sum(np.sum(np.square(np.asarray(x))) for x in jax.tree.leaves(tree))))


def optimize(
    value_and_grad: Callable[[Any], tuple[Array, Any]],
    params: Any,
    config: OptimizerConfig = OptimizerConfig(),
    validate: Callable[[Any], Array] | None = None,
    callback: Callable[[StepRecord], None] | None = None,
) -> OptimizationResult:
    """Minimise a loss from `params` with `value_and_grad(params) -> (loss, grads)`
    (jit it). `validate(params) -> loss` drives early stopping and the choice of the
    returned parameters. A step whose loss or gradient is non-finite is rejected: the
    parameters and optimizer state stay, and the step is retried with its update scaled
    by `config.backtrack`; it is reported in the history (and to `callback`) with its
    reason. Raises ValueError if the starting point itself is non-finite."""
    import optax

    optimizer = make_optimizer(config)
    loss, grads = value_and_grad(params)
    loss = float(loss)
    if not (math.isfinite(loss) and tree_is_finite(grads)):
        raise ValueError(f"the starting parameters give a non-finite loss ({loss}) or gradient")
    state = optimizer.init(params)
    initial_loss = loss
    validation = None if validate is None else float(validate(params))
    if validation is not None and not math.isfinite(validation):
        raise ValueError(
            f"the starting parameters give a non-finite validation loss ({validation})"
        )
    best = (validation if validation is not None else loss, params, 0, loss)
    history: list[StepRecord] = []
    scale, in_a_row, stale, stopped = 1.0, 0, 0, "steps"
    for step in range(1, config.steps + 1):
        updates, new_state = optimizer.update(grads, state, params)
        updates = jax.tree.map(lambda u, s=scale: s * u, updates)
        candidate = optax.apply_updates(params, updates)
        c_loss, c_grads = value_and_grad(candidate)
        c_loss = float(c_loss)
        finite_loss, finite_grad = math.isfinite(c_loss), tree_is_finite(c_grads)
        if not (finite_loss and finite_grad and tree_is_finite(candidate)):
            reason = "non-finite loss" if not finite_loss else "non-finite gradient"
            record = StepRecord(step, c_loss, math.nan, False, scale, reason=reason)
            history.append(record)
            if callback is not None:
                callback(record)
            scale *= config.backtrack
            in_a_row += 1
            if in_a_row >= config.max_rejections:
                stopped = "rejections"
                break
            continue
        params, state, loss, grads = candidate, new_state, c_loss, c_grads
        in_a_row = 0
        record = StepRecord(step, loss, _global_norm(grads), True, scale)
        if validate is None:
            if loss < best[0]:
                best = (loss, params, step, loss)
        elif step % config.eval_every == 0 or step == config.steps:
            value = float(validate(params))
            record.validation = value
            if math.isfinite(value) and value < best[0] * (1 - config.min_improvement):
                best, stale = (value, params, step, loss), 0
            else:
                stale += 1
        history.append(record)
        if callback is not None:
            callback(record)
        if validate is not None and stale >= config.patience:
            stopped = "early stopping"
            break
    return OptimizationResult(
        params=best[1],
        best_step=best[2],
        initial_loss=initial_loss,
        final_loss=best[3],
        initial_validation=validation,
        best_validation=best[0] if validate is not None else None,
        history=history,
        stopped=stopped,
    )
