"""The functional API: pure, jittable, vmappable, differentiable, and the flexjax plant."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from envs import functional as F
from flexjax.control import constant_voltage
from tests.envs.conftest import SHORT


@pytest.fixture(scope="module")
def params():
    return F.EnvConfig(**SHORT).build()[0]


def _episode_return(params, actions, key):
    obs, state = F.reset(key, params)

    def body(state, action):
        obs, state, reward, *_ = F.step(jax.random.PRNGKey(0), state, action, params)
        return state, reward

    _, rewards = jax.lax.scan(body, state, actions)
    return jnp.sum(rewards)


def test_reset_and_step_jit_and_vmap(params):
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    obs, states = jax.jit(jax.vmap(F.reset, in_axes=(0, None)))(keys, params)
    assert obs.shape == (4, params.n_obs) and obs.dtype == jnp.float32
    actions = jnp.zeros((4, params.n_actions))
    step = jax.jit(jax.vmap(F.step, in_axes=(0, 0, 0, None)))
    obs2, states2, reward, terminated, truncated, info = step(keys, states, actions, params)
    assert reward.shape == (4,) and info["w_probe"].shape == (4, 3)
    np.testing.assert_array_equal(states2.step, 1)
    one = jax.jit(F.step)(keys[0], jax.tree.map(lambda x: x[0], states), actions[0], params)
    np.testing.assert_allclose(one[2], reward[0], rtol=1e-13)


def test_gradient_of_the_return_matches_finite_differences(params):
    n = 12
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(-0.5, 0.5, (n, params.n_actions)))
    key = jax.random.PRNGKey(3)
    value, grad = jax.jit(jax.value_and_grad(_episode_return, argnums=1))(params, actions, key)
    assert np.isfinite(float(value))
    direction = jnp.asarray(rng.normal(size=actions.shape))
    h = 1e-4
    f = jax.jit(_episode_return)
    fd = (f(params, actions + h * direction, key) - f(params, actions - h * direction, key)) / (
        2 * h
    )
    np.testing.assert_allclose(float(jnp.vdot(grad, direction)), float(fd), rtol=1e-6)


def test_plant_matches_a_flexjax_rollout_at_the_same_voltages(params):
    """A constant action through the env = flexjax.rollout with constant voltages."""
    action = jnp.asarray(np.linspace(-1, 1, 9))
    obs, state = jax.jit(F.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(F.step)
    qs = []
    for _ in range(params.n_steps):
        obs, state, *_ = step(jax.random.PRNGKey(0), state, action, params)
        qs.append(np.asarray(state.plant_state.q))
    plant = fj.PlantParams()
    constants = fj.model_constants(plant)
    trajectory = fj.PointToPoint(
        start=jnp.asarray(fj.geometry.HOME_POSE),
        end=jnp.asarray(fj.geometry.HOME_POSE) + jnp.asarray([0.015, 0.010, np.radians(2.0)]),
        move_time=0.02,
        rest=0.01,
    )
    scenario = fj.sample_motion(trajectory, plant.geometry, plant.dt, 1)
    drive = fj.rigid_drive(scenario, constants)
    volts = (action * 20.0).reshape(3, 3)
    rollout = jax.jit(fj.rollout, static_argnames=("controller", "record", "unroll"))
    result = rollout(constants, drive, constant_voltage, volts)
    library = np.asarray(result.recorded.q)[10::10]  # samples 1 … N_c − 1
    np.testing.assert_allclose(np.stack(qs)[:-1], library, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(qs[-1], np.asarray(result.state.q), rtol=1e-10, atol=1e-18)


def test_step_batch_equals_vmapped_step(params):
    n = 5
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    obs, states = jax.jit(jax.vmap(F.reset, in_axes=(0, None)))(keys, params)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (n, params.n_actions), minval=-1.0)
    ref = jax.jit(jax.vmap(F.step, in_axes=(0, 0, 0, None)))(keys, states, actions, params)
    last = jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), states)
    rows = jax.vmap(lambda s: F._row(params, s.scenario, s.step))(states).T
    out = jax.jit(F.step_batch)(keys.T, last, actions.T, params, rows)
    np.testing.assert_allclose(jnp.moveaxis(out[0], -1, 0), ref[0], rtol=1e-6)
    np.testing.assert_allclose(out[2], ref[2], rtol=1e-12)
    np.testing.assert_allclose(
        jnp.moveaxis(out[1].plant_state.q, -1, 0), ref[1].plant_state.q, rtol=1e-12, atol=1e-20
    )


def test_randomised_plants_differ_and_stay_near_nominal():
    params, _ = F.EnvConfig(**SHORT, randomize={"frequency": 0.1, "damping": 0.3}).build()
    assert params.randomized and not params.pool.drive_ready
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    _, states = jax.jit(jax.vmap(F.reset, in_axes=(0, None)))(keys, params)
    ratio = np.asarray(states.plant.omega / params.constants.omega)
    assert np.all((ratio > 0.9) & (ratio < 1.1)) and np.ptp(ratio[:, 0, 0]) > 0.01
    nominal, _ = F.EnvConfig(**SHORT).build()
    flat = params.replace(spread=jnp.zeros(4))
    reset, step = jax.jit(F.reset), jax.jit(F.step)
    _, a = reset(jax.random.PRNGKey(0), nominal)
    _, b = reset(jax.random.PRNGKey(0), flat)
    action = jnp.full(9, 0.3)
    ra = step(jax.random.PRNGKey(0), a, action, nominal)
    rb = step(jax.random.PRNGKey(0), b, action, flat)
    # On-the-fly forcing (randomised path) = precomputed rigid_drive (nominal path).
    np.testing.assert_allclose(rb[1].plant_state.q, ra[1].plant_state.q, rtol=1e-12, atol=1e-20)


@pytest.mark.parametrize("randomize", [None, {"actuator_gain": 0.1, "frequency": 0.05}])
def test_batch_last_voltages_equal_the_vmapped_single_env_voltages(randomize):
    """`_voltages_batched` (the vector step's held voltages, elementwise over N) gives
    what `_voltages` gives environment by environment, saturation and non-finite flags
    included, for one shared plant and for per-environment randomised actuators."""
    params, _ = F.EnvConfig(**SHORT, randomize=randomize).build()
    n = 6
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    _, states = jax.vmap(F.reset, in_axes=(0, None))(keys, params)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-3, 3, (n, params.n_actions)).astype(np.float32)  # some clip
    actions[2, 1] = np.nan
    ref = jax.vmap(F._voltages, in_axes=(0, 0, None))(states, jnp.asarray(actions), params)
    n_links, m = params.constants.sensor_matrix.shape[:2]
    batch_last = jnp.asarray(actions.T.reshape(n_links, m, n))
    plant = jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), states.plant)
    if randomize is None:
        plant = jax.tree.map(lambda x: x[..., 0], plant)  # one plant for all
    else:
        assert np.ptp(np.asarray(plant.actuator_constant)) > 0  # per-environment λ_a
    out = F._voltages_batched(plant, batch_last, params)
    np.testing.assert_array_equal(np.moveaxis(np.asarray(out[3]), -1, 0), np.asarray(ref[3]))
    assert bool(ref[3][2]) and int(np.sum(np.asarray(ref[3]))) == 1
    for got, want in zip(out[:3], ref[:3], strict=True):
        got = np.moveaxis(np.asarray(got), -1, 0)
        np.testing.assert_allclose(got, np.asarray(want), rtol=1e-13, atol=1e-300)
