"""One member's period maps (`flexjax.member_problem`) against the kernel itself: the
affine map and the quadratic cost replay a rollout of held voltages, and the counts that
the bound's QP and the horizon problem share (n_values, loss_vib_none) are theirs.

Independent truth: `flexjax.rollout` of `voltage_schedule` (one scan of the kernel, not
its derivatives). One short member (1 ms period, 10 plant steps, r_sim = 5; a 40 ms
point-to-point move, 20 ms at rest: N_c = 60) keeps the file fast.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import (
    PlantParams,
    PlantState,
    PointToPoint,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.bound import quadratic, voltage_schedule
from flexjax.control.horizon import horizon_problem
from flexjax.geometry import HOME_POSE
from flexjax.member_problem import member_problem
from flexjax.objective import ObjectiveWeights
from flexjax.rollout import rollout

PARAMS = PlantParams.timed(5, 1e-4, 1e-3, 150.0)
WEIGHTS = ObjectiveWeights()
MOVE = PointToPoint(
    start=jnp.asarray(HOME_POSE), end=jnp.asarray(HOME_POSE) + jnp.asarray([0.01, 0.0, 0.0]),
    move_time=0.04, rest=0.02,
)  # fmt: skip


def _record(constants, sample):
    return sample.cost, sample.state.q, sample.state.q_dot


@pytest.fixture(scope="module")
def member():
    constants = model_constants(PARAMS)
    motion = sample_motion(MOVE, PARAMS.geometry, PARAMS.dt, PARAMS.substeps)
    drive = rigid_drive(motion, constants)
    rng = np.random.default_rng(1)
    state = PlantState(
        q=jnp.asarray(rng.normal(size=(3, 5)) * 1e-6),
        q_dot=jnp.asarray(rng.normal(size=(3, 5)) * 1e-3),
    )
    return constants, drive, state


def _replay(constants, drive, state, volts):
    run = rollout(constants, drive, voltage_schedule, jnp.asarray(volts), jnp.zeros((), jnp.int32),
                  state, _record, weights=WEIGHTS.vibration_only())  # fmt: skip
    cost, q, q_dot = (np.asarray(x) for x in run.recorded)
    end = np.concatenate([np.asarray(run.state.q), np.asarray(run.state.q_dot)], axis=-1)
    return cost, np.concatenate([np.concatenate([q, q_dot], axis=-1), end[None]])


def test_the_maps_replay_the_kernel(member):
    """Random held voltages V: δx_{p+1} = Ā_p δx_p + B̄_p V_p and Σ_p C_p of the quadratic
    model equal the rollout's states and cost (the map is affine, the cost quadratic)."""
    constants, drive, state = member
    problem = member_problem(constants, drive, state, WEIGHTS)
    n_c, m = problem.n_samples, problem.n_patches
    assert (n_c, m) == (60, 3)
    _, free = _replay(constants, drive, state, np.zeros((n_c, 3, m)))
    volts = np.random.default_rng(2).uniform(-20.0, 20.0, size=(n_c, 3, m))
    cost, states = _replay(constants, drive, state, volts)
    dx = np.zeros((3, 2 * constants.r_sim))
    model_cost = 0.0
    for p in range(n_c):
        z = np.concatenate([dx, volts[p]], axis=-1)  # (3, s + m)
        model_cost += float(
            np.sum(
                problem.cost[p]
                + np.einsum("li,li->l", problem.grad[p], z)
                + 0.5 * np.einsum("li,lij,lj->l", z, problem.hess[p], z)
            )
        )
        dx = np.einsum("lij,lj->li", problem.a[p], dx) + np.einsum(
            "lij,lj->li", problem.b[p], volts[p]
        )
        np.testing.assert_allclose(dx, states[p + 1] - free[p + 1], rtol=0, atol=1e-10 * np.abs(free).max())  # fmt: skip
    assert abs(model_cost - cost.sum()) <= 1e-10 * cost.sum()


def test_the_shared_counts(member):
    """n_values = 3 m N_c; loss_vib_none = Σ of the period costs of no control (rollout);
    the QP and the horizon problem of the member report exactly the same two numbers."""
    constants, drive, state = member
    problem = member_problem(constants, drive, state, WEIGHTS)
    none, _ = _replay(constants, drive, state, np.zeros((60, 3, 3)))
    assert problem.n_values == 3 * 3 * 60
    assert abs(problem.loss_vib_none - none.sum()) <= 1e-12 * none.sum()
    qp = quadratic(constants, drive, state, WEIGHTS, check=False)
    horizon = horizon_problem(constants, drive, state, WEIGHTS)
    for other in (qp, horizon):
        assert other.n_values == problem.n_values
        assert other.loss_vib_none == problem.loss_vib_none
