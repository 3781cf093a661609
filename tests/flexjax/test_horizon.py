"""The finite-horizon LQ problem (`flexjax.control.horizon`): the Riccati recursion
against the bound's QP, the LQG with full preview through the kernel, the stationary
limit, and the replay of the nominal bound.

Independent truth: the bound's QP (`flexjax.bound.quadratic`, solved by one
eigendecomposition, a different algorithm on the same period maps), the kernel itself
(`flexjax.rollout`), and the stationary DARE of `flexjax.control.lqg.lq_gain`. One short
member (1 ms period, 10 plant steps, r_sim = 5; one 20 Hz revolution, 51 ms, then 150 ms
at rest: N_c = 201) keeps the file fast.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import (
    ObjectiveWeights,
    PaperCircle,
    PlantParams,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.bound import quadratic
from flexjax.control.emc import emc_gains
from flexjax.control.horizon import (
    horizon_gains,
    horizon_lqg,
    horizon_lqg_params,
    horizon_problem,
    optimal_voltages,
    replay,
    replay_params,
)
from flexjax.control.lqg import lq_gain, lqg_model
from flexjax.control.modal import ModalGains
from flexjax.loop import SensorNoise
from flexjax.presets import PAPER_RATIOS, SIMULATION_WEIGHTING
from flexjax.randomize import draw
from tests.flexjax._reference import rollout_jit

PARAMS = PlantParams.timed(5, 1e-4, 1e-3, 150.0)
WEIGHTS = ObjectiveWeights()  # the settling ramp on: time-varying phase weights
CIRCLE = PaperCircle(frequency_hz=20.0, n_rev=1, rest=0.15)
EFFORTS = (1e-4, 1e-3)  # unconstrained peaks about 60 V and 11 V: the 150 V box is slack
CUTOFF_HZ = 400.0  # the estimated velocity's low-pass at 1 ms (0.4 / T_c, as the harness)


def _relative(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def _record(constants, sample):
    return sample.cost, sample.v_cmd, sample.v_act


def _run(constants, drive, controller, params, state, noise=None):
    """(loss_vib, commanded (N_c, 3, m), applied (N_c, 3, m)) of one rollout."""
    run = rollout_jit(constants, drive, controller, params, state, record=_record,
                      weights=WEIGHTS.vibration_only(), noise=noise)  # fmt: skip
    cost, v_cmd, v_act = (np.asarray(x) for x in run.recorded)
    return float(cost.sum()), v_cmd, v_act


@pytest.fixture(scope="module")
def constants():
    return model_constants(PARAMS)


@pytest.fixture(scope="module")
def motion():
    return sample_motion(CIRCLE, PARAMS.geometry, PARAMS.dt, PARAMS.substeps)


@pytest.fixture(scope="module")
def drive(constants, motion):
    return rigid_drive(motion, constants)


@pytest.fixture(scope="module")
def problem(constants, drive):
    return horizon_problem(constants, drive, None, WEIGHTS)


@pytest.fixture(scope="module")
def qp(constants, drive):
    # no replay check: (b) and (d) compare with the rollout themselves
    return quadratic(constants, drive, None, WEIGHTS, check=False)


@pytest.fixture(scope="module")
def perturbed(constants, motion):
    """A drawn member (MODEL.md §5's spread) on the same trajectory, its drive and QP."""
    plant = draw(jax.random.key(7), constants)
    member_drive = rigid_drive(motion, plant)
    return plant, member_drive, quadratic(plant, member_drive, None, WEIGHTS, check=False)


def _emc(constants):
    return emc_gains(constants, jnp.asarray(PAPER_RATIOS), weighting=SIMULATION_WEIGHTING,
                     velocity="estimated", cutoff_hz=CUTOFF_HZ)  # fmt: skip


def _floor_at(qp, budget) -> float:
    """The member's bound at RMS budget `budget` (V): the supporting line at the effort
    whose unconstrained optimum spends exactly that budget (tight where the box does not
    bind, a certified lower bound otherwise)."""
    return qp.front([qp.effort_for(budget)]).floor_at(budget)


# (a) ------------------------------------------------------------------------------------


@pytest.mark.parametrize("effort", EFFORTS)
def test_optimal_voltages_equal_the_bounds_qp(problem, qp, effort):
    """The Riccati recursion's open-loop optimum is `MemberQP.unconstrained(e)` (relative
    norm ≤ 1e−9; measured ~1e−14), its J* is the QP's minimum (≤ 1e−10), and the 150 V
    box does not bind. The uncontrolled losses agree too."""
    gains = horizon_gains(problem, effort)
    volts = optimal_voltages(problem, effort, gains)
    want = qp.to_full(qp.unconstrained(effort))
    print(f"e={effort:g}: |ΔV|/|V| = {_relative(volts, want):.2e}, peak {np.abs(want).max():.1f} V")
    assert volts.shape == (problem.n_samples, 3, 3) == want.shape
    assert _relative(volts, want) < 1e-9
    assert np.abs(volts).max() < qp.v_saturation
    j_qp = qp.objective(want, effort)
    assert abs(gains.objective - j_qp) < 1e-10 * j_qp
    loss, _ = qp.unconstrained_stats(effort)
    np.testing.assert_allclose(gains.value - effort * np.sum(qp.unconstrained(effort) ** 2, -1),
                               loss, rtol=1e-9)  # fmt: skip
    assert abs(problem.loss_vib_none - qp.loss_vib_none) < 1e-12 * qp.loss_vib_none
    assert gains.objective < 0.9 * problem.loss_vib_none  # the optimum does something


def test_effort_of_the_set_floor(problem):
    """e = μ loss_vib_none / (3 m N_c)."""
    assert problem.n_values == 3 * 3 * 201
    mu = 2.5
    assert problem.effort(mu) == pytest.approx(mu * problem.loss_vib_none / problem.n_values)


# (b) ------------------------------------------------------------------------------------


@pytest.mark.parametrize("effort", EFFORTS)
def test_closed_loop_lqg_with_full_preview_is_the_qp_optimum(constants, drive, problem, qp, effort):
    """The same problem solved two ways: `horizon_lqg` in closed loop through the kernel
    (noise-free, nominal plant, full preview) applies the QP's optimal voltages (relative
    ≤ 1e−9), and its loss_vib + e ΣV² is the QP's minimum (relative ≤ 1e−9)."""
    params = horizon_lqg_params(constants, drive, effort, problem=problem)
    loss, v_cmd, v_act = _run(constants, drive, horizon_lqg, params, params.init_state())
    want = qp.to_full(qp.unconstrained(effort))
    objective = loss + effort * float(np.sum(v_act**2))
    j_qp = qp.objective(want, effort)
    print(f"e={effort:g}: |ΔV|/|V| = {_relative(v_act, want):.2e}, "
          f"J rollout / J QP − 1 = {objective / j_qp - 1:.2e}")  # fmt: skip
    np.testing.assert_array_equal(v_cmd, v_act)  # nothing clipped
    assert _relative(v_act, want) < 1e-9
    assert abs(objective - j_qp) < 1e-9 * j_qp
    loss_qp, _ = qp.unconstrained_stats(effort)
    assert abs(loss - loss_qp.sum()) < 1e-9 * loss_qp.sum()


# (c) ------------------------------------------------------------------------------------


def _first_rest_period(drive) -> int:
    """The first control period whose every plant step lies after the stop."""
    since = np.asarray(drive.since_stop).reshape(-1, PARAMS.substeps)
    return int(np.argmax(np.all(since >= 0, axis=1)))


@pytest.mark.parametrize("effort", (1e-5, 1e-4))
def test_gain_tends_to_the_stationary_lq_gain(constants, drive, problem, effort):
    """After the stop the period maps are those of the plant at rest (`lqg.lqg_model`'s
    A, B, to 1e−12). The default cost's settling ramp makes the residual weight grow, so
    the residual phase's period cost is replaced by the constant residual-weight one of
    `lqg_model` (what `period_maps` gives with settling = 0; the first residual period's
    differs from it only by its ramp, < 2 %). Then K_p far from the end equals
    `lqg.lq_gain` (an independent DARE solver) to ≤ 1e−5 relative at the first period at
    rest (150 periods before the end; measured 3.2e−7 at e = 1e−5, 8.4e−7 at 1e−4); the
    gap grows toward the end of the horizon, where the last gain, with nothing to go, is
    far from it."""
    model = lqg_model(constants, weights=WEIGHTS)
    first = _first_rest_period(drive)
    assert 0 < first < problem.n_samples - 100
    assert _relative(problem.a[first:], np.broadcast_to(model.a, problem.a[first:].shape)) < 1e-12
    assert _relative(problem.b[first:], np.broadcast_to(model.b, problem.b[first:].shape)) < 1e-12
    top = np.concatenate([model.q, model.n], axis=-1)
    bottom = np.concatenate([np.swapaxes(model.n, 1, 2), model.r_vib], axis=-1)
    stationary = 2.0 * np.concatenate([top, bottom], axis=-2)  # (3, s + m, s + m)
    assert _relative(problem.hess[first], stationary) < 2e-2
    hess = problem.hess.copy()
    hess[first:] = stationary
    gains = horizon_gains(dataclasses.replace(problem, hess=hess), effort)
    k_inf, _ = lq_gain(model, effort)
    n_c = problem.n_samples
    periods = (first, n_c - 50, n_c - 10, n_c - 1)
    gaps = [_relative(gains.k[p], k_inf) for p in periods]
    print(f"e={effort:g}: |K_p − K|/|K| at p = {periods}: " + ", ".join(f"{g:.2e}" for g in gaps))
    assert gaps[0] < 1e-5
    assert np.all(np.diff(gaps) > 0)
    assert gaps[-1] > 0.5


# (d) ------------------------------------------------------------------------------------


def test_replay_without_feedback_is_the_bound(constants, motion, drive, problem, qp):
    """Zero feedback gains: the replay applies the plan and its loss_vib is the bound's
    (the front at the same effort, box slack) to ≤ 1e−9 relative."""
    effort = EFFORTS[0]
    zero = jnp.zeros((3, 3))
    off = ModalGains.build(constants, zero, zero, velocity="estimated", cutoff_hz=CUTOFF_HZ)
    params = replay_params(constants, motion, effort, off, problem=problem)
    loss, _, v_act = _run(constants, drive, replay, params, params.init_state())
    front = qp.front([effort])
    assert front.n_active[0] == 0
    print(f"replay loss_vib {loss:.6g}, bound {front.loss_vib[0]:.6g}")
    assert _relative(v_act, front.voltages[0]) < 1e-9
    assert abs(loss - front.loss_vib[0]) < 1e-9 * front.loss_vib[0]


def test_replay_with_emc_stays_above_the_bound(constants, motion, drive, problem, qp, perturbed):
    """Paper EMC (estimated velocity) on top of the nominal plan: on the nominal plant and
    on a perturbed member (the plan is still the nominal one, not the member's own
    optimum) the rollout is finite, beats no control, and is not below the member's own
    bound at the run's own budget."""
    effort = EFFORTS[0]
    plan = optimal_voltages(problem, effort)
    members = {"nominal": (constants, drive, qp), "perturbed": perturbed}
    for name, (plant, member_drive, member_qp) in members.items():
        params = replay_params(constants, motion, effort, _emc(constants), problem=problem)
        np.testing.assert_array_equal(np.asarray(params.voltages), plan)
        loss, _, v_act = _run(plant, member_drive, replay, params, params.init_state())
        none = member_qp.loss_vib_none  # = a rollout of no control (test_bound.py)
        budget = float(np.sqrt(np.sum(v_act**2) / member_qp.n_values))
        floor = _floor_at(member_qp, budget)
        print(f"{name}: replay + EMC loss_vib {loss:.5g} at {budget:.3f} V, bound there "
              f"{floor:.5g}, no control {none:.5g}")  # fmt: skip
        assert np.isfinite(loss) and np.all(np.isfinite(v_act))
        assert floor * (1 - 1e-9) <= loss < none
    own = perturbed[2].to_full(perturbed[2].unconstrained(effort))
    assert _relative(plan, own) > 1e-2  # the perturbed member's own optimum differs


def test_lqg_with_full_preview_on_a_perturbed_noisy_member(constants, drive, problem, perturbed):
    """Designed on the nominal plant, run on a perturbed member with 5 mV sensor noise:
    finite, well below no control, and not below the member's bound at its budget."""
    effort = EFFORTS[0]
    plant, member_drive, member_qp = perturbed
    params = horizon_lqg_params(constants, drive, effort, problem=problem)
    noise = SensorNoise(sigma=jnp.asarray(5e-3), key=jax.random.key(3))
    loss, _, v_act = _run(plant, member_drive, horizon_lqg, params, params.init_state(), noise)
    budget = float(np.sqrt(np.sum(v_act**2) / member_qp.n_values))
    floor = _floor_at(member_qp, budget)
    none = member_qp.loss_vib_none
    print(f"horizon LQG on the perturbed member: loss_vib {loss:.5g} at {budget:.3f} V, "
          f"bound there {floor:.5g}, no control {none:.5g}")  # fmt: skip
    assert np.isfinite(loss)
    assert floor * (1 - 1e-9) <= loss < 0.5 * none
