"""The one evaluator of the project: every controller, the same members, the same records.

A `Suite` is a fixed list of `MemberSet`s on a fixed measurement model (MODEL.md §7):

- "paper_circle" (the paper's trajectory, nominal plant), "random_smooth" and
  "point_to_point" (trajectories of the test split of `flexjax.trajectories`' sampler,
  which training never draws), and "perturbed" (the paper circle and random smooth
  trajectories on plants of `flexjax.randomize.draw`, the project's one plant spread;
  every controller is designed on the nominal plant);
- every controller runs at the same control period (1 ms), reads the same sensors with
  the same white noise, estimates modal velocity the same way ("estimated"), in the
  dtype of JAX's default float. Privileged candidates (ideal velocity, the true modal
  state) may run beside them, marked.

Two ways to run a candidate, one record format:

- `Classical`: a `flexjax.control` law, batched on the plant (`flexjax.rollout_batch`,
  optionally sharded over a `jax.sharding.Mesh`);
- `Policy`: any `act(obs (B, n_obs) float32) -> actions (B, n_act)` (an SB3 agent, a
  zero policy, …) stepped through the environment (`envs.functional.step`, vmapped over
  the members, the policy called once per env step on the host).

Both run `flexjax.loop.control_step` and record, per control sample, q and q̇, the
commanded and applied voltages and the period's costs: the kernel sums the objective
with `weights.vibration_only()` on the plant grid (the period's part of `loss_vib`), and
the voltage terms, constant over a period, are added from the recorded voltages by
`flexjax.objective.voltage_rate` (the function `cost_rate` itself uses), so that `loss`
is the full objective to round-off. Both draw member b's sensor noise from the same key
(`envs.functional.episode_key` of the member's reset key), so a zero policy through the
environment and "none" through `rollout_batch` give the same records to round-off,
noise included. The metrics (`flexjax.metrics`: the tip deflection w(L), the losses, the
score) come from the records by the same code for both paths. Spectral reductions use
one controller-independent modal estimate for everyone: q̂ = W_s V_s with the nominal
modal filter and the noise-free sensor voltages of the member's plant; references
(uncontrolled residual peak at the tip, spectral peaks, loss_vib) come from "none" on
the same member, with the same plant and noise draw, which always runs first. "none"'s
runs also carry `qs_share`, the member's quasi-static share (`flexjax.drive.quasi_static`
at the control samples of the member's motion, `MemberSet.motion_samples`).

The loss is split at the stop by the kernel's own phase: a period counts as residual
when its first plant step has since_stop ≥ 0. Every member of the default sets stops on
a control sample (0.2 s and 1.001 s on the 1 ms grid), so the split is exact; a stop
between samples would put its straddling period into `loss_motion` (`flexjax.metrics`).
A rollout whose applied voltage sits at the amplifier limit on one patch for more than
10 % of the residual samples is diverged (a saturated limit cycle, `diverged_reason`),
as a non-finite or over-5-mm one is; the limit is the amplifier's (`saturation`), not a
candidate's lower `voltage_limit`.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.constants import ModelConstants, model_constants
from flexjax.control import (
    controlled_modes,
    modal_coordinates,
    modal_filter_matrix,
    velocity_cutoff_hz,
)
from flexjax.drive import Drive, quasi_static, rigid_drive, sample_motion
from flexjax.kinematics import JointMotion
from flexjax.objective import ObjectiveWeights
from flexjax.params import PlantParams
from flexjax.plant import PlantState, patch_deflection, sensor_voltages
from flexjax.randomize import DRAWN_LEAVES, PlantSpread, draw, draw_axes
from flexjax.trajectories import (
    SPLITS,
    PaperCircle,
    TrajectoryMix,
    sample_trajectories,
    trajectory_hash,
)

SET_NAMES = ("paper_circle", "random_smooth", "point_to_point", "perturbed")
NOMINAL_SETS = SET_NAMES[:3]


@dataclasses.dataclass(frozen=True)
class HarnessConfig:
    """What every candidate shares: timing, plant, measurement model, member sets.

    `r_ctrl` (None: the modes below the Nyquist frequency 1/(2T), at most 3 — modes 1–2
    at 1 ms) is the size of the metrics' modal estimate and the classical controllers'
    default; `cutoff_hz` (None: min(2 kHz, 0.4/T)) the "estimated" velocity filter's.
    `spread` is the perturbed set's plant spread (`flexjax.randomize.PlantSpread`,
    MODEL.md §5). The sets are drawn from the test split with `seed`. `sensor_noise` is
    the σ (V) of the white noise on every sensor, for every candidate: MODEL.md §7's
    5 mV for comparisons by default, 0 for noise-free runs."""

    control_period: float = 1e-3
    dt: float = 1e-4
    r_sim: int = 5
    saturation: float = 150.0
    sensor_noise: float = 0.005
    r_ctrl: int | None = None
    cutoff_hz: float | None = None
    n_random_smooth: int = 8
    n_point_to_point: int = 8
    n_perturbed: int = 8
    spread: PlantSpread = PlantSpread()
    point_to_point_s: tuple[float, float] = (0.2, 0.3)  # move time, rest
    seed: int = 0
    weights: ObjectiveWeights = ObjectiveWeights()
    # The sampler's split the members are drawn from: "test" for the benchmark; a design
    # choice (e.g. LQG's filter) is made on "validation" members, which have no paper
    # circle (a test member only) and their own plant draws.
    split: str = "test"

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        for name in ("n_random_smooth", "n_point_to_point", "n_perturbed"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name} must be an integer ≥ 0, got {value!r}")
        if not (isinstance(self.sensor_noise, (int, float)) and 0 <= self.sensor_noise < 1e3):
            raise ValueError(f"sensor_noise must be a σ in volts ≥ 0, got {self.sensor_noise!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if not isinstance(self.spread, PlantSpread):
            raise ValueError(f"spread must be a flexjax.randomize.PlantSpread, got {self.spread!r}")
        self.plant_params()  # validates dt, control_period, r_sim, saturation

    def plant_params(self) -> PlantParams:
        return PlantParams.timed(self.r_sim, self.dt, self.control_period, self.saturation)

    def controlled_modes(self, constants: ModelConstants) -> int:
        """`r_ctrl`, or `flexjax.control.controlled_modes` at the control period."""
        if self.r_ctrl is not None:
            return self.r_ctrl
        return controlled_modes(constants, self.control_period)

    def velocity_cutoff_hz(self) -> float:
        """`cutoff_hz`, or `flexjax.control.velocity_cutoff_hz` at the control period."""
        return velocity_cutoff_hz(self.control_period) if self.cutoff_hz is None else self.cutoff_hz


@dataclasses.dataclass
class MemberSet:
    """B members of one duration: each a trajectory, a plant and an initial state."""

    name: str
    trajectories: list[Any]  # B trajectories
    constants: ModelConstants  # the drawn leaves (B, ...), the others shared (`draw_axes`)
    perturbed: bool
    motion_end_s: np.ndarray  # (B,)
    n_samples: int  # N_c control samples
    reset_keys: jax.Array  # (B, 2) each member's env reset key; its noise key follows
    initial_state: PlantState | None = None  # (B, 3, r); None: at rest
    # The joint motion at the control samples, leaves (B, N_c + 1, 3) (`SampledMotion.
    # samples`; for qs_share). None: recomputed from the trajectories when needed.
    motion_samples: JointMotion | None = None

    @property
    def size(self) -> int:
        return len(self.trajectories)

    def member(self, b: int) -> ModelConstants:
        """The plant of member `b`."""
        return self.constants.replace(
            **{name: getattr(self.constants, name)[b] for name in DRAWN_LEAVES}
        )

    def member_ids(self) -> list[str]:
        """An id of each member (set, index, trajectory family, duration, and a digest of
        the trajectory's content hash and the member's plant), to check that every
        candidate saw the same members."""
        out = []
        for b, trajectory in enumerate(self.trajectories):
            digest = hashlib.sha1(trajectory_hash(trajectory).encode())
            for name in DRAWN_LEAVES:
                leaf = np.asarray(getattr(self.constants, name)[b], np.float64)
                digest.update(np.round(leaf, 9).tobytes())
            family = type(trajectory).__name__
            duration = float(trajectory.duration)
            out.append(f"{self.name}/{b}/{family}/{duration:.6g}s/{digest.hexdigest()[:12]}")
        return out


@dataclasses.dataclass
class Suite:
    """The fixed test: config, nominal plant, the sets and their drives."""

    config: HarnessConfig
    params: PlantParams
    nominal: ModelConstants
    sets: list[MemberSet]
    drives: dict[str, Drive]  # set name → (B, N, ...)
    modal_filter: np.ndarray  # (3, r_ctrl, m) nominal W_s, for the metrics' q̂

    def modal_estimate(self, name: str, records: Records) -> np.ndarray:
        """The metrics' q̂ (B, N_c, 3, r_ctrl) of `records` on set `name`: the nominal modal
        filter applied to the noise-free sensor voltages of each member's plant."""
        return np.asarray(_deflection_and_estimate(self.set(name), self.modal_filter, records.q)[1])

    def set(self, name: str) -> MemberSet:
        for s in self.sets:
            if s.name == name:
                return s
        raise KeyError(f"no set {name!r}; the suite has {[s.name for s in self.sets]}")


def make_member_set(
    name: str,
    trajectories: Sequence[Any],
    plants: ModelConstants,
    params: PlantParams,
    perturbed: bool,
    reset_keys: jax.Array,
    initial_state: PlantState | None = None,
) -> tuple[MemberSet, Drive]:
    """A set of `trajectories` (one duration) on `plants` (drawn leaves (B, ...)), and
    the drive of each member with its own plant."""
    motions = [sample_motion(t, params.geometry, params.dt, params.substeps) for t in trajectories]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *motions)
    drive = jax.jit(jax.vmap(rigid_drive, in_axes=(0, draw_axes(plants))))(stacked, plants)
    members = MemberSet(
        name=name,
        trajectories=list(trajectories),
        constants=plants,
        perturbed=perturbed,
        motion_end_s=np.asarray([float(t.motion_time) for t in trajectories]),
        n_samples=motions[0].since_stop.shape[0] // params.substeps,
        reset_keys=reset_keys,
        initial_state=initial_state,
        motion_samples=stacked.samples,
    )
    return members, drive


def _broadcast_plants(nominal: ModelConstants, n: int) -> ModelConstants:
    return nominal.replace(
        **{k: jnp.broadcast_to(getattr(nominal, k), (n, *getattr(nominal, k).shape))
           for k in DRAWN_LEAVES}
    )  # fmt: skip


def member_trajectories(config: HarnessConfig = HarnessConfig(), dtype=None) -> dict[str, list]:
    """The trajectories of each set of `config` (set name → list, possibly empty): the
    paper circle (test split only) and draws of the sampler's `config.split` with
    `config.seed`."""
    dtype = dtype or jnp.result_type(float)
    circle = PaperCircle()
    split = config.split
    # Random smooth members share the paper circle's timing (motion 1.001 s, rest 0.3 s),
    # so that the perturbed set can mix both in one batch.
    smooth = sample_trajectories(
        split, config.seed, config.n_random_smooth, circle.duration,
        TrajectoryMix.only("random_smooth", rest_s=circle.rest), dtype=dtype,
    )  # fmt: skip
    move, rest = config.point_to_point_s
    p2p = sample_trajectories(
        split, config.seed, config.n_point_to_point, move + rest,
        TrajectoryMix.only("point_to_point", rest_s=rest, p2p_move_s=(move, move)), dtype=dtype,
    )  # fmt: skip
    circles = [circle] if split == "test" else []
    perturbed = [*circles, *smooth][: config.n_perturbed]
    if circles:
        perturbed += [circle] * (config.n_perturbed - len(perturbed))
    return {
        "paper_circle": circles,
        "random_smooth": smooth,
        "point_to_point": p2p,
        "perturbed": perturbed,
    }


def _member_keys(key: jax.Array, n: int) -> jax.Array:
    """(n, ...) keys fold_in(key, b), b < n: member b's key does not depend on n."""
    return jax.vmap(lambda b: jax.random.fold_in(key, b))(jnp.arange(n))


def make_suite(config: HarnessConfig = HarnessConfig()) -> Suite:
    """The member sets of `config` (deterministic in its seed)."""
    params = config.plant_params()
    dtype = jnp.result_type(float)
    nominal = model_constants(params, dtype=dtype)
    trajectories = member_trajectories(config, dtype)
    plant_key = jax.random.fold_in(jax.random.key(config.seed), 2)
    if config.split != "test":  # its own plant draws (the test set's stream is unchanged)
        plant_key = jax.random.fold_in(plant_key, 1 + SPLITS.index(config.split))
    # fold_in per member, not split: a smaller suite (the quick profile) is then a prefix
    # of the default one, member for member (plant and noise), as the frozen set requires.
    plant_keys = _member_keys(plant_key, config.n_perturbed)
    drawn = jax.vmap(lambda k: draw(k, nominal, config.spread))(plant_keys)
    drawn = nominal.replace(**{k: getattr(drawn, k) for k in DRAWN_LEAVES})
    groups = [(name, trajectories[name], None) for name in NOMINAL_SETS]
    groups.append(("perturbed", trajectories["perturbed"], drawn))
    reset_root = jax.random.PRNGKey(config.seed + 3)
    sets, drives = [], {}
    for index, (name, trajectories, plants) in enumerate(groups):
        if not trajectories:
            continue
        n = len(trajectories)
        perturbed = plants is not None
        plants = _broadcast_plants(nominal, n) if plants is None else plants
        keys = _member_keys(jax.random.fold_in(reset_root, index), n)
        members, drives[name] = make_member_set(name, trajectories, plants, params, perturbed, keys)
        sets.append(members)
    r_ctrl = config.controlled_modes(nominal)
    return Suite(
        config=config,
        params=params,
        nominal=nominal,
        sets=sets,
        drives=drives,
        modal_filter=np.asarray(modal_filter_matrix(nominal, r_ctrl)),
    )


@dataclasses.dataclass
class Records:
    """Per control sample n of each member: the state at the sample, the voltages held
    over its period and the period's costs: `cost_vib`, the kernel's sum on the plant
    grid of the objective with `weights.vibration_only()`, and `cost_voltage`, the
    period's voltage terms (`flexjax.objective.voltage_rate` × T_c, from the command and
    the applied voltage the kernel saw, with its amplifier or voltage limit)."""

    q: np.ndarray  # (B, N_c, 3, r)
    q_dot: np.ndarray  # (B, N_c, 3, r)
    v_cmd: np.ndarray  # (B, N_c, 3, m) commanded
    v_act: np.ndarray  # (B, N_c, 3, m) applied (after saturation or the voltage limit)
    cost_vib: np.ndarray  # (B, N_c)
    cost_voltage: np.ndarray  # (B, N_c)

    @property
    def cost(self) -> np.ndarray:
        """(B, N_c) the period's full cost (the objective with every weight)."""
        return self.cost_vib + self.cost_voltage


# ---------------------------------------------------------------------------------------
# metrics


@jax.jit
def _estimate(constants, modal_filter, q):
    """Patch deflections (N, 3, m) and q̂ (N, 3, r_ctrl) of one member's records."""
    w = jax.vmap(lambda x: patch_deflection(constants, x))(q)
    v = jax.vmap(lambda x: sensor_voltages(constants, x))(q)
    return w, modal_coordinates(modal_filter, v)


def _deflection_and_estimate(s: MemberSet, modal_filter, q) -> tuple[np.ndarray, np.ndarray]:
    """Patch deflections (B, N, 3, m) and the metrics' q̂ (B, N, 3, r_ctrl) of `q`
    (B, N, 3, r)."""
    filt = jnp.asarray(modal_filter)
    parts = [_estimate(s.member(b), filt, jnp.asarray(q[b])) for b in range(s.size)]
    return tuple(np.stack([np.asarray(p[i]) for p in parts]) for i in range(2))


def _residual_periods(suite: Suite, s: MemberSet) -> np.ndarray:
    """(B, N_c) bool: whether each period counts after the stop, by the kernel's phase
    (since_stop ≥ 0 at the period's first plant step, as `flexjax.objective` weighs it)."""
    since = np.asarray(suite.drives[s.name].since_stop)
    since = np.broadcast_to(since, (s.size, since.shape[-1]))
    return since.reshape(s.size, s.n_samples, suite.params.substeps)[..., 0] >= 0


def _motion_samples(suite: Suite, s: MemberSet) -> JointMotion:
    """The members' joint motion at the control samples, leaves (B, N_c + 1, 3)."""
    if s.motion_samples is not None:
        return s.motion_samples
    p = suite.params
    duration = s.n_samples * p.control_period
    samples = [
        sample_motion(t, p.geometry, p.dt, p.substeps, duration=duration).samples
        for t in s.trajectories
    ]
    return jax.tree.map(lambda *x: jnp.stack(x), *samples)


def _quasi_static_q(suite: Suite, s: MemberSet) -> np.ndarray:
    """q_qs = f / ω² (B, N_c, 3, r) of each member's motion on its own plant, at the
    control samples (`flexjax.drive.quasi_static`)."""
    q_qs = jax.vmap(quasi_static, in_axes=(draw_axes(s.constants), 0))(
        s.constants, _motion_samples(suite, s)
    )
    return np.asarray(q_qs)[:, : s.n_samples]
