"""The `preview` option: the commanded slider accelerations ρ̈ of the next P samples in
the observation (MODEL.md §6 "Feedforward and preview"), and preview = 0 leaving `-v1`'s
observation as it was."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import flexjax as fj
from envs import functional as F
from envs.vector import FlexPPMVectorEnv
from flexjax.drive import commanded, preview
from tests.envs.conftest import SHORT

# SHORT's move (conftest), built here from flexjax for the expected values.
HOME = jnp.asarray(fj.geometry.HOME_POSE)
MOVE = fj.PointToPoint(
    start=HOME, end=HOME + jnp.asarray([0.015, 0.010, np.radians(2.0)]), move_time=0.02, rest=0.01
)
P = 10  # SHORT has N_c = 30 samples after 0: n + 10 passes the end from n = 21 on
V1_LAYOUT = {"sensors": slice(0, 27), "phase": slice(27, 29), "accel": slice(29, 32)}

reset = jax.jit(F.reset)
step = jax.jit(F.step)


@pytest.fixture(scope="module")
def plain():
    return F.EnvConfig(**SHORT).build()[0]


@pytest.fixture(scope="module")
def ahead():
    return F.EnvConfig(**SHORT, preview=P).build()[0]


@pytest.fixture(scope="module")
def plan():
    """SHORT's commanded accelerations at the control samples, from flexjax directly."""
    plant = fj.PlantParams(control_period=1e-3)
    return commanded(fj.sample_motion(MOVE, plant.geometry, plant.dt, plant.substeps))


def _scaled(rho_dd) -> np.ndarray:
    return np.clip(np.asarray(rho_dd) / F.ACCEL_SCALE, -F.OBS_BOUND, F.OBS_BOUND)


@pytest.mark.parametrize("p", [0, 1, 10])
def test_observation_shape_and_layout(p, plain):
    params = F.EnvConfig(**SHORT, preview=p).build()[0]
    assert params.preview == p
    assert plain.replace(preview=p).n_obs == params.n_obs
    assert params.n_obs == 27 + 5 + 3 * p
    layout = F.observation_layout(params)
    if p == 0:
        assert layout == V1_LAYOUT
    else:
        assert list(layout) == [*V1_LAYOUT, "preview"]
        assert {k: layout[k] for k in V1_LAYOUT} == V1_LAYOUT
        assert layout["preview"] == slice(32, 32 + 3 * p) and layout["preview"].stop == params.n_obs
    low, high = F.observation_bounds(params)
    assert low.shape == high.shape == (params.n_obs,)
    if p:
        np.testing.assert_array_equal(low[layout["preview"]], -F.OBS_BOUND)
        np.testing.assert_array_equal(high[layout["preview"]], F.OBS_BOUND)
    obs, _ = reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (params.n_obs,) and obs.dtype == jnp.float32


def test_preview_zero_is_v1_bitwise(plain, ahead):
    """preview = 0 (the default): the v1 observation, rebuilt here from the state's sensor
    history and the pool's arrays, bit for bit; a preview only appends entries."""
    assert F.EnvConfig().preview == 0 and plain.preview == 0
    for env_id in envs.ENV_IDS:
        assert "preview" not in gymnasium.spec(env_id).kwargs
    link1 = F.EnvConfig(**SHORT, links=(0,)).build()[0]
    assert F.observation_layout(link1) == {
        "sensors": slice(0, 9), "phase": slice(9, 11), "accel": slice(11, 14)
    }  # fmt: skip
    low, high = F.observation_bounds(plain)
    want_low = np.full(32, -100.0, np.float32)
    want_low[27:29] = 0.0
    want_high = np.full(32, 100.0, np.float32)
    want_high[27:29] = 1.0
    np.testing.assert_array_equal(low, want_low)
    np.testing.assert_array_equal(high, want_high)

    pool = plain.pool
    rho_dd, since_stop = np.asarray(pool.rho_dd), np.asarray(pool.since_stop)
    n_c = plain.n_steps

    def expected(state, n):
        sensors = np.clip(np.asarray(state.sensors).reshape(-1) / 10.0, -100.0, 100.0)
        s = int(state.scenario)
        phase = [min(n / n_c, 1.0), float(since_stop[s, min(n, n_c)] < 0)]
        accel = np.clip(rho_dd[s, min(n, n_c)] / 10.0, -100.0, 100.0)
        return np.concatenate([sensors, phase, accel]).astype(np.float32)

    key = jax.random.PRNGKey(7)
    obs, state = reset(key, plain)
    obs_p, state_p = reset(key, ahead)
    action = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (n_c + 2, 9)))
    for n in range(n_c + 3):
        np.testing.assert_array_equal(obs, expected(state, n))
        np.testing.assert_array_equal(obs_p[:32], obs)
        assert np.any(obs[:27] != 0) or n == 0
        if n <= n_c + 1:
            k = jax.random.PRNGKey(100 + n)
            obs, state, reward, *_ = step(k, state, action[n], plain)
            obs_p, state_p, reward_p, *_ = step(k, state_p, action[n], ahead)
            assert float(reward) == float(reward_p)


def test_preview_reads_the_next_samples_and_repeats_the_last(ahead, plan):
    """Entries n + 1 … n + P of the plan, scaled as ρ̈ / 10, through the end of the run and
    past it (stepping past the end, too): samples beyond N_c repeat sample N_c."""
    layout = F.observation_layout(ahead)
    n_c = ahead.n_steps
    rho = np.asarray(plan.rho_dd)
    assert rho.shape == (n_c + 1, 3)
    np.testing.assert_allclose(np.asarray(ahead.pool.rho_dd[0]), rho, rtol=1e-12, atol=1e-12)
    obs, state = reset(jax.random.PRNGKey(1), ahead)
    seen, accel = [], []
    for n in range(n_c + 3):
        got = np.asarray(obs[layout["preview"]]).reshape(P, 3)  # sample-major
        rows = np.minimum(n + np.arange(1, P + 1), n_c)
        np.testing.assert_allclose(got, _scaled(rho[rows]), rtol=1e-6, atol=1e-9)
        window = preview(plan, jnp.asarray(n), P)  # flexjax's rows n … n + P
        np.testing.assert_allclose(got, _scaled(window.rho_dd[1:]), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(obs[layout["accel"]], _scaled(rho[min(n, n_c)]), rtol=1e-6,
                                   atol=1e-9)  # fmt: skip
        seen.append(got)
        accel.append(np.asarray(obs[layout["accel"]]))
        obs, state, *_ = step(jax.random.PRNGKey(0), state, jnp.zeros(9), ahead)
    assert np.abs(seen[0]).max() > 0.01  # the move is in view
    # the preview of sample n is, bit for bit, the "accel" of samples n + 1 … n + P.
    accel = np.stack(accel)
    for n in range(n_c + 3):
        rows = np.minimum(n + np.arange(1, P + 1), n_c)
        np.testing.assert_array_equal(seen[n], accel[rows])


def test_past_the_end_repeats_a_nonzero_last_sample(ahead):
    """With a pool whose last sample does not vanish (SHORT's ends at rest), a pool of two,
    and a scenario index: the entries beyond N_c are the pool's row N_c."""
    n_c = ahead.n_steps
    rng = np.random.default_rng(2)
    rho = rng.uniform(-30.0, 30.0, (2, n_c + 1, 3))
    rho[1, -1] = [2000.0, -5.0, 7.0]  # 200 after scaling: clipped to the bound
    pool = jax.tree.map(lambda x: jnp.concatenate([x, x]), ahead.pool).replace(
        rho_dd=jnp.asarray(rho)
    )
    params = ahead.replace(pool=pool)
    layout = F.observation_layout(params)
    obs, state = reset(jax.random.PRNGKey(0), params, 1)
    assert int(state.scenario) == 1
    for n in range(n_c + 2):
        if n in (0, 1, n_c - P - 1, n_c - P, n_c - 3, n_c, n_c + 1):
            got = np.asarray(obs[layout["preview"]]).reshape(P, 3)
            rows = np.minimum(n + np.arange(1, P + 1), n_c)
            np.testing.assert_allclose(got, _scaled(rho[1, rows]), rtol=1e-6)
            if n >= n_c - P:
                np.testing.assert_array_equal(got[-1], np.float32([100.0, -0.5, 0.7]))
        obs, state, *_ = step(jax.random.PRNGKey(0), state, jnp.zeros(9), params)


@pytest.mark.parametrize(
    "bad", [-1, F.MAX_PREVIEW + 1, 10**9, 1.5, 2.0, True, "3", None, [2], np.float64(2)]
)
def test_invalid_preview_raises(bad):
    with pytest.raises(ValueError, match=r"preview must be an integer in 0 … 1000.*got"):
        F.EnvConfig(**SHORT, preview=bad)


def test_preview_accepts_integers():
    assert F.EnvConfig(**SHORT, preview=np.int64(3)).preview == 3
    assert type(F.EnvConfig(**SHORT, preview=np.int64(3)).preview) is int
    assert F.EnvConfig(**SHORT, preview=F.MAX_PREVIEW).preview == F.MAX_PREVIEW
    with pytest.raises(ValueError, match="got -2"):
        envs.make("flexjax/FlexPPM-v1", preview=-2)


def test_observation_needs_the_preview_rows(ahead):
    sensors = jnp.zeros((3, 3, 3))
    args = (ahead, sensors, jnp.asarray(0), jnp.asarray(-1.0), jnp.zeros(3))
    with pytest.raises(ValueError, match=r"preview must have shape \(10, 3\)"):
        F.observation(*args)
    with pytest.raises(ValueError, match=r"got \(3, 3\)"):
        F.observation(*args, jnp.zeros((3, 3)))
    assert F.observation(*args, jnp.zeros((P, 3))).shape == (62,)


def test_gymnasium_vector_and_functional_agree(ahead):
    """The single env, the vector env (its steps against the functional step from its own
    state) and the SB3 adapter all honour the option."""
    rho = np.asarray(ahead.pool.rho_dd[0])
    n_c = ahead.n_steps
    env = envs.make("flexjax/FlexPPM-v1", preview=P, **SHORT)
    assert env.observation_space.shape == (62,)
    assert F.observation_layout(env.unwrapped.params) == F.observation_layout(ahead)
    obs, _ = env.reset(seed=3)
    single = [obs]
    actions = np.random.default_rng(1).uniform(-0.2, 0.2, (n_c, 2, 9)).astype(np.float32)
    for n in range(n_c):
        single.append(env.step(actions[n, 0])[0])
    env.close()
    single = np.stack(single)
    rows = np.minimum(np.arange(n_c + 1)[:, None] + np.arange(1, P + 1), n_c)
    np.testing.assert_allclose(single[:, 32:].reshape(-1, P, 3), _scaled(rho[rows]), rtol=1e-6,
                               atol=1e-9)  # fmt: skip

    venv = FlexPPMVectorEnv(2, preview=P, **SHORT)
    assert venv.single_observation_space.shape == (62,)
    assert venv.observation_space.shape == (2, 62)
    obs, _ = venv.reset(seed=3)
    np.testing.assert_array_equal(obs[0], single[0])
    for n in range(n_c):
        states = venv.state()
        want = []
        for i in range(2):  # the functional step from environment i's state
            state = jax.tree.map(lambda x, i=i: x[i], states)
            key = jax.random.fold_in(state.key, state.step + 1)
            want.append(step(key, state, jnp.asarray(actions[n, i]), venv.params)[0])
        obs = venv.step(actions[n])[0]
        np.testing.assert_allclose(obs, np.asarray(want), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(obs[0], single[n + 1], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(obs[:, 32:].reshape(2, P, 3), _scaled(np.stack([rho[rows[n + 1]]] * 2)),
                                   rtol=1e-6, atol=1e-9)  # fmt: skip
    venv.close()

    pytest.importorskip("stable_baselines3")
    from envs.sb3 import FlexPPMSB3VecEnv

    sb3 = FlexPPMSB3VecEnv(2, preview=P, **SHORT)
    assert sb3.observation_space.shape == (62,)
    sb3.seed(3)
    obs = sb3.reset()
    np.testing.assert_array_equal(obs[0], single[0])
    for n in range(n_c):
        sb3.step_async(actions[n])
        obs, _, dones, infos = sb3.step_wait()
    assert dones.all() and infos[0]["terminal_observation"].shape == (62,)
    np.testing.assert_allclose(infos[0]["terminal_observation"], single[-1], rtol=1e-6, atol=1e-7)
    sb3.close()
