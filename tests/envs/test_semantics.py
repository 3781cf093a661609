"""Episode semantics: seeding, bad actions, reward = −objective, truncation, divergence."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import flexjax as fj
from envs import functional as F
from flexjax.control import constant_voltage
from flexjax.drive import sample_motion
from flexjax.rollout import record_cost
from flexjax.trajectories import TrajectoryMix, sample_trajectories
from tests.envs.conftest import SHORT


def test_seeded_reset_is_deterministic_and_seeds_differ():
    env = envs.make("flexjax/FlexPPM-v1", **SHORT, sensor_noise=0.01, randomize={"frequency": 0.05})
    a = env.action_space.sample() * 0 + 0.3
    first, _ = env.reset(seed=7)
    step_first = env.step(a)[0]
    again, _ = env.reset(seed=7)
    step_again = env.step(a)[0]
    other, _ = env.reset(seed=8)
    step_other = env.step(a)[0]
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(step_first, step_again)
    assert not np.array_equal(first, other)  # sensor noise differs
    assert not np.array_equal(step_first, step_other)
    env.close()


def test_random_smooth_pool_is_seeded():
    """The pool is `flexjax.trajectories.sample_trajectories` of (split, seed): the same
    arguments give the same pool, another seed or split another one."""
    kwargs = dict(
        scenario="random-smooth",
        scenario_pool=4,
        scenario_options={"motion_time": 0.05, "t_window": 0.01, "rest": 0.01},
    )
    env = envs.make("flexjax/FlexPPMLink1-v1", **kwargs)
    scenarios = {env.reset(seed=s)[1]["scenario"] for s in range(12)}
    assert len(scenarios) > 1  # resets pick different pool members
    mix = TrajectoryMix.only("random_smooth", rest_s=0.01, smooth_window_s=0.01)
    base = env.unwrapped
    plant = base.plant_params
    for split, seed in (("train", 0), ("train", 1), ("validation", 0)):
        e = envs.make("flexjax/FlexPPMLink1-v1", **kwargs, scenario_seed=seed, scenario_split=split)
        want = sample_trajectories(split, seed, 4, 0.05 + 0.01, mix)
        for got, w in zip(e.unwrapped.trajectories, want, strict=True):
            for name in ("amplitude", "frequency_hz", "phase", "home"):
                np.testing.assert_array_equal(getattr(got, name), getattr(w, name))
        rho_dd = [sample_motion(t, plant.geometry, plant.dt, plant.substeps).samples.rho_dd
                  for t in want]  # fmt: skip
        np.testing.assert_allclose(e.unwrapped.params.pool.rho_dd, np.stack(rho_dd), rtol=1e-13)
        same = (split, seed) == ("train", 0)
        assert np.array_equal(e.unwrapped.params.pool.drive.dq, base.params.pool.drive.dq) == same
        e.close()
    obs, info = env.reset(seed=0, options={"scenario": 2})
    assert info["scenario"] == 2
    env.close()


def test_actions_outside_the_box_are_clipped(short_env):
    short_env.reset(seed=0)
    info = short_env.step(np.full(9, 5.0, np.float32))[4]
    np.testing.assert_allclose(info["v_act"], 20.0)  # the action scale, not 100 V
    short_env.reset(seed=0)
    info = short_env.step(np.full(9, -1.0, np.float32))[4]
    np.testing.assert_allclose(info["v_act"], -20.0)


def test_non_finite_actions_raise_naming_the_entries(short_env):
    short_env.reset(seed=0)
    action = np.zeros(9, np.float32)
    action[[2, 5]] = [np.nan, np.inf]
    with pytest.raises(ValueError, match=r"indices \[2, 5\]"):
        short_env.step(action)
    # The state is untouched: the next finite step proceeds from sample 0.
    assert short_env.step(np.zeros(9, np.float32))[4]["t"] == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="shape"):
        short_env.step(np.zeros(3, np.float32))


def _library_cost(volts, duration):
    """The loss rate of the paper circle under constant `volts` per plant step, in flexjax
    (T = dt: one plant step per control sample)."""
    params = fj.PlantParams()
    constants = fj.model_constants(params)
    scenario = fj.sample_motion(fj.PaperCircle(), params.geometry, params.dt, 1)
    drive = jax.tree.map(
        lambda x: x[: int(round(duration / params.dt))], fj.rigid_drive(scenario, constants)
    )
    rollout = jax.jit(fj.rollout, static_argnames=("controller", "record", "unroll"))
    result = rollout(constants, drive, constant_voltage, jnp.asarray(volts), record=record_cost)
    return np.asarray(result.recorded)


def test_reward_is_minus_the_tuning_objective(env):
    action = (np.arange(9, dtype=np.float32) - 4) / 8  # exact in float32
    volts = action.astype(np.float64).reshape(3, 3) * 20.0
    n_steps = 60
    cost = _library_cost(volts, n_steps * 1e-3).reshape(n_steps, 10).sum(axis=1)
    env.reset(seed=0)
    rewards = [env.step(action)[1] for _ in range(n_steps)]
    np.testing.assert_allclose(rewards, -cost, rtol=1e-9, atol=1e-15)


def test_episode_truncates_at_the_scenario_end(short_env):
    short_env.reset(seed=0)
    flags = []
    for _ in range(30):
        _, _, terminated, truncated, info = short_env.step(np.zeros(9, np.float32))
        flags.append((terminated, truncated))
    assert flags[-1] == (False, True) and not any(t or u for t, u in flags[:-1])
    assert info["t"] == pytest.approx(0.03)
    with pytest.raises(RuntimeError, match="reset"):
        short_env.unwrapped.step(np.zeros(9, np.float32))


@pytest.mark.parametrize("env_id", ["flexjax/FlexPPM-v1", "flexjax/FlexPPMLink1-v1"])
def test_observations_stay_finite_under_random_actions(env_id):
    env = gymnasium.make(env_id)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    n = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        n += 1
        assert np.all(np.isfinite(obs)) and obs in env.observation_space and np.isfinite(reward)
        if terminated or truncated:
            break
    assert n == 1301 and truncated and not terminated
    env.close()


def test_divergence_terminates_with_the_reason(short_env):
    base = short_env.unwrapped
    short_env.reset(seed=0)
    state = base.state()
    blown = state.replace(plant_state=state.plant_state.replace(q=state.plant_state.q + 0.02))
    base.set_state(blown)
    obs, reward, terminated, truncated, info = short_env.step(np.zeros(9, np.float32))
    assert terminated and not truncated
    assert "patch deflection" in info["termination_reason"] and info["w_patch_max"] > 5e-3
    assert np.isfinite(reward) and reward < -100 and obs in short_env.observation_space


def test_non_finite_state_terminates():
    params, _ = F.EnvConfig(**SHORT).build()
    obs, state = jax.jit(F.reset)(jax.random.PRNGKey(0), params)
    bad = state.replace(
        plant_state=state.plant_state.replace(q_dot=state.plant_state.q_dot.at[0, 0].set(jnp.nan))
    )
    step = jax.jit(F.step)
    obs, _, reward, terminated, _, info = step(jax.random.PRNGKey(1), bad, jnp.zeros(9), params)
    assert bool(terminated) and int(info["divergence"]) == 1
    assert np.all(np.isfinite(obs)) and np.isfinite(float(reward))
    assert F.DIVERGENCE_CODES[1] == "non-finite state"
