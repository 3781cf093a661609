"""The two ways to run a candidate, one record format: `Classical` (a `flexjax.control` law
batched on the plant by `flexjax.rollout_batch`, optionally sharded over a mesh) and
`Policy` (any `act(obs (B, n_obs) float32) -> actions (B, n_act)` stepped through
`envs.functional.step`, vmapped over the members). Both run `flexjax.loop.control_step`
and return `Records`; both draw member b's sensor noise from the same key
(`envs.functional.episode_key` of the member's reset key)."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.constants import ModelConstants
from flexjax.loop import Sample, SensorNoise
from flexjax.objective import voltage_rate
from flexjax.randomize import draw_axes
from flexjax.rollout import rollout_batch

from ..environments import functional as F
from .suite import MemberSet, Records, Suite

# Voltage limit of a candidate: none, one value (V), or per set name the members' (B,) values.
VoltageLimit = float | Mapping[str, np.ndarray] | None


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

    return jax.vmap(F.episode_key)(s.reset_keys)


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
    config = F.EnvConfig(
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

    def one(state, action):
        key = jax.random.fold_in(state.key, state.step + 1)
        obs, state, _, _, _, info = F.step(key, state, action, params)
        return obs, state, info

    return jax.vmap(one)(states, actions)
