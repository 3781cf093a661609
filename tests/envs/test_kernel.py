"""One kernel: the env is `flexjax.loop.control_step` plus an observation and a reward.

Every controller of `flexjax.presets` driven through `envs.functional.step` follows the
trajectory that `flexjax.rollout` gives (same plant, same noise), and an episode's return
is minus the rollout's loss of the same voltages.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from envs import functional as F
from flexjax.control import constant_voltage
from flexjax.loop import Measurement, SensorNoise
from flexjax.objective import ObjectiveWeights
from flexjax.plant import sensor_voltages
from flexjax.presets import CONTROLLERS, make_controller
from flexjax.rollout import record_cost, record_trace

SIGMA = 0.005  # V, MODEL.md §7's default sensor noise
# The paper circle cut to one revolution (0.201 s) and 0.1 s of rest: 301 env steps.
CIRCLE = fj.PaperCircle(n_rev=1, rest=0.1)


@pytest.fixture(scope="module")
def setup():
    """Env params (three links, 1 ms, 5 mV noise, action_scale = saturation: the action's
    clip binds only where the amplifier's does) and, independently, the flexjax plant and
    the drive of the same trajectory."""
    config = F.EnvConfig(scenario=CIRCLE, action_scale=150.0, sensor_noise=SIGMA)
    params, _ = config.build()
    plant = fj.PlantParams(control_period=1e-3)
    constants = fj.model_constants(plant)
    motion = fj.sample_motion(CIRCLE, plant.geometry, plant.dt, plant.substeps)
    drive = fj.rigid_drive(motion, constants)
    assert params.n_steps * plant.substeps == drive.dq.shape[0]
    return params, constants, drive


def _env_run(params, controller, controller_params, controller_state, reset_key):
    """The controller driven step by step through `F.step`: at each sample it reads the
    env's newest measured sensors plus the privileged fields, and its volts / action
    scale are the action. Returns per sample (N_c,): the plant state and measured
    sensors at the sample, the applied voltages; and the final plant state."""
    _, state = F.reset(reset_key, params)

    def body(carry, _):
        state, cstate = carry
        constants = F.episode_plant(state, params).constants
        measurement = Measurement(
            t=state.step.astype(state.sensors.dtype) * params.period,
            v_sensor=state.sensors[0],
            v_sensor_rate=sensor_voltages(constants, state.plant_state.q_dot),
            q=state.plant_state.q,
            q_dot=state.plant_state.q_dot,
        )
        volts, cstate = controller(controller_params, cstate, measurement)
        action = (volts / params.action_scale).reshape(-1)
        key = jax.random.fold_in(state.key, state.step + 1)
        _, new, _, terminated, _, info = F.step(key, state, action, params)
        out = (state.plant_state, state.sensors[0], volts, info["v_act"], terminated)
        return (new, cstate), out

    (last, _), out = jax.lax.scan(body, (state, controller_state), None, length=params.n_steps)
    return out, last.plant_state


def _close(got, want, what, rtol=1e-12):
    """got ≈ want to `rtol` of each channel's scale (its peak over the run)."""
    got, want = np.asarray(got), np.asarray(want)
    scale = np.max(np.abs(want), axis=0, keepdims=True)
    assert got.shape == want.shape and np.all(scale > 0), what
    error = float(np.max(np.abs(got - want) / scale))
    assert error <= rtol, f"{what}: error {error:.3g} of the scale"


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_through_the_env_follows_its_rollout(setup, name):
    params, constants, drive = setup
    c = make_controller(name, constants, drive, r_ctrl=2, velocity="estimated", cutoff_hz=400)
    reset_key = jax.random.PRNGKey(17)
    noise = SensorNoise(jnp.asarray(SIGMA), F.episode_key(reset_key))

    @jax.jit
    def both(cparams, cstate):
        library = fj.rollout(constants, drive, c.controller, cparams, cstate,
                             record=record_trace, noise=noise)  # fmt: skip
        return library, _env_run(params, c.controller, cparams, cstate, reset_key)

    library, ((state, v_sensor, volts, v_act, terminated), last) = both(c.params, c.state)
    trace = library.recorded
    # The action's clip to [−1, 1] is the amplifier's (else the two would differ by
    # design), and binds for no controller but DVF: at 1 ms its default gain (matched in
    # continuous time) destabilises mode 3 (503 Hz, above Nyquist), a saturated limit cycle.
    assert float(params.action_scale) == float(constants.v_saturation)
    if name != "dvf":
        assert float(jnp.max(jnp.abs(volts))) < params.action_scale
    assert not bool(jnp.any(terminated))
    _close(state.q, trace.q, f"{name}: q")
    _close(state.q_dot, trace.q_dot, f"{name}: q_dot")
    _close(v_sensor, trace.v_sensor, f"{name}: measured sensors (noise included)")
    _close(last.q, library.state.q, f"{name}: final q")
    _close(last.q_dot, library.state.q_dot, f"{name}: final q_dot")
    if name != "none":
        _close(v_act.reshape(trace.v_act.shape), trace.v_act, f"{name}: applied volts")
        assert float(jnp.max(jnp.abs(trace.v_act))) > 0.05  # the controller acts


def test_episode_return_is_minus_the_rollout_loss(setup):
    """For the same constant voltages and weights: the env's rewards, step by step and
    summed over the episode, are minus the rollout's period costs and loss."""
    _, constants, drive = setup
    weights = ObjectiveWeights(effort=0.3, settling=2.0, residual=1.5)
    params, _ = F.EnvConfig(scenario=CIRCLE, action_scale=40.0, reward_weights=weights).build()
    action = jnp.linspace(-1.0, 0.75, params.n_actions)
    volts = (action * 40.0).reshape(3, -1)

    @jax.jit
    def episode(key):
        _, state = F.reset(key, params)

        def body(state, _):
            key = jax.random.fold_in(state.key, state.step + 1)
            _, state, reward, terminated, truncated, _ = F.step(key, state, action, params)
            return state, (reward, terminated, truncated)

        return jax.lax.scan(body, state, None, length=params.n_steps)[1]

    rewards, terminated, truncated = episode(jax.random.PRNGKey(0))
    assert not bool(jnp.any(terminated)) and bool(truncated[-1])
    rollout = jax.jit(fj.rollout, static_argnames=("controller", "record", "weights"))
    costs = rollout(
        constants, drive, constant_voltage, volts, record=record_cost, weights=weights
    ).recorded  # (N_c,)
    np.testing.assert_allclose(rewards, -costs, rtol=1e-12, atol=0)
    np.testing.assert_allclose(jnp.sum(rewards), -jnp.sum(costs), rtol=1e-12, atol=0)
    assert float(jnp.sum(costs)) > 0
