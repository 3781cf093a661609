"""The functional API: pure, jittable, vmappable, differentiable, and the flexjax plant;
the compiled wrappers and the Gymnasium env are the same step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import flexjax as fj
from envs import functional as F
from envs.compiled import compiled
from flexjax.control import constant_voltage
from flexjax.drive import forcing_weights
from flexjax.plant import sensor_voltages, step_coefficients
from flexjax.randomize import DRAWN_LEAVES, draw
from flexjax.rollout import record_cost
from tests.envs.conftest import SHORT

# SHORT's move (conftest), built here from flexjax for the library side.
HOME = jnp.asarray(fj.geometry.HOME_POSE)
MOVE = fj.PointToPoint(
    start=HOME, end=HOME + jnp.asarray([0.015, 0.010, np.radians(2.0)]), move_time=0.02, rest=0.01
)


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


def _library(constants, volts, dt_grid=False):
    """flexjax.rollout of MOVE under constant `volts` on `constants` (T = dt when
    `dt_grid`, else the constants' own period)."""
    plant = fj.PlantParams() if dt_grid else fj.PlantParams(control_period=1e-3)
    motion = fj.sample_motion(MOVE, plant.geometry, plant.dt, constants.substeps)
    drive = fj.rigid_drive(motion, constants)
    rollout = jax.jit(fj.rollout, static_argnames=("controller", "record", "unroll"))
    trace = rollout(constants, drive, constant_voltage, volts)
    costs = rollout(constants, drive, constant_voltage, volts, record=record_cost).recorded
    return trace, costs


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
    """A constant action through the env = flexjax.rollout with constant voltages, the
    library run on the plant grid (T = dt, one plant step per sample)."""
    action = jnp.asarray(np.linspace(-1, 1, 9))
    obs, state = jax.jit(F.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(F.step)
    qs = []
    for _ in range(params.n_steps):
        obs, state, *_ = step(jax.random.PRNGKey(0), state, action, params)
        qs.append(np.asarray(state.plant_state.q))
    constants = fj.model_constants(fj.PlantParams())
    volts = (action * 20.0).reshape(3, 3)
    result, _ = _library(constants, volts, dt_grid=True)
    library = np.asarray(result.recorded.q)[10::10]  # samples 1 … N_c − 1
    np.testing.assert_allclose(np.stack(qs)[:-1], library, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(qs[-1], np.asarray(result.state.q), rtol=1e-10, atol=1e-18)


def test_observation_holds_the_sensor_history_phase_and_accelerations(params):
    """Each part of `observation_layout`, from the plant state and the trajectory: V_s / 10
    of samples n, n − 1, n − 2 (0 before t = 0), progress n / N_c and the moving flag,
    ρ̈ / 10 at sample n; and the bounds of `observation_bounds`."""
    layout = F.observation_layout(params)
    assert [s.stop - s.start for s in layout.values()] == [27, 2, 3]
    low, high = F.observation_bounds(params)
    np.testing.assert_array_equal(low[layout["phase"]], 0.0)
    np.testing.assert_array_equal(high[layout["phase"]], 1.0)
    np.testing.assert_array_equal(high[layout["sensors"]], F.OBS_BOUND)
    np.testing.assert_array_equal(low[layout["accel"]], -F.OBS_BOUND)
    plant = fj.PlantParams(control_period=1e-3)
    samples = fj.sample_motion(MOVE, plant.geometry, plant.dt, plant.substeps).samples
    stop = MOVE.motion_time
    obs, state = jax.jit(F.reset)(jax.random.PRNGKey(0), params)
    step = jax.jit(F.step)
    history = [np.zeros((3, 3))] * 2
    action = jnp.full(9, 0.5)
    for n in range(params.n_steps + 1):
        history.insert(0, np.asarray(sensor_voltages(params.constants, state.plant_state.q)))
        sensors = np.stack(history[:3]).reshape(-1) / F.SENSOR_SCALE_V
        np.testing.assert_allclose(obs[layout["sensors"]], sensors, rtol=1e-6, atol=1e-12)
        moving = float(n * 1e-3 < stop - 1e-12)
        np.testing.assert_allclose(obs[layout["phase"]], [n / params.n_steps, moving], rtol=1e-7)
        accel = np.asarray(samples.rho_dd[n]) / F.ACCEL_SCALE
        np.testing.assert_allclose(obs[layout["accel"]], accel, rtol=1e-6, atol=1e-9)
        assert np.all((low <= obs) & (obs <= high))
        if n < params.n_steps:
            obs, state, *_ = step(jax.random.PRNGKey(0), state, action, params)
    assert obs[layout["phase"]].tolist() == [1.0, 0.0]


@pytest.mark.parametrize("randomize", [None, {"actuator_gain": 0.1, "frequency": 0.05}])
def test_the_vector_program_is_the_functional_step_env_by_env(randomize):
    """`envs.compiled` for N environments (the vector env's step) gives, env by env, what
    `F.reset` / `F.step` give with the key fold_in(state.key, n + 1): obs, reward, state,
    and the held voltages clip(action, ±1) × action_scale with the non-finite flag, for
    one shared plant and for per-environment randomised plants."""
    params, _ = F.EnvConfig(**SHORT, sensor_noise=0.005, randomize=randomize).build()
    n = 5
    prog = compiled(params, n)
    lay = prog.layout
    pool = params.pool
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    floats, ints, host = prog.reset(pool, keys, np.full(n, -1, np.int32))
    reset, step = jax.jit(F.reset), jax.jit(F.step)
    for i in range(n):
        obs, _ = reset(keys[i], params)
        np.testing.assert_array_equal(np.asarray(host)[i, lay.obs], obs)
    if randomize is not None:  # per-environment actuators and frequencies
        plants = prog.unpack(floats, ints).plant
        assert np.ptp(np.asarray(plants.actuator_gain), axis=0).min() > 0
        assert np.ptp(np.asarray(plants.omega), axis=0).min() > 0
    rng = np.random.default_rng(0)
    for k in range(4):
        actions = rng.uniform(-3, 3, (n, params.n_actions)).astype(np.float32)  # some clip
        if k == 3:
            actions[2, 1] = np.nan
        states = prog.unpack(floats, ints)
        floats, ints, host = prog.step(pool, floats, ints, actions)
        host = np.asarray(host)
        volts = np.clip(actions.astype(np.float64), -1, 1) * 20.0
        np.testing.assert_allclose(host[:, lay.v_act], volts, rtol=1e-15)
        flags = host[:, lay.scalar("action_nonfinite")]
        np.testing.assert_array_equal(flags, np.isnan(actions).any(axis=1))
        new = prog.unpack(floats, ints)
        for i in range(n):
            state = jax.tree.map(lambda x, i=i: x[i], states)
            key = jax.random.fold_in(state.key, state.step + 1)
            obs, want, reward, terminated, truncated, info = step(key, state, actions[i], params)
            got = jax.tree.map(lambda x, i=i: x[i], new)
            np.testing.assert_allclose(host[i, lay.obs], obs, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(host[i, lay.reward], reward, rtol=1e-12)
            np.testing.assert_allclose(host[i, lay.v_act], info["v_act"], rtol=1e-15)
            np.testing.assert_allclose(
                got.plant_state.q, want.plant_state.q, rtol=1e-12, atol=1e-20
            )
            np.testing.assert_allclose(got.sensors, want.sensors, rtol=1e-12, atol=1e-18)
            assert int(got.step) == k + 1 and int(got.scenario) == int(want.scenario)
            np.testing.assert_array_equal(got.key, want.key)
    assert bool(host[2, lay.terminated]) and not host[[0, 1, 3, 4], lay.terminated].any()


SPREAD = {"frequency": 0.1, "damping": 0.3, "sensor_gain": 0.2, "actuator_gain": 0.15}


def test_randomised_plant_is_the_spread_draw_of_the_reset_key():
    """A reset's plant is `flexjax.randomize.draw` of its plant key (the second of
    split(key, 3)) with the env's spread: every factor within its bound, drawn per link
    and mode (ω, ζ) and per patch (the gains), independently."""
    params, _ = F.EnvConfig(**SHORT, randomize=SPREAD).build()
    assert params.randomized and params.pool.drive is None and params.pool.nodes is not None
    assert params.spread == fj.PlantSpread(**SPREAD)
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    _, states = jax.jit(jax.vmap(F.reset, in_axes=(0, None)))(keys, params)

    @jax.jit
    @jax.vmap
    def library(key):
        constants = draw(jax.random.split(key, 3)[1], params.constants, params.spread)
        return constants, step_coefficients(constants), forcing_weights(constants)

    drawn, step_q, weights = library(keys)
    widths = dict(zip(DRAWN_LEAVES, params.spread.widths(), strict=True))
    for leaf in DRAWN_LEAVES:
        got = np.asarray(getattr(states.plant, leaf))
        np.testing.assert_allclose(got, np.asarray(getattr(drawn, leaf)), rtol=1e-15, err_msg=leaf)
        nominal = np.asarray(getattr(params.constants, leaf))
        assert got.shape == (64, *nominal.shape) and nominal.shape[0] == 3, leaf
        factor = got / nominal - 1  # (64, 3, r) or (64, 3, m)
        assert np.all(np.abs(factor) <= widths[leaf] * (1 + 1e-12)), leaf
        # Each entry spans its range (64 uniform draws) ...
        assert np.all(np.ptp(factor, axis=0) > widths[leaf]), leaf
        # ... on its own: no two entries (links, modes, patches) share their factors.
        flat = factor.reshape(64, -1)
        corr = np.corrcoef(flat.T) - np.eye(flat.shape[1])
        assert np.max(np.abs(corr)) < 0.6, leaf
    np.testing.assert_allclose(states.plant.coefficients.a11, step_q.a11, rtol=1e-14)
    np.testing.assert_allclose(states.plant.weights.q, weights.q, rtol=1e-13)


def test_randomised_episode_is_a_rollout_on_the_drawn_plant():
    """The env's dynamics, sensors and rewards on its drawn plant are flexjax.rollout's on
    `draw`'s plant with the drive integrated for it (`rigid_drive`): the per-episode
    forcing from the pool's node ingredients is the library's."""
    params, _ = F.EnvConfig(**SHORT, randomize=SPREAD).build()
    key = jax.random.PRNGKey(5)
    obs, state = jax.jit(F.reset)(key, params)
    drawn = draw(jax.random.split(key, 3)[1], fj.model_constants(F.EnvConfig().plant_params()),
                 params.spread)  # fmt: skip
    action = jnp.asarray(np.linspace(-1, 1, 9))
    step = jax.jit(F.step)
    qs, sensors, rewards = [state.plant_state.q], [state.sensors[0]], []
    for _ in range(params.n_steps):
        obs, state, reward, *_ = step(jax.random.PRNGKey(0), state, action, params)
        qs.append(state.plant_state.q)
        sensors.append(state.sensors[0])
        rewards.append(reward)
    trace, costs = _library(drawn, (action * 20.0).reshape(3, 3))
    q = np.asarray(trace.recorded.q)
    scale = np.abs(q).max()
    np.testing.assert_allclose(np.stack(qs[:-1]), q, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(qs[-1], trace.state.q, rtol=0, atol=1e-12 * scale)
    v = np.asarray(trace.recorded.v_sensor)
    np.testing.assert_allclose(np.stack(sensors[:-1]), v, rtol=0, atol=1e-12 * np.abs(v).max())
    np.testing.assert_allclose(rewards, -np.asarray(costs), rtol=1e-12)
    nominal, _ = _library(fj.model_constants(F.EnvConfig().plant_params()), jnp.zeros((3, 3)))
    assert not np.allclose(q, nominal.recorded.q, rtol=1e-3)  # the draw matters


def test_gymnasium_env_is_the_functional_chain():
    """`FlexPPMEnv` (jitted flat wrappers) is `F.reset` / `F.step`: reset(seed=s) splits
    PRNGKey(s) into (chain, episode key), a reset without seed splits the chain again,
    and step n draws its noise from fold_in(state.key, n + 1). Randomised plant and
    sensor noise, so that every key matters."""
    env = envs.make(
        "flexjax/FlexPPM-v1", **SHORT, sensor_noise=0.005, randomize={"frequency": 0.05}
    )
    base = env.unwrapped
    params = base.params
    reset, step = jax.jit(F.reset), jax.jit(F.step)
    chain = jax.random.PRNGKey(4)
    rng = np.random.default_rng(1)
    for seed in (4, None):
        chain, episode = jax.random.split(chain)
        obs, info = env.reset(seed=seed)
        want_obs, state = reset(episode, params)
        np.testing.assert_array_equal(obs, want_obs)
        assert info["scenario"] == int(state.scenario)
        for _ in range(12):
            action = rng.uniform(-1.5, 1.5, params.n_actions).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            key = jax.random.fold_in(state.key, state.step + 1)
            want_obs, state, want_reward, *_, want = step(key, state, action, params)
            np.testing.assert_allclose(obs, want_obs, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(reward, want_reward, rtol=1e-12)
            for name in ("cost", "vib_energy", "w_patch_max", "w_probe", "v_act"):
                np.testing.assert_allclose(info[name], want[name], rtol=1e-12, atol=1e-18)
            got = base.state()
            np.testing.assert_allclose(
                got.plant_state.q, state.plant_state.q, rtol=1e-12, atol=1e-18
            )
            # Sensor voltages are sums of O(10 V) mode terms: round-off is ~1e−15 of that.
            scale = float(np.max(np.abs(state.sensors)))
            np.testing.assert_allclose(got.sensors, state.sensors, rtol=1e-12, atol=1e-14 * scale)
            np.testing.assert_allclose(got.plant.omega, state.plant.omega, rtol=1e-15)
    env.close()
