"""The evaluation harness of the RL-vs-EMC benchmark: every controller, the same test.

One `Suite` is a fixed set of scenarios on a fixed measurement model (MODEL.md §7):

- sets: "paper_circle" (the paper's trajectory, nominal plant), "random_smooth" and
  "point_to_point" (held-out trajectories drawn from test seeds ≥ `TEST_SEED`, which
  training never uses: RL trains on seeds 0 and 1, tuning on 0–2 + 1000·k offsets of its
  own seed — see `train.rl.RESERVED_SEEDS`), and "perturbed" (the paper circle and
  random smooth trajectories on plants drawn around the nominal one: robustness; every
  controller is designed on the nominal plant);
- every controller runs at the same control period (1 ms), reads the same sensors with
  the same white noise σ, estimates modal velocity the same way ("estimated"), in the
  dtype of JAX's default float (float64 in the benchmark). Privileged candidates (ideal
  velocity, true modal state) may run beside them, marked.

Two ways to run a candidate, one record format:

- `Classical`: a `flexjax.control` controller, batched on the JAX plant
  (`flexjax.rollout_batch`, optionally sharded over a `jax.sharding.Mesh`);
- `Policy`: any `act(obs (B, n_obs) float32) -> actions (B, n_act)` (an SB3 agent, a
  zero policy, …) stepped through the environment itself (`envs.functional.step`,
  vmapped over the set's members, the policy called once per env step on the host).

Both record, per control sample n (the state at the sample, before its period's plant
steps), q and q̇ (B, N_c, 3, r), the commanded and applied voltages (B, N_c, 3, m). The
metrics (`flexjax.metrics.rollout_metrics`, MODEL.md §7 keys) and the tuning loss
(`flexjax.objective.sample_cost` summed over the control samples) are computed from
these records by the same code for both paths, so a zero policy through the env and
"no control" through `rollout_batch` score the same to round-off. Choices:

- Spectral reductions use one controller-independent modal estimate for everyone:
  q̂ = W_s V_s with the nominal modal filter (r_ctrl modes) and the noise-free sensor
  voltages of the member's plant (an RL agent has no q̂ of its own).
- References (uncontrolled residual peak, spectral peaks) come from "none" on the same
  member; "none" is always run first.
- Sensor noise realisations differ between the two paths (same σ, same whiteness): the
  env draws its own, `rollout_batch` folds a per-member key with the sample index.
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
from flexjax.control import modal_filter_matrix, no_control
from flexjax.control.base import Measurement
from flexjax.drive import sample_motion, rigid_drive
from flexjax.geometry import HOME_POSE
from flexjax.metrics import (
    reference_from_uncontrolled,
    rollout_metrics,
    summarize,
)
from flexjax.objective import ObjectiveWeights, sample_cost
from flexjax.params import ModalParams, PlantParams
from flexjax.plant import PlantState, patch_deflection, sensor_voltages
from flexjax.rollout import Sample, SensorNoise, rollout_batch
from flexjax.trajectories import PaperCircle, PointToPoint, RandomSmooth

__all__ = [
    "SET_NAMES",
    "TEST_SEED",
    "Candidate",
    "Classical",
    "HarnessConfig",
    "Policy",
    "Records",
    "ScenarioSet",
    "Suite",
    "evaluate",
    "make_suite",
    "run_classical",
    "run_policy",
    "set_metrics",
    "zero_policy",
]

# Voltage limit of a candidate: none, one value (V), or per set name the members' (B,) values.
VoltageLimit = float | Mapping[str, np.ndarray] | None
TEST_SEED = 1000  # held-out draws: random smooth TEST_SEED, p2p +1, perturbed +2, noise +3
SET_NAMES = ("paper_circle", "random_smooth", "point_to_point", "perturbed")
NOMINAL_SETS = SET_NAMES[:3]


@dataclasses.dataclass(frozen=True)
class HarnessConfig:
    """What every candidate shares: timing, plant, measurement model, scenario sets.

    `r_ctrl` (None: the modes below the Nyquist frequency 1/(2T), at most 3 — modes 1–2
    at 1 ms) is the size of the metrics' modal estimate and the classical controllers'
    default; `cutoff_hz` (None: min(2 kHz, 0.4/T)) the "estimated" velocity filter's.
    `perturbation` holds the relative half-widths of the perturbed set's plant draws
    (keys of `envs.functional.RANDOMIZABLE`, drawn by `randomize_constants`: the
    environments' own domain randomisation)."""

    control_period: float = 1e-3
    dt: float = 1e-4
    r_sim: int = 5
    saturation: float = 150.0
    sensor_noise: float = 0.0
    r_ctrl: int | None = None
    cutoff_hz: float | None = None
    n_random_smooth: int = 8
    n_point_to_point: int = 8
    n_perturbed: int = 8
    perturbation: tuple[tuple[str, float], ...] = (
        ("frequency", 0.05),
        ("damping", 0.2),
        ("sensor_gain", 0.1),
        ("actuator_gain", 0.1),
    )
    point_to_point_s: tuple[float, float] = (0.2, 0.3)  # move time, rest
    seed: int = TEST_SEED
    weights: ObjectiveWeights = ObjectiveWeights()

    def __post_init__(self) -> None:
        for name in ("n_random_smooth", "n_point_to_point", "n_perturbed"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name} must be an integer ≥ 0, got {value!r}")
        if not (isinstance(self.sensor_noise, (int, float)) and 0 <= self.sensor_noise < 1e3):
            raise ValueError(f"sensor_noise must be a σ in volts ≥ 0, got {self.sensor_noise!r}")
        if self.seed < TEST_SEED:
            raise ValueError(
                f"seed={self.seed!r}: test seeds start at {TEST_SEED} (lower ones are training's)"
            )
        self.plant_params()  # validates dt, control_period, r_sim, saturation

    def plant_params(self) -> PlantParams:
        return PlantParams(
            modal=ModalParams(r_sim=self.r_sim, r_ctrl=min(3, self.r_sim)),
            dt=self.dt,
            control_period=self.control_period,
            v_saturation=self.saturation,
        )

    def controlled_modes(self, constants: ModelConstants) -> int:
        if self.r_ctrl is not None:
            return self.r_ctrl
        nyquist = 0.5 / self.control_period
        below = int(np.sum(np.asarray(constants.omega[0]) / (2 * math.pi) < nyquist))
        return max(1, min(3, below, constants.n_patches))

    def velocity_cutoff_hz(self) -> float:
        return min(2000.0, 0.4 / self.control_period) if self.cutoff_hz is None else self.cutoff_hz


@dataclasses.dataclass
class ScenarioSet:
    """B members of one timing: trajectories and each member's plant."""

    name: str
    trajectories: list[Any]  # B trajectories
    constants: ModelConstants  # (B, ...) every leaf
    perturbed: bool
    motion_end_s: np.ndarray  # (B,)
    n_samples: int  # N_c control samples

    @property
    def size(self) -> int:
        return len(self.trajectories)

    def member_ids(self) -> list[str]:
        """An id of each member (set, index, trajectory family, duration, and a digest of
        the trajectory's poses and the member's plant), to check that every candidate saw
        the same scenarios."""
        out = []
        for b, trajectory in enumerate(self.trajectories):
            times = jnp.linspace(0.0, float(trajectory.duration), 11)
            poses = np.asarray(jax.vmap(trajectory.pose)(times), dtype=np.float64)
            plant = [np.asarray(getattr(self.constants, k)[b], np.float64) for k in _PLANT_LEAVES]
            digest = hashlib.sha1(np.round(poses, 12).tobytes())
            for leaf in plant:
                digest.update(np.round(leaf, 9).tobytes())
            name = type(trajectory).__name__
            out.append(
                f"{self.name}/{b}/{name}/{float(trajectory.duration):.6g}s/{digest.hexdigest()[:12]}"
            )
        return out


_PLANT_LEAVES = ("omega", "zeta", "sensor_constant", "actuator_constant")


@dataclasses.dataclass
class Suite:
    """The fixed test: config, nominal plant, the sets and their drives."""

    config: HarnessConfig
    params: PlantParams
    nominal: ModelConstants
    sets: list[ScenarioSet]
    drives: dict[str, Any]  # set name → Drive (B, N, ...)
    modal_filter: np.ndarray  # (3, r_ctrl, m) nominal W_s, for the metrics' q̂

    def modal_estimate(self, name: str, records: Records) -> np.ndarray:
        """The metrics' q̂ (B, N_c, 3, r_ctrl) of `records` on set `name`: the nominal modal
        filter applied to the noise-free sensor voltages of each member's plant."""
        constants = self.set(name).constants
        filt = jnp.asarray(self.modal_filter)
        return np.asarray(_deflection_and_estimate(constants, filt, records.q)[1])

    def set(self, name: str) -> ScenarioSet:
        for s in self.sets:
            if s.name == name:
                return s
        raise KeyError(f"no set {name!r}; the suite has {[s.name for s in self.sets]}")


def _stack(constants: ModelConstants, n: int) -> ModelConstants:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), constants)


def make_suite(config: HarnessConfig = HarnessConfig()) -> Suite:
    """The scenario sets of `config` (deterministic in its seed)."""
    from envs.functional import RANDOMIZABLE, randomize_constants

    params = config.plant_params()
    dtype = jnp.result_type(float)
    nominal = model_constants(params, dtype=dtype)
    circle = PaperCircle()
    keys = jax.random.split(jax.random.PRNGKey(config.seed), max(config.n_random_smooth, 1))
    # Random smooth members share the paper circle's timing (motion 1.001 s, rest 0.3 s),
    # so that the perturbed set can mix both in one batch.
    smooth = [
        RandomSmooth.sample(k, motion_time=circle.motion_time, rest=circle.rest, dtype=dtype)
        for k in keys[: config.n_random_smooth]
    ]
    rng = np.random.default_rng(config.seed + 1)
    home = np.asarray(HOME_POSE)
    box = np.array([0.012, 0.012, math.radians(2.0)])
    move, rest = config.point_to_point_s
    p2p = [
        PointToPoint(
            start=jnp.asarray(home + rng.uniform(-1, 1, 3) * box, dtype),
            end=jnp.asarray(home + rng.uniform(-1, 1, 3) * box, dtype),
            move_time=move,
            rest=rest,
        )
        for _ in range(config.n_point_to_point)
    ]
    spreads = dict(config.perturbation)
    unknown = set(spreads) - set(RANDOMIZABLE)
    if unknown:
        raise ValueError(f"cannot perturb {sorted(unknown)}; choose among {RANDOMIZABLE}")
    spread = jnp.asarray([float(spreads.get(k, 0.0)) for k in RANDOMIZABLE], dtype)
    perturbed_traj = [circle, *smooth][: config.n_perturbed]
    perturbed_traj += [circle] * (config.n_perturbed - len(perturbed_traj))
    plant_keys = jax.random.split(jax.random.PRNGKey(config.seed + 2), max(config.n_perturbed, 1))
    drawn = [randomize_constants(nominal, k, spread) for k in plant_keys[: config.n_perturbed]]

    groups = [
        ("paper_circle", [circle], None),
        ("random_smooth", smooth, None),
        ("point_to_point", p2p, None),
        ("perturbed", perturbed_traj, drawn),
    ]
    sets, drives = [], {}
    for name, trajectories, plants in groups:
        if not trajectories:
            continue
        n = len(trajectories)
        constants = (
            _stack(nominal, n) if plants is None else jax.tree.map(lambda *x: jnp.stack(x), *plants)
        )
        scenarios = [
            sample_motion(t, params.geometry, params.dt, params.substeps, dtype=dtype)
            for t in trajectories
        ]
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
        drives[name] = jax.jit(jax.vmap(rigid_drive))(stacked, constants)
        n_samples = scenarios[0].since_stop.shape[0] // params.substeps
        sets.append(
            ScenarioSet(
                name=name,
                trajectories=list(trajectories),
                constants=constants,
                perturbed=plants is not None,
                motion_end_s=np.asarray([float(t.motion_time) for t in trajectories]),
                n_samples=n_samples,
            )
        )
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


@dataclasses.dataclass(frozen=True)
class Policy:
    """An observation → action policy run through the environment.

    `act(obs)` maps (B, n_obs) float32 observations to (B, n_act) actions in [−1, 1];
    `reset()` (optional) is called before each set. `env_kwargs` are the environment's
    constructor arguments the policy was trained with (action scale, history, reward
    weights, …); the suite's timing, plant, noise and scenarios override theirs, and a
    different control period is refused. `voltage_limit` (V) clips the applied voltage
    to ±limit (an equal-voltage comparison; as `Classical`'s)."""

    act: Callable[[np.ndarray], np.ndarray]
    env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    reset: Callable[[], None] | None = None
    privileged: bool = False
    voltage_limit: VoltageLimit = None


Candidate = Classical | Policy


def _member_limits(limit: VoltageLimit, s: ScenarioSet) -> np.ndarray | None:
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
    """Per control sample n of each member: the state at the sample and the voltages
    held over its period."""

    q: np.ndarray  # (B, N_c, 3, r)
    q_dot: np.ndarray  # (B, N_c, 3, r)
    v_cmd: np.ndarray  # (B, N_c, 3, m) commanded
    v_act: np.ndarray  # (B, N_c, 3, m) applied (after saturation or the voltage limit)


@dataclasses.dataclass(frozen=True)
class _Record:
    def __call__(self, constants: ModelConstants, sample: Sample):
        return sample.state.q, sample.state.q_dot, sample.v_cmd, sample.v_act


def _pad(tree: Any, size: int, multiple: int) -> Any:
    extra = -size % multiple
    if not extra:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]), tree)


@functools.partial(jax.jit, static_argnames=("controller", "mesh"))
def _classical(controller, constants, drive, params, state, noise, mesh=None):
    batched = ("constants", "drive") if noise is None else ("constants", "drive", "noise")
    result = rollout_batch(
        constants, drive, controller, params, state, None, _Record(),
        batched=batched, noise=noise, mesh=mesh,
    )  # fmt: skip
    return result.recorded


def run_classical(
    suite: Suite, name: str, candidate: Classical, mesh: jax.sharding.Mesh | None = None
) -> Records:
    """Records of `candidate` on set `name`, batched on the JAX plant (sharded over the
    mesh's "batch" axis when given; the set is padded to a multiple of its size)."""
    s = suite.set(name)
    constants = s.constants
    limit = _member_limits(candidate.voltage_limit, s)
    if limit is not None:
        limit = jnp.asarray(limit, constants.v_saturation.dtype)
        constants = constants.replace(v_saturation=jnp.minimum(constants.v_saturation, limit))
    noise = None
    sigma = suite.config.sensor_noise
    if sigma > 0:
        keys = jax.random.split(jax.random.PRNGKey(suite.config.seed + 3), s.size)
        noise = SensorNoise(sigma=jnp.full((s.size,), sigma, constants.omega.dtype), key=keys)
    inputs = (constants, suite.drives[name], noise)
    if mesh is not None:
        inputs = _pad(inputs, s.size, mesh.devices.size)  # whole shards
    recorded = _classical(
        candidate.controller, inputs[0], inputs[1], candidate.params, candidate.state, inputs[2],
        mesh=mesh,
    )  # fmt: skip
    q, q_dot, v_cmd, v_act = (np.asarray(x)[: s.size] for x in recorded)
    return Records(q=q, q_dot=q_dot, v_cmd=v_cmd, v_act=v_act)


# Constructor arguments of the environment that the suite fixes (the policy's are overridden).
_SUITE_ENV_KEYS = (
    "scenario", "scenario_options", "scenario_pool", "scenario_seed", "randomize", "links",
    "dt", "r_sim", "saturation", "sensor_noise", "control_period",
)  # fmt: skip


def _env_params(suite: Suite, s: ScenarioSet, env_kwargs: Mapping[str, Any]):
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
        # A perturbed set needs the pool that integrates each plant's own forcing; the
        # drawn plants themselves replace the env's at reset (below).
        randomize=dict(suite.config.perturbation) if s.perturbed else None,
    )
    params, _ = config.build()
    return params


def run_policy(suite: Suite, name: str, candidate: Policy) -> Records:
    """Records of `candidate` on set `name`, stepped through the environment
    (`envs.functional`, one vmapped step for all members per control period)."""
    from envs import functional as F

    s = suite.set(name)
    params = _env_params(suite, s, candidate.env_kwargs)
    if params.n_steps != s.n_samples:
        raise AssertionError(f"env episode {params.n_steps} ≠ set's {s.n_samples} samples")
    base = jax.random.PRNGKey(suite.config.seed + 3)
    keys = jax.random.split(base, s.size)
    index = jnp.arange(s.size)
    obs, states = jax.vmap(F.reset, in_axes=(0, None, 0))(keys, params, index)
    states = states.replace(plant=jax.vmap(F.episode_plant)(s.constants))
    scale = float(params.action_scale)
    limit = _member_limits(candidate.voltage_limit, s)
    bound = 1.0 if limit is None else np.minimum(1.0, limit / scale)[:, None]  # (B, 1)
    if candidate.reset is not None:
        candidate.reset()
    q, q_dot, v_cmd, v_act = [], [], [], []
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
        obs, states, v = _policy_step(keys, states, applied, np.int32(n), params)
        v_act.append(v)
        obs = np.asarray(obs)
    shape = (s.size, s.n_samples, 3, -1)
    stack = lambda xs: np.moveaxis(np.asarray(jnp.stack(xs)), 0, 1)  # noqa: E731
    return Records(
        q=stack(q),
        q_dot=stack(q_dot),
        v_cmd=(np.moveaxis(np.stack(v_cmd), 0, 1) * scale).reshape(shape),
        v_act=stack(v_act).reshape(shape),
    )


@jax.jit
def _policy_step(keys, states, actions, n, params):
    """One env step of every member (params is a pytree argument: one compilation per
    environment configuration, shared by all policies)."""
    from envs import functional as F

    step_keys = jax.vmap(lambda k: jax.random.fold_in(k, n))(keys)
    obs, states, _, _, _, info = jax.vmap(F.step, in_axes=(0, 0, 0, None))(
        step_keys, states, actions, params
    )
    return obs, states, info["v_act"]


# ---------------------------------------------------------------------------------------
# metrics


@functools.partial(jax.jit, static_argnames=("weights",))
def _losses(weights, constants, q, q_dot, v_cmd, v_act, since_stop):
    """Σ_n sample_cost of each member: (B,), from records (B, N_c, ...)."""

    def member(c, q, q_dot, v_cmd, v_act, since_stop):
        def one(q, q_dot, v_cmd, v_act, since):
            state = PlantState(q=q, q_dot=q_dot)
            zero = jnp.zeros((), q.dtype)
            m = Measurement(t=zero, v_sensor=v_act, v_sensor_rate=v_act, q=q, q_dot=q_dot)
            return sample_cost(weights, c, Sample(state, m, v_cmd, v_act, None, since))

        return jnp.sum(jax.vmap(one)(q, q_dot, v_cmd, v_act, since_stop))

    return jax.vmap(member)(constants, q, q_dot, v_cmd, v_act, since_stop)


@jax.jit
def _deflection_and_estimate(constants, modal_filter, q):
    """Patch deflections (B, N, 3, m) and the metrics' modal estimate q̂ (B, N, 3, r_ctrl)."""

    def member(c, q):
        w = jax.vmap(lambda x: patch_deflection(c, x))(q)
        v = jax.vmap(lambda x: sensor_voltages(c, x))(q)
        return w, jnp.einsum("lkm,nlm->nlk", modal_filter, v)

    return jax.vmap(member)(constants, q)


def set_metrics(
    suite: Suite, name: str, records: Records, reference: Records | None = None
) -> list[dict[str, Any]]:
    """MODEL.md §7 metrics and "loss" of each member of set `name`; `reference` is the
    uncontrolled records of the same set (None: `records` are the uncontrolled run)."""
    s = suite.set(name)
    reference = records if reference is None else reference
    period = suite.params.control_period
    t = np.arange(s.n_samples) * period
    probe = np.asarray(suite.nominal.probe_shapes)
    omega = np.asarray(s.constants.omega)
    filt = jnp.asarray(suite.modal_filter)
    w_patch, q_hat = (np.asarray(x) for x in _deflection_and_estimate(s.constants, filt, records.q))
    _, q_hat_ref = (np.asarray(x) for x in _deflection_and_estimate(s.constants, filt, reference.q))
    since = jnp.asarray(t[None, :] - s.motion_end_s[:, None])
    losses = np.asarray(
        _losses(
            suite.config.weights, s.constants, jnp.asarray(records.q), jnp.asarray(records.q_dot),
            jnp.asarray(records.v_cmd), jnp.asarray(records.v_act), since,
        )
    )  # fmt: skip
    out = []
    for b in range(s.size):
        freqs = omega[b, :, :2] / (2 * math.pi)
        ref = reference_from_uncontrolled(
            t, reference.q[b], q_hat_ref[b], probe_shapes=probe,
            motion_end_s=float(s.motion_end_s[b]), frequencies_hz=freqs,
        )  # fmt: skip
        m = rollout_metrics(
            t, records.q[b], records.q_dot[b], records.v_act[b], w_patch[b], q_hat[b],
            omega=omega[b], probe_shapes=probe, motion_end_s=float(s.motion_end_s[b]),
            reference=ref,
        )  # fmt: skip
        m["loss"] = None if m["diverged"] else float(losses[b])
        out.append(m)
    return out


@dataclasses.dataclass
class Evaluation:
    """Per candidate and set: the per-member metrics, and the members' ids."""

    runs: dict[str, dict[str, list[dict[str, Any]]]]  # candidate → set → members
    member_ids: dict[str, list[str]]  # set → ids
    records: dict[str, dict[str, Records]]  # candidate → set → records (kept when asked)

    def summary(self, candidate: str, sets: Sequence[str] = NOMINAL_SETS) -> dict[str, Any]:
        """`flexjax.metrics.summarize` over the members of `sets` (mean and KEY.std)."""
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
            runs[name][s.name] = set_metrics(suite, s.name, rec, uncontrolled[s.name])
            if keep_records or name == "none":
                records[name][s.name] = rec
    return Evaluation(
        runs=runs, member_ids={s.name: s.member_ids() for s in suite.sets}, records=records
    )
