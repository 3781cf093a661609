"""The native vector env: equal to N single envs, autoreset modes, info layout."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import envs
from envs.vector import FlexPPMVectorEnv
from tests.envs.conftest import SHORT

N = 3
KWARGS = dict(SHORT, sensor_noise=0.005, randomize={"frequency": 0.05})


def _singles(n_steps, actions, seed, kwargs=KWARGS, same_step=False):
    """N single envs stepped with the same seeds and actions, reset when done: NEXT_STEP
    (the step after the end returns the reset observation) or SAME_STEP (the ending step
    returns it, the last one as final_obs). Rows (obs, reward, terminated, truncated,
    final obs or None)."""
    out = []
    for i in range(N):
        env = envs.make("flexjax/FlexPPMLink1-v1", **kwargs)
        obs, _ = env.reset(seed=seed + i)
        rows, pending = [(obs, 0.0, False, False, None)], False
        for n in range(n_steps):
            if pending:
                obs, _ = env.reset()
                rows.append((obs, 0.0, False, False, None))
                pending = False
                continue
            obs, reward, terminated, truncated, _ = env.step(actions[n, i])
            final = None
            if same_step and (terminated or truncated):
                final, (obs, _) = obs, env.reset()
            rows.append((obs, reward, terminated, truncated, final))
            pending = (terminated or truncated) and not same_step
        out.append(rows)
        env.close()
    return out


def _assert_matches_singles(rows, singles):
    """Vector rows (obs, reward, terminated, truncated, final_obs) per step equal the single
    envs' (`_singles`), through exactly two autoresets."""
    for i in range(N):
        for n, (v, s) in enumerate(zip(rows, singles[i], strict=True)):
            np.testing.assert_allclose(v[0][i], s[0], rtol=1e-5, atol=1e-6, err_msg=f"obs {n}")
            np.testing.assert_allclose(v[1][i], s[1], rtol=1e-9, atol=1e-15, err_msg=f"reward {n}")
            assert (bool(v[2][i]), bool(v[3][i])) == (s[2], s[3]), n
            assert (v[4] is None or v[4][i] is None) == (s[4] is None), n
            if s[4] is not None:
                np.testing.assert_allclose(
                    v[4][i], s[4], rtol=1e-5, atol=1e-6, err_msg=f"final {n}"
                )
    assert sum(bool(r[3].any()) for r in rows) == 2


def _vector_rows(venv, actions, seed):
    obs, _ = venv.reset(seed=seed)
    rows = [(obs, np.zeros(N), np.zeros(N, bool), np.zeros(N, bool), None)]
    for a in actions:
        obs, reward, terminated, truncated, info = venv.step(a)
        rows.append((obs, reward, terminated, truncated, info.get("final_obs")))
    return rows


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_equals_single_envs_through_autoresets(mode):
    rng = np.random.default_rng(0)
    n_steps = 70  # two autoresets of the 30-step episode
    actions = rng.uniform(-1, 1, (n_steps, N, 3)).astype(np.float32)
    venv = gymnasium.make_vec(
        "flexjax/FlexPPMLink1-v1", num_envs=N, vectorization_mode="vector_entry_point",
        autoreset_mode=mode, **KWARGS,
    )  # fmt: skip
    assert venv.metadata["autoreset_mode"] == mode
    rows = _vector_rows(venv, actions, seed=11)
    venv.close()
    singles = _singles(n_steps, actions, seed=11, same_step=mode == AutoresetMode.SAME_STEP)
    _assert_matches_singles(rows, singles)


def test_vector_env_in_different_scenarios_equals_single_envs():
    """Environments on different pool members (each env's pool row gathered, the step
    that is not in lockstep) and through autoresets."""
    kwargs = dict(
        scenario="random-smooth",
        scenario_pool=3,
        scenario_options={"motion_time": 0.05, "t_window": 0.01, "rest": 0.01},
    )
    rng = np.random.default_rng(2)
    n_steps = 125  # two autoresets of the 60-step episode
    actions = rng.uniform(-1, 1, (n_steps, N, 3)).astype(np.float32)
    venv = FlexPPMVectorEnv(N, links=(0,), **kwargs)
    venv.reset(seed=5)
    assert len(set(np.asarray(venv.state().scenario).tolist())) > 1  # not in lockstep
    rows = _vector_rows(venv, actions, seed=5)
    singles = _singles(n_steps, actions, seed=5, kwargs=kwargs)
    _assert_matches_singles(rows, singles)


def test_same_step_autoreset_reports_final_observation():
    venv = FlexPPMVectorEnv(2, autoreset_mode="SameStep", **SHORT)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    first, _ = venv.reset(seed=0)
    action = np.full((2, 9), 0.2, np.float32)
    for _ in range(29):
        obs, _, _, truncated, info = venv.step(action)
        assert not truncated.any() and "final_obs" not in info
    obs, reward, terminated, truncated, info = venv.step(action)
    assert truncated.all() and not terminated.any()
    assert info["_final_obs"].all() and info["final_obs"][0].shape == (32,)
    np.testing.assert_array_equal(obs, first)  # already reset (deterministic plant)
    assert info["final_obs"][0][27] == pytest.approx(1.0)  # progress of the last sample
    assert info["final_info"]["t"][0] == pytest.approx(0.03)
    assert np.all(reward < 0)


def test_next_step_autoreset_ignores_the_action_after_the_end():
    venv = FlexPPMVectorEnv(2, **SHORT)
    first, _ = venv.reset(seed=0)
    for _ in range(30):
        venv.step(np.zeros((2, 9), np.float32))
    obs, reward, terminated, truncated, info = venv.step(np.full((2, 9), np.nan, np.float32))
    np.testing.assert_array_equal(obs, first)
    np.testing.assert_array_equal(reward, 0.0)
    assert not (terminated | truncated).any()
    with pytest.raises(ValueError, match=r"\(0, 0\)"):
        venv.step(np.full((2, 9), np.nan, np.float32))
    assert set(info) >= {"t", "_t", "w_probe", "_w_probe", "v_act"}


def test_vector_bad_arguments_raise():
    with pytest.raises(ValueError, match="num_envs"):
        FlexPPMVectorEnv(0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        FlexPPMVectorEnv(2, autoreset_mode="Disabled")
    venv = FlexPPMVectorEnv(2, **SHORT)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 9), np.float32))


def test_step_arrays_are_fresh_and_writable():
    """A step's obs, reward and info arrays belong to the caller: writing into them (they
    are writable) changes no later step, bit for bit; the shared masks are read-only."""

    def run(scribble):
        venv = FlexPPMVectorEnv(N, **KWARGS)
        venv.reset(seed=7)
        rng = np.random.default_rng(0)
        out = []
        for _ in range(12):
            obs, reward, terminated, truncated, info = venv.step(
                rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
            )
            out.append((obs.copy(), reward.copy(), terminated, truncated, info["v_act"].copy()))
            assert not info["_t"].flags.writeable
            if scribble:
                for x in (obs, reward, info["cost"], info["w_probe"], info["v_act"]):
                    x[...] = -1.0
        venv.close()
        return out

    for a, b in zip(run(False), run(True), strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
