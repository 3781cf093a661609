"""Classical controllers as policies, scored in the same environment."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import envs
from envs import policies as P
from flexjax.control import ModalGains


@pytest.fixture(scope="module")
def link1():
    env = envs.make("flexjax/FlexPPMLink1-v1")
    yield env
    env.close()


def _return(env, policy, steps=None):
    out = jax.jit(lambda k: P.rollout(env.unwrapped.params, policy, k))(jax.random.PRNGKey(0))
    return float(out["reward"].sum()), out


def test_emc_and_imsc_beat_no_control_from_the_observation(link1):
    none, _ = _return(link1, P.no_control(link1))
    emc, out = _return(link1, P.emc(link1))
    imsc, _ = _return(link1, P.imsc(link1))
    ideal, _ = _return(link1, P.emc(link1, velocity="ideal"))
    assert emc > none and imsc > none and ideal > none
    assert not bool(out["terminated"].any()) and bool(out["truncated"][-1])
    assert not P.emc(link1).privileged and P.emc(link1, velocity="ideal").privileged


def test_agent_on_the_gymnasium_env_matches_the_functional_rollout(link1):
    policy = P.emc(link1)
    agent = P.Agent(policy)
    obs, _ = link1.reset(seed=0)
    agent.reset()
    total = 0.0
    for _ in range(200):
        obs, reward, *_ = link1.step(agent(obs))
        total += reward
    _, out = _return(link1, policy)
    np.testing.assert_allclose(total, float(out["reward"][:200].sum()), rtol=1e-6)


def test_privileged_policies_need_the_env(link1):
    agent = P.Agent(P.imsc(link1, velocity="ideal"))
    obs, _ = link1.reset(seed=0)
    with pytest.raises(ValueError, match="privileged"):
        agent(obs)
    action = agent(obs, link1)
    assert action.shape == (3,) and action.dtype == np.float32


def test_tuned_gains_policy_and_period_check(link1):
    base = link1.unwrapped
    emc = P.emc(link1)
    tuned = P.from_gains(link1, emc.gains.replace(g_v=emc.gains.g_v * 1.5))
    assert tuned.name == "tuned-emc"
    wrong = emc.gains.replace(period=1e-4)
    with pytest.raises(ValueError, match="control period"):
        P.from_gains(link1, wrong)
    assert P.make_policy("none", link1).n_actions == base.params.n_actions
    with pytest.raises(ValueError, match="gains"):
        P.make_policy("tuned-emc", link1)
    assert isinstance(emc.gains, ModalGains)


def test_three_link_emc_policy_runs(env):
    policy = P.emc(env)
    assert P.default_r_ctrl(env) == 2 and P.default_cutoff_hz(env) == pytest.approx(400.0)
    emc, _ = _return(env, policy)
    none, _ = _return(env, P.no_control(env))
    assert emc > none
