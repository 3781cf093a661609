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
import functools
import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.constants import ModelConstants, model_constants
from flexjax.control import modal_coordinates, modal_filter_matrix, no_control
from flexjax.drive import Drive, quasi_static, rigid_drive, sample_motion
from flexjax.kinematics import JointMotion
from flexjax.loop import Sample, SensorNoise
from flexjax.metrics import (
    PeriodCosts,
    quasi_static_share,
    reference_from_uncontrolled,
    rollout_metrics,
    summarize,
)
from flexjax.objective import ObjectiveWeights, voltage_rate
from flexjax.params import PlantParams
from flexjax.plant import PlantState, patch_deflection, sensor_voltages
from flexjax.randomize import DRAWN_LEAVES, PlantSpread, draw, draw_axes
from flexjax.rollout import rollout_batch
from flexjax.trajectories import (
    SPLITS,
    PaperCircle,
    TrajectoryMix,
    sample_trajectories,
    trajectory_hash,
)

__all__ = [
    "SET_NAMES",
    "Candidate",
    "Classical",
    "Evaluation",
    "HarnessConfig",
    "MemberSet",
    "Policy",
    "Records",
    "Suite",
    "evaluate",
    "make_member_set",
    "make_suite",
    "member_trajectories",
    "run_classical",
    "run_policy",
    "set_metrics",
    "zero_policy",
]

# Voltage limit of a candidate: none, one value (V), or per set name the members' (B,) values.
VoltageLimit = float | Mapping[str, np.ndarray] | None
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
        if self.r_ctrl is not None:
            return self.r_ctrl
        nyquist = 0.5 / self.control_period
        below = int(np.sum(np.asarray(constants.omega[0]) / (2 * math.pi) < nyquist))
        return max(1, min(3, below, constants.n_patches))

    def velocity_cutoff_hz(self) -> float:
        return min(2000.0, 0.4 / self.control_period) if self.cutoff_hz is None else self.cutoff_hz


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


# ---------------------------------------------------------------------------------------
# candidates


@dataclasses.dataclass(frozen=True)
class Classical:
    """A flexjax controller (hashable function) with its parameters and initial state,
    shared by every member. `voltage_limit` (V) lowers the amplifier limit for this
    candidate (an equal-voltage comparison): one value, or per set name the (B,) limits
    of its members (`VoltageLimit`)."""

    controller: Callable
    params: Any = None
    state: Any = None
    privileged: bool = False
    voltage_limit: VoltageLimit = None
    # Parameters and initial state that depend on the member (a feedforward reads the
    # member's planned motion): `member_inputs(suite, s)` returns them with a leading
    # member axis (B, ...) on every leaf, replacing `params` and `state`.
    member_inputs: Callable[[Suite, MemberSet], tuple[Any, Any]] | None = None


@dataclasses.dataclass(frozen=True)
class Policy:
    """An observation → action policy run through the environment.

    `act(obs)` maps (B, n_obs) float32 observations to (B, n_act) actions in [−1, 1];
    `reset()` (optional) is called before each set. `env_kwargs` are the environment's
    constructor arguments the policy was trained with (action scale, history, reward
    weights, …); the suite's timing, plant, noise and members override theirs, and a
    different control period is refused. `voltage_limit` (V) clips the applied voltage
    to ±limit (an equal-voltage comparison; as `Classical`'s)."""

    act: Callable[[np.ndarray], np.ndarray]
    env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    reset: Callable[[], None] | None = None
    privileged: bool = False
    voltage_limit: VoltageLimit = None


Candidate = Classical | Policy


def _member_limits(limit: VoltageLimit, s: MemberSet) -> np.ndarray | None:
    """(B,) voltage limits of the members of `s`, or None."""
    if limit is None:
        return None
    if isinstance(limit, Mapping):
        values = np.asarray(limit[s.name], dtype=float)
    else:
        values = np.full(s.size, float(limit))
    if values.shape != (s.size,) or not (np.isfinite(values).all() and (values > 0).all()):
        raise ValueError(
            f"voltage limits of set {s.name!r} must be {s.size} finite values > 0, got {values}"
        )
    return values


def zero_policy(n_actions: int = 9) -> Policy:
    """Zero actions: no control, through the environment."""
    return Policy(act=lambda obs: np.zeros((obs.shape[0], n_actions), np.float32))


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


def _record(constants: ModelConstants, sample: Sample) -> tuple:
    return sample.state.q, sample.state.q_dot, sample.v_cmd, sample.v_act, sample.cost


@functools.partial(jax.jit, static_argnames=("weights",))
def _voltage_costs(weights, v_saturation, v_cmd, v_act, period):
    """(B, N_c) the voltage terms of every period: `voltage_rate` of its held voltages
    (B, N_c, 3, m) × the period (s), with each member's limit `v_saturation` (() or (B,))."""
    limits = jnp.broadcast_to(jnp.asarray(v_saturation, v_act.dtype), v_act.shape[:1])
    rate = jax.vmap(  # members
        jax.vmap(lambda c, a, v: voltage_rate(weights, v, c, a), in_axes=(0, 0, None))
    )(v_cmd, v_act, limits)
    return rate * period


def noise_keys(s: MemberSet) -> jax.Array:
    """The members' sensor-noise keys: those of the episodes their reset keys start."""
    from envs.functional import episode_key

    return jax.vmap(episode_key)(s.reset_keys)


def _member_axes(constants: ModelConstants) -> ModelConstants:
    """The in_axes of a set's plants: 0 on the drawn leaves (and on v_saturation where
    each member has its own voltage limit), None on the shared ones."""
    axes = draw_axes(constants)
    if constants.v_saturation.ndim:  # a voltage limit per member
        axes = axes.replace(v_saturation=0)
    return axes


def _pad(tree: Any, axes: Any, size: int, multiple: int) -> Any:
    """`tree` with the leaves whose axis in `axes` (a prefix, as vmap's in_axes) is 0
    padded along it from `size` to a multiple of `multiple` (repeating the last
    member); shared leaves unchanged."""
    extra = -size % multiple
    if not extra:
        return tree

    def pad(axis, subtree):
        if axis is None:
            return subtree
        return jax.tree.map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]), subtree
        )

    return jax.tree.map(pad, axes, tree, is_leaf=lambda x: x is None)


@functools.partial(jax.jit, static_argnames=("controller", "weights", "mesh", "per_member"))
def _classical(
    controller, weights, constants, drive, params, state, initial, noise, mesh=None,
    per_member=False,
):  # fmt: skip
    in_axes = {"constants": _member_axes(constants), "drive": 0}
    if per_member:
        in_axes["controller_params"] = in_axes["controller_state"] = 0
    if initial is not None:
        in_axes["initial_state"] = 0
    if noise is not None:
        in_axes["noise"] = 0
    result = rollout_batch(
        constants, drive, controller, params, state, initial, _record,
        in_axes=in_axes, weights=weights, noise=noise, mesh=mesh,
    )  # fmt: skip
    return result.recorded


def run_classical(
    suite: Suite, name: str, candidate: Classical, mesh: jax.sharding.Mesh | None = None
) -> Records:
    """Records of `candidate` on set `name`, batched on the plant (sharded over the mesh's
    "batch" axis when given; the members are then padded to a multiple of the mesh's
    device count, the shared plant leaves left as they are)."""
    s = suite.set(name)
    constants = s.constants
    limit = _member_limits(candidate.voltage_limit, s)
    if limit is not None:
        limit = jnp.asarray(limit, constants.v_saturation.dtype)
        saturation = jnp.minimum(constants.v_saturation, limit)
        constants = constants.replace(v_saturation=saturation)
    noise = None
    sigma = suite.config.sensor_noise
    if sigma > 0:
        sigmas = jnp.full((s.size,), sigma, constants.omega.dtype)
        noise = SensorNoise(sigma=sigmas, key=noise_keys(s))
    per_member = candidate.member_inputs is not None
    params, state = (candidate.member_inputs(suite, s) if per_member
                     else (candidate.params, candidate.state))  # fmt: skip
    inputs = (constants, suite.drives[name], s.initial_state, noise, params, state)
    if mesh is not None:  # the members' leaves: whole shards
        axes = (_member_axes(constants), 0, 0, 0, 0 if per_member else None,
                0 if per_member else None)  # fmt: skip
        inputs = _pad(inputs, axes, s.size, mesh.devices.size)
    constants, drive, initial, noise, params, state = inputs
    weights = suite.config.weights
    recorded = _classical(
        candidate.controller, weights.vibration_only(), constants, drive, params, state,
        initial, noise, mesh=mesh, per_member=per_member,
    )  # fmt: skip
    q, q_dot, v_cmd, v_act, cost = (np.asarray(x)[: s.size] for x in recorded)
    limits = np.asarray(constants.v_saturation)
    limits = limits[: s.size] if limits.ndim else limits
    voltage = _voltage_costs(weights, limits, v_cmd, v_act, suite.params.control_period)
    return Records(
        q=q, q_dot=q_dot, v_cmd=v_cmd, v_act=v_act, cost_vib=cost,
        cost_voltage=np.asarray(voltage),
    )  # fmt: skip


# Constructor arguments of the environment that the suite fixes (the policy's are overridden).
_SUITE_ENV_KEYS = (
    "scenario", "scenario_options", "scenario_pool", "scenario_seed", "scenario_split",
    "randomize", "links", "dt", "r_sim", "saturation", "sensor_noise", "control_period",
    "reward_weights",
)  # fmt: skip


def _env_params(suite: Suite, s: MemberSet, env_kwargs: Mapping[str, Any]):
    from envs.functional import EnvConfig

    period = env_kwargs.get("control_period", suite.config.control_period)
    if not math.isclose(float(period), suite.config.control_period, rel_tol=1e-9):
        raise ValueError(
            f"the policy acts every {period!r} s, the suite's control period is "
            f"{suite.config.control_period!r} s: every candidate must use the same period"
        )
    links = tuple(env_kwargs.get("links", (0, 1, 2)))
    if links != (0, 1, 2):
        raise ValueError(f"the harness scores three-link policies, got links={links!r}")
    own = {k: v for k, v in env_kwargs.items() if k not in _SUITE_ENV_KEYS}
    config = EnvConfig(
        **own,
        scenario=s.trajectories,
        dt=suite.config.dt,
        r_sim=suite.config.r_sim,
        saturation=suite.config.saturation,
        sensor_noise=suite.config.sensor_noise,
        control_period=suite.config.control_period,
        # The env's cost is the kernel's: its vibration part here (`Records.cost_vib`);
        # the voltage terms come from the recorded voltages, as on the classical path.
        reward_weights=suite.config.weights.vibration_only(),
        # A perturbed set needs the pool of plant-free forcing, which each episode
        # integrates with its own plant; the members' plants replace the drawn ones.
        randomize=dataclasses.asdict(suite.config.spread) if s.perturbed else None,
    )
    params, _ = config.build()
    return params


def run_policy(suite: Suite, name: str, candidate: Policy) -> Records:
    """Records of `candidate` on set `name`, stepped through the environment
    (`envs.functional`, one vmapped step for all members per control period)."""
    from envs import functional as F

    s = suite.set(name)
    if s.initial_state is not None:
        raise ValueError(f"set {name!r} starts from disturbed states: policies start at rest")
    params = _env_params(suite, s, candidate.env_kwargs)
    if params.n_steps != s.n_samples:
        raise AssertionError(f"env episode {params.n_steps} ≠ set's {s.n_samples} samples")
    index = jnp.arange(s.size)
    obs, states = jax.vmap(F.reset, in_axes=(0, None, 0))(s.reset_keys, params, index)
    if s.perturbed:
        plants = jax.vmap(F.EpisodePlant.of, in_axes=(draw_axes(s.constants),))(s.constants)
        states = states.replace(plant=plants)
    scale = float(params.action_scale)
    limit = _member_limits(candidate.voltage_limit, s)
    bound = 1.0 if limit is None else np.minimum(1.0, limit / scale)[:, None]  # (B, 1)
    if candidate.reset is not None:
        candidate.reset()
    q, q_dot, v_cmd, v_kernel, v_act, cost = [], [], [], [], [], []
    obs = np.asarray(obs)
    for n in range(s.n_samples):
        action = np.asarray(candidate.act(obs), dtype=np.float32)
        if action.shape != (s.size, params.n_actions):
            raise ValueError(
                f"the policy returned actions of shape {action.shape}, expected "
                f"{(s.size, params.n_actions)}"
            )
        if not np.isfinite(action).all():
            raise ValueError(f"the policy returned non-finite actions at step {n}")
        commanded = np.clip(action, -1.0, 1.0)
        applied = np.clip(commanded, -bound, bound)
        q.append(states.plant_state.q)
        q_dot.append(states.plant_state.q_dot)
        v_cmd.append(commanded)
        v_kernel.append(applied)  # what the environment's kernel commands (× scale)
        obs, states, info = _policy_step(states, applied, params)
        v_act.append(info["v_act"])
        cost.append(info["cost"])
        obs = np.asarray(obs)
    shape = (s.size, s.n_samples, 3, -1)
    stack = lambda xs: np.moveaxis(np.asarray(jnp.stack(xs)), 0, 1)  # noqa: E731
    records_v_act = stack(v_act).reshape(shape)
    # The kernel's command: the applied action (after the voltage limit), clipped to
    # [−1, 1] and scaled in the plant's dtype, as envs.functional.step forms it.
    kernel = np.clip(np.moveaxis(np.stack(v_kernel), 0, 1).astype(records_v_act.dtype), -1, 1)
    voltage = _voltage_costs(
        suite.config.weights, params.constants.v_saturation, (kernel * scale).reshape(shape),
        records_v_act, suite.params.control_period,
    )  # fmt: skip
    return Records(
        q=stack(q),
        q_dot=stack(q_dot),
        v_cmd=(np.moveaxis(np.stack(v_cmd), 0, 1) * scale).reshape(shape),
        v_act=records_v_act,
        cost_vib=stack(cost),
        cost_voltage=np.asarray(voltage),
    )


@jax.jit
def _policy_step(states, actions, params):
    """One env step of every member, each drawing the noise of its new sample from
    fold_in(episode key, n + 1) as the Gymnasium classes do (params is a pytree argument:
    one compilation per environment configuration, shared by all policies)."""
    from envs import functional as F

    def one(state, action):
        key = jax.random.fold_in(state.key, state.step + 1)
        obs, state, _, _, _, info = F.step(key, state, action, params)
        return obs, state, info

    return jax.vmap(one)(states, actions)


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


def set_metrics(
    suite: Suite, name: str, records: Records, reference: Records | None = None
) -> list[dict[str, Any]]:
    """MODEL.md §7 metrics of each member of set `name` (`flexjax.metrics.rollout_metrics`:
    tip deflection, losses, score, voltages, the limit-cycle check); `reference` is the
    uncontrolled records of the same set, with the same plants and noise draws (None:
    `records` are the uncontrolled run, whose runs then also carry `qs_share`)."""
    s = suite.set(name)
    uncontrolled = reference is None
    reference = records if reference is None else reference
    period = suite.params.control_period
    t = np.arange(s.n_samples) * period
    tip = np.asarray(suite.nominal.tip_shapes)
    omega = np.asarray(s.constants.omega)
    residual = _residual_periods(suite, s)
    v_saturation = float(suite.params.v_saturation)
    w_patch, q_hat = _deflection_and_estimate(s, suite.modal_filter, records.q)
    _, q_hat_ref = _deflection_and_estimate(s, suite.modal_filter, reference.q)
    q_qs = _quasi_static_q(suite, s) if uncontrolled else None
    out = []
    for b in range(s.size):
        freqs = omega[b, :, :2] / (2 * math.pi)
        end = float(s.motion_end_s[b])
        ref_costs = PeriodCosts(reference.cost_vib[b], reference.cost_voltage[b], residual[b])
        ref = reference_from_uncontrolled(
            t, reference.q[b], q_hat_ref[b], shapes=tip, motion_end_s=end,
            frequencies_hz=freqs, costs=ref_costs,
        )  # fmt: skip
        costs = PeriodCosts(records.cost_vib[b], records.cost_voltage[b], residual[b])
        m = rollout_metrics(
            t, records.q[b], records.q_dot[b], records.v_act[b], w_patch[b], q_hat[b],
            omega=omega[b], shapes=tip, motion_end_s=end, reference=ref, costs=costs,
            v_saturation=v_saturation, hold_last=True,
        )  # fmt: skip
        if uncontrolled:
            share = quasi_static_share(t, records.q[b], q_qs[b], tip, end)
            m.update(dict.fromkeys(share) if m["diverged"] else share)
        out.append(m)
    return out


@dataclasses.dataclass
class Evaluation:
    """Per candidate and set: the per-member metrics, and the members' ids."""

    runs: dict[str, dict[str, list[dict[str, Any]]]]  # candidate → set → members
    member_ids: dict[str, list[str]]  # set → ids
    records: dict[str, dict[str, Records]]  # candidate → set → records (kept when asked)

    def summary(self, candidate: str, sets: Sequence[str] = NOMINAL_SETS) -> dict[str, Any]:
        """`flexjax.metrics.summarize` over the members of `sets`: mean and KEY.std of
        every key, the score's 95 % bootstrap interval (seed 0), the pooled v_rms."""
        runs = [
            m for name in sets if name in self.runs[candidate] for m in self.runs[candidate][name]
        ]
        return summarize(runs)


def evaluate(
    suite: Suite,
    candidates: Mapping[str, Candidate],
    mesh: jax.sharding.Mesh | None = None,
    keep_records: bool = False,
    log: Callable[[str], None] | None = None,
    reference: Evaluation | None = None,
) -> Evaluation:
    """Every candidate on every set of the suite. The relative metrics need "none": it
    runs first (added when missing), unless `reference`, an earlier evaluation of the
    same suite, supplies its records."""
    candidates = dict(candidates)
    uncontrolled: dict[str, Records] = {}
    if reference is not None and "none" not in candidates:
        uncontrolled = dict(reference.records["none"])
    elif "none" not in candidates:
        candidates = {"none": Classical(no_control), **candidates}
    else:
        candidates = {"none": candidates.pop("none"), **candidates}
    runs: dict[str, dict[str, list]] = {name: {} for name in candidates}
    records: dict[str, dict[str, Records]] = {name: {} for name in candidates}
    for s in suite.sets:
        for name, candidate in candidates.items():
            if log is not None:
                log(f"  {name} on {s.name} ({s.size} members)")
            if isinstance(candidate, Classical):
                rec = run_classical(suite, s.name, candidate, mesh=mesh)
            elif isinstance(candidate, Policy):
                rec = run_policy(suite, s.name, candidate)
            else:
                raise TypeError(f"candidate {name!r} is neither Classical nor Policy")
            if name == "none":
                uncontrolled[s.name] = rec
            reference_records = None if name == "none" else uncontrolled[s.name]
            runs[name][s.name] = set_metrics(suite, s.name, rec, reference_records)
            if keep_records or name == "none":
                records[name][s.name] = rec
    return Evaluation(
        runs=runs, member_ids={s.name: s.member_ids() for s in suite.sets}, records=records
    )
