"""Classical controllers as policies of the FlexPPM environments.

A policy is a pytree with `init() -> state` and `apply(state, obs, env_state=None) ->
(action, state)`, pure JAX (jit/vmap them). Policies that read nothing but the
observation (the default: sensor voltages, "estimated" modal velocity, MODEL.md §7) have
`privileged = False`; those that read the true plant state (`env_state`, an
`envs.functional.EnvState`: "ideal" velocity from the exact sensor rate) are marked
`privileged = True`. One harness can then score every controller in the same
environment: `Agent(policy)` runs one on a Gymnasium env, `rollout(params, policy, key)`
runs a whole episode of the functional env in one jitted scan.

Builders: `no_control(env)`, `emc(env)`, `imsc(env)`, `from_gains(env, gains)` (tuned
EMC, or any `flexjax.control.ModalGains` at the env's control period), and
`make_policy(name, env)`.

Defaults at the env's control period T (1 ms): modes whose frequency lies below the
Nyquist frequency 1/(2T) are controlled (modes 1–2 at 1 ms, up to three), and the
"estimated" velocity filter's cutoff is min(2 kHz, 0.4/T) (400 Hz at 1 ms: it must lie
below Nyquist, MODEL.md §6): `flexjax.control.modal.controlled_modes` and
`velocity_cutoff_hz`, the rules the harness uses too.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants, model_constants
from flexjax.control.emc import imsc_gains
from flexjax.control.modal import (
    ModalGains,
    controlled_modes,
    modal_feedback,
    velocity_cutoff_hz,
)
from flexjax.drive import rigid_drive, sample_motion
from flexjax.loop import Measurement, measure
from flexjax.presets import (
    SIMULATION_WEIGHTING,
    paper_experiment_emc,
    paper_simulation_emc,
)

from . import functional as F

__all__ = [
    "POLICIES",
    "Agent",
    "ModalPolicy",
    "ZeroPolicy",
    "default_cutoff_hz",
    "default_r_ctrl",
    "emc",
    "from_gains",
    "imsc",
    "make_policy",
    "no_control",
    "rollout",
]

POLICIES = ("none", "emc", "imsc", "tuned-emc")


def _base(env: Any) -> Any:
    return getattr(env, "unwrapped", env)


def default_r_ctrl(env: Any) -> int:
    """Controlled modes at the env's control period (`flexjax.control.modal.controlled_modes`:
    those below the Nyquist frequency, at most 3 and at most the patch count, at least 1)."""
    base = _base(env)
    return controlled_modes(base.params.constants, base.params.period)


def default_cutoff_hz(env: Any) -> float:
    """Velocity-filter cutoff at the env's control period
    (`flexjax.control.modal.velocity_cutoff_hz`: min(2 kHz, 0.4 / T))."""
    return velocity_cutoff_hz(_base(env).params.period)


@pytree_dataclass
class ZeroPolicy:
    """No control: zero volts."""

    n_actions: int = static_field()
    privileged: bool = static_field(default=False)
    name: str = static_field(default="none")

    def init(self) -> None:
        return None

    def apply(self, state: None, obs: Array, env_state: Any = None) -> tuple[Array, None]:
        return jnp.zeros(self.n_actions, jnp.float32), state


@pytree_dataclass
class ModalPolicy:
    """`flexjax.control.modal_feedback` with `gains` (three links) acting on the env's
    links: sensor voltages in (from the observation, or the true state when privileged),
    voltages / action scale out (clipped to [−1, 1])."""

    gains: ModalGains
    constants: ModelConstants  # (3 links) the nominal plant, for privileged measurements
    links: tuple[int, ...] = static_field()
    n_patches: int = static_field()
    action_scale: float = static_field()
    privileged: bool = static_field(default=False)
    name: str = static_field(default="emc")

    def init(self) -> Any:
        return self.gains.init_state()

    def _embed(self, x: Array, fill_shape: tuple[int, ...]) -> Array:
        full = jnp.zeros(fill_shape, self.gains.g_q.dtype)
        return full.at[np.asarray(self.links)].set(x.astype(full.dtype))

    def apply(self, state: Any, obs: Array, env_state: F.EnvState | None = None) -> tuple:
        """(action (L·m,), state) for one observation (n_obs,)."""
        n_links, m = len(self.links), self.n_patches
        r = self.constants.r_sim
        dtype = self.gains.g_q.dtype
        if self.privileged:
            if env_state is None:
                raise ValueError(f"policy {self.name!r} is privileged: pass env_state")
            links = self._link_constants()
            if env_state.plant is not None:
                links = env_state.plant.plant(links).constants
            exact = measure(links, env_state.plant_state, jnp.zeros((), dtype))
            measurement = Measurement(
                t=exact.t,
                v_sensor=self._embed(exact.v_sensor, (3, m)),
                v_sensor_rate=self._embed(exact.v_sensor_rate, (3, m)),
                q=self._embed(exact.q, (3, r)),
                q_dot=self._embed(exact.q_dot, (3, r)),
            )
        else:
            v = jnp.asarray(obs)[: n_links * m].astype(dtype) * F.SENSOR_SCALE_V
            zeros = jnp.zeros((3, r), dtype)
            measurement = Measurement(
                t=jnp.zeros((), dtype),
                v_sensor=self._embed(v.reshape(n_links, m), (3, m)),
                v_sensor_rate=jnp.zeros((3, m), dtype),
                q=zeros,
                q_dot=zeros,
            )
        volts, state = modal_feedback(self.gains, state, measurement)
        action = volts[np.asarray(self.links)].reshape(-1) / self.action_scale
        return jnp.clip(action, -1.0, 1.0).astype(jnp.float32), state

    def _link_constants(self) -> ModelConstants:
        return F.select_links(self.constants, self.links)


def _plant(env: Any) -> tuple[Any, ModelConstants]:
    base = _base(env)
    constants = model_constants(base.plant_params, dtype=base.params.constants.omega.dtype)
    return base, constants


def _wrap(
    env: Any, gains: ModalGains, constants: ModelConstants, name: str, privileged: bool
) -> ModalPolicy:
    base = _base(env)
    return ModalPolicy(
        gains=gains,
        constants=constants,
        links=tuple(base.links),
        n_patches=base.params.n_patches,
        action_scale=float(base.config.action_scale),
        privileged=privileged,
        name=name,
    )


def no_control(env: Any) -> ZeroPolicy:
    """Zero volts on every actuator."""
    return ZeroPolicy(n_actions=_base(env).params.n_actions)


def emc(
    env: Any,
    velocity: Literal["estimated", "ideal"] = "estimated",
    cutoff_hz: float | None = None,
    r_ctrl: int | None = None,
    weighting: float = SIMULATION_WEIGHTING,
    preset: Literal["paper-simulation", "paper-experiment"] | None = None,
) -> ModalPolicy:
    """EMC (MODEL.md §6) at the env's control period. `preset` defaults to
    "paper-experiment" (link 1, the reported gains, r_ctrl = 2) for a link-1 env and
    "paper-simulation" (LQR mode-1 gains for `weighting`, ratios from an uncontrolled run
    of the env's first scenario) otherwise. velocity="ideal" is privileged."""
    base, constants = _plant(env)
    cutoff = default_cutoff_hz(env) if cutoff_hz is None else cutoff_hz
    if preset is None:
        preset = "paper-experiment" if tuple(base.links) == (0,) else "paper-simulation"
    if preset == "paper-experiment":
        gains = paper_experiment_emc(constants, velocity=velocity, cutoff_hz=cutoff)
    elif preset == "paper-simulation":
        plant = base.plant_params
        motion = sample_motion(base.trajectories[0], plant.geometry, plant.dt, plant.substeps)
        drive = rigid_drive(motion, constants)
        n_modes = default_r_ctrl(env) if r_ctrl is None else r_ctrl
        gains, _ = paper_simulation_emc(constants, drive, n_modes, weighting, velocity, cutoff)
    else:
        raise ValueError(f"unknown EMC preset {preset!r}")
    return _wrap(env, gains, constants, "emc", privileged=velocity == "ideal")


def imsc(
    env: Any,
    velocity: Literal["estimated", "ideal"] = "estimated",
    cutoff_hz: float | None = None,
    r_ctrl: int | None = None,
    weighting: float = SIMULATION_WEIGHTING,
) -> ModalPolicy:
    """IMSC: LQR gains on every controlled mode (MODEL.md §6). velocity="ideal" is
    privileged."""
    _, constants = _plant(env)
    cutoff = default_cutoff_hz(env) if cutoff_hz is None else cutoff_hz
    n_modes = default_r_ctrl(env) if r_ctrl is None else r_ctrl
    gains = imsc_gains(constants, n_modes, weighting, velocity, cutoff)
    return _wrap(env, gains, constants, "imsc", privileged=velocity == "ideal")


def from_gains(env: Any, gains: ModalGains, name: str = "tuned-emc") -> ModalPolicy:
    """A policy from any ModalGains (three links), e.g. gradient-tuned EMC. Its control
    period must be the env's (the estimated velocity and the gains assume it)."""
    base, constants = _plant(env)
    if not math.isclose(gains.period, base.params.period, rel_tol=1e-9):
        raise ValueError(
            f"gains were built for a control period of {gains.period!r} s, the env steps "
            f"every {base.params.period!r} s; build them from model_constants of "
            "env.unwrapped.plant_params"
        )
    if gains.filter.shape[0] != 3 or gains.filter.shape[-1] != base.params.n_patches:
        raise ValueError(f"gains need (3, r_ctrl, m) filters, got {gains.filter.shape}")
    return _wrap(env, gains, constants, name, privileged=gains.velocity == "ideal")


def make_policy(name: str, env: Any, **kwargs: Any) -> ZeroPolicy | ModalPolicy:
    """The policy `name` (one of POLICIES; "tuned-emc" needs `gains=`)."""
    if name == "none":
        return no_control(env)
    if name == "emc":
        return emc(env, **kwargs)
    if name == "imsc":
        return imsc(env, **kwargs)
    if name == "tuned-emc":
        if "gains" not in kwargs:
            raise ValueError("make_policy('tuned-emc', env, gains=...) needs the tuned ModalGains")
        return from_gains(env, **kwargs)
    raise ValueError(f"unknown policy {name!r}; choose one of {POLICIES}")


class Agent:
    """Runs a policy on a Gymnasium FlexPPM env: `reset()` at each episode start, then
    `action = agent(obs, env)` (env is needed by privileged policies only)."""

    def __init__(self, policy: ZeroPolicy | ModalPolicy):
        self.policy = policy
        self._apply = jax.jit(lambda state, obs, env_state: policy.apply(state, obs, env_state))
        self.reset()

    def reset(self) -> None:
        self.state = self.policy.init()

    def __call__(self, obs: np.ndarray, env: Any = None) -> np.ndarray:
        env_state = None
        if self.policy.privileged:
            if env is None:
                raise ValueError(f"policy {self.policy.name!r} is privileged: pass the env")
            env_state = _base(env).state()
        action, self.state = self._apply(self.state, jnp.asarray(obs), env_state)
        return np.asarray(action)


def rollout(
    params: F.EnvParams, policy: ZeroPolicy | ModalPolicy, key: Array, scenario: int = -1
) -> dict[str, Array]:
    """One whole episode of the functional env under `policy` (jit/vmap it): per step
    (N_c,) reward, terminated, truncated and the info of `envs.functional.step`, plus
    "obs" (N_c + 1, n_obs). After a termination the state is held (its steps read as
    terminated with zero reward)."""
    obs, state = F.reset(key, params, scenario)

    def body(carry, n):
        obs, state, pstate, done = carry
        env_state = state if policy.privileged else None
        action, pstate = policy.apply(pstate, obs, env_state)
        step_key = jax.random.fold_in(state.key, state.step + 1)
        new_obs, new_state, reward, terminated, truncated, info = F.step(
            step_key, state, action, params
        )
        keep = lambda new, old: jnp.where(done, old, new)  # noqa: E731
        new_state = jax.tree.map(keep, new_state, state)
        new_obs = keep(new_obs, obs)
        out = dict(info, reward=jnp.where(done, 0.0, reward), terminated=terminated | done)
        out["truncated"] = truncated & ~done
        out["obs"] = new_obs
        return (new_obs, new_state, pstate, done | terminated), out

    carry = (obs, state, policy.init(), jnp.zeros((), bool))
    _, out = jax.lax.scan(body, carry, jnp.arange(params.n_steps))
    out["obs"] = jnp.concatenate([obs[None], out["obs"]])
    return out
