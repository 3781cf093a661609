"""The bound (`flexjax.bound`): the exact QP against the rollout, its optima, the box, the
fronts, the set floor and the cache.

Independent truth: the loss through `flexjax.rollout` of the same held voltages (and its
gradient by `jax.grad`), L-BFGS through the rollout (optax), SciPy's L-BFGS-B on the box
QP, random feasible perturbations through `rollout_batch`. Short members (about 0.1 s at a
1 ms period with 10 plant steps, r_sim = 5) keep the file fast.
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
    PlantState,
    model_constants,
    rigid_drive,
    sample_motion,
)
from flexjax.bound import (
    _check_against_rollout,
    bound_front,
    bound_set,
    quadratic,
    replay_loss_vib,
    set_efforts,
    set_floor,
    voltage_schedule,
)
from flexjax.control import no_control
from flexjax.rollout import record_cost, rollout, rollout_batch

PARAMS = PlantParams.timed(5, 1e-4, 1e-3, 150.0)  # 1 ms period, 10 plant steps
WEIGHTS = ObjectiveWeights()
# One revolution at 20 Hz (51 ms with the 1 ms ramps), then 50 ms at rest: N_c = 101.
CIRCLE = PaperCircle(frequency_hz=20.0, n_rev=1, rest=0.05)
EFFORT = 3e-7  # its unconstrained optimum peaks near 510 V: unclipped plants below


def _drive(constants, trajectory=CIRCLE):
    motion = sample_motion(trajectory, PARAMS.geometry, PARAMS.dt, PARAMS.substeps)
    return rigid_drive(motion, constants)


def _state(seed):
    rng = np.random.default_rng(seed)
    return PlantState(
        q=jnp.asarray(rng.normal(size=(3, 5)) * 1e-6),
        q_dot=jnp.asarray(rng.normal(size=(3, 5)) * 1e-3),
    )


def _relative(a, b):
    return abs(a - b) / abs(b)


@pytest.fixture(scope="module")
def member():
    constants = model_constants(PARAMS)
    return constants, _drive(constants), _state(0)


@pytest.fixture(scope="module")
def qp(member):
    return quadratic(*member, WEIGHTS)


@pytest.fixture(scope="module")
def unclipped(member):
    """The member with a 10 kV amplifier: the rollout never clips the optimum."""
    constants, drive, state = member
    return constants.replace(v_saturation=jnp.asarray(1e4, jnp.float64)), drive, state


def _rollout_objective(constants, drive, state, effort, weights=WEIGHTS):
    """J_e(V) = loss_vib + e ΣV² through the rollout, V (N_c, 3, m)."""

    def objective(v):
        result = rollout(
            constants, drive, voltage_schedule, v, jnp.zeros((), jnp.int32), state, record_cost,
            weights=weights.vibration_only(),
        )  # fmt: skip
        return jnp.sum(result.recorded) + effort * jnp.sum(v**2)

    return objective


# (1) ------------------------------------------------------------------------------------


@pytest.mark.parametrize("vibration", ["deflection", "energy"])
def test_quadratic_equals_rollout_at_random_voltages(member, qp, vibration):
    constants, drive, state = member
    if vibration == "deflection":
        weights, model = WEIGHTS, qp
    else:  # the modal-energy measure, other phase weights and an effort weight (ignored)
        weights = ObjectiveWeights(vibration=vibration, settling=2.0, residual=3.0, effort=1.0)
        model = quadratic(constants, drive, state, weights)
    assert model.hessian.shape == (3, 303, 303) and model.gradient.shape == (3, 303)
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = rng.uniform(-150, 150, size=(model.n_samples, 3, 3))
        want = replay_loss_vib(constants, drive, v, state, weights)
        assert _relative(model.loss_vib(v), want) < 1e-10
        want_j = want + EFFORT * float(np.sum(v**2))
        assert _relative(model.objective(v, EFFORT), want_j) < 1e-10
    # the per-link split: only link 1 driven changes only link 1's loss
    v = np.zeros((model.n_samples, 3, 3))
    v[:, 0] = rng.uniform(-50, 50, size=(model.n_samples, 3))
    np.testing.assert_allclose(model.link_losses(v)[1:], model.constant[1:], rtol=1e-13)


# (2) ------------------------------------------------------------------------------------


def test_unconstrained_optimum_is_stationary_and_matches_lbfgs(unclipped):
    optax = pytest.importorskip("optax")
    constants, drive, state = unclipped
    model = quadratic(constants, drive, state, WEIGHTS)
    v_star = model.to_full(model.unconstrained(EFFORT))
    assert np.abs(v_star).max() > 150  # the default box would bind: checked in (3)
    objective = _rollout_objective(constants, drive, state, EFFORT)
    grad = jax.jit(jax.grad(objective))
    g_star = np.asarray(grad(jnp.asarray(v_star)))
    g_zero = np.asarray(grad(jnp.zeros_like(jnp.asarray(v_star))))
    assert np.linalg.norm(g_star) / np.linalg.norm(g_zero) < 1e-8
    # L-BFGS through the rollout (in units of 30 V), from zero volts
    scale = 30.0
    opt = optax.lbfgs(memory_size=20)
    fun = lambda u: objective(scale * u)  # noqa: E731
    value_and_grad = optax.value_and_grad_from_state(fun)

    @jax.jit
    def run(u0):
        def step(carry, _):
            u, opt_state = carry
            value, g = value_and_grad(u, state=opt_state)
            updates, opt_state = opt.update(g, opt_state, u, value=value, grad=g, value_fn=fun)
            return (optax.apply_updates(u, updates), opt_state), value

        (u, _), _ = jax.lax.scan(step, (u0, opt.init(u0)), None, length=300)
        return u

    v_lbfgs = scale * np.asarray(run(jnp.zeros(v_star.shape)))
    j_lbfgs = float(objective(jnp.asarray(v_lbfgs)))
    j_star = model.objective(v_star, EFFORT)
    assert j_star <= j_lbfgs * (1 + 1e-12)
    assert _relative(j_lbfgs, j_star) < 1e-6
    front = model.front([EFFORT])
    assert _relative(front.objective[0], j_star) < 1e-12
    assert _relative(front.lower[0], j_star) < 1e-12


# (3) ------------------------------------------------------------------------------------


def test_box_solution_is_kkt_and_beats_feasible_perturbations(member, qp):
    scipy_optimize = pytest.importorskip("scipy.optimize")
    constants, drive, state = member
    v_sat = 40.0  # well below the unconstrained peak
    small = constants.replace(v_saturation=jnp.asarray(v_sat, jnp.float64))
    front = qp.front([EFFORT], v_saturation=v_sat)
    v_box = front.voltages[0]
    assert front.n_active[0] > 10 and np.abs(v_box).max() <= v_sat
    assert front.kkt[0] < 1e-6
    assert front.lower[0] <= front.objective[0] + 1e-12 * abs(front.objective[0])
    assert _relative(front.lower[0], front.objective[0]) < 1e-8
    j_box = front.objective[0]
    # the same through the rollout (the box is the rollout's saturation here)
    objective = _rollout_objective(small, drive, state, EFFORT)
    assert _relative(float(objective(jnp.asarray(v_box))), j_box) < 1e-10
    # SciPy's L-BFGS-B on the per-link QPs
    total = 0.0
    for link in range(3):
        a = qp.hessian[link] + 2 * EFFORT * np.eye(qp.hessian.shape[-1])
        b = qp.gradient[link]
        scipy_result = scipy_optimize.minimize(
            lambda x, a=a, b=b: (0.5 * x @ a @ x + b @ x, a @ x + b),
            np.zeros_like(b), jac=True, method="L-BFGS-B", bounds=[(-v_sat, v_sat)] * b.size,
            options={"maxiter": 20000, "ftol": 1e-15, "gtol": 1e-12},
        )  # fmt: skip
        total += scipy_result.fun + qp.constant[link]
    assert j_box <= total * (1 + 1e-12)
    assert _relative(total, j_box) < 1e-6
    # random feasible perturbations, through rollout_batch: none does better
    rng = np.random.default_rng(2)
    batch = []
    for scale in (0.01, 0.1, 1.0):
        for _ in range(8):
            delta = rng.normal(size=v_box.shape) * scale * v_sat
            batch.append(np.clip(v_box + delta, -v_sat, v_sat))
    batch = jnp.asarray(np.stack(batch))
    result = jax.jit(
        lambda v: rollout_batch(
            small, drive, voltage_schedule, v, jnp.zeros((), jnp.int32), state, record_cost,
            in_axes={"controller_params": 0}, weights=WEIGHTS.vibration_only(),
        ).recorded
    )(batch)  # fmt: skip
    j_perturbed = np.sum(np.asarray(result), axis=1) + EFFORT * np.sum(
        np.asarray(batch) ** 2, axis=(1, 2, 3)
    )
    assert np.all(j_perturbed > j_box)


# (4) ------------------------------------------------------------------------------------


def test_front_is_monotone_and_convex(qp):
    efforts = np.logspace(-8, -3, 9)  # the 150 V box binds at the smallest efforts
    front = qp.front(efforts)
    assert front.n_active[0] > 0 and front.n_active[-1] == 0
    assert np.all(front.kkt < 1e-6)
    order = np.argsort(front.v_rms)
    assert np.all(np.diff(front.v_rms[order]) > 0)
    assert np.all(np.diff(front.loss_vib[order]) < 0)
    np.testing.assert_allclose(front.v_rms, np.sqrt(front.sum_sq / (3 * 3 * qp.n_samples)))
    # every supporting line lies below every front point (convex in (ΣV², loss_vib))
    lines = front.lower[:, None] - front.efforts[:, None] * front.sum_sq[None, :]
    assert np.all(lines <= front.loss_vib[None, :] + 1e-10 * front.loss_vib_none)
    assert np.all(front.floor_at(front.v_rms) <= front.loss_vib + 1e-10 * front.loss_vib_none)
    # between sweep points the floor lies below the chord, and it decreases with budget
    mid = 0.5 * (front.v_rms[order][:-1] + front.v_rms[order][1:])
    chord = 0.5 * (front.loss_vib[order][:-1] + front.loss_vib[order][1:])
    assert np.all(front.floor_at(mid) <= chord)
    floors = front.floor_at(np.linspace(0, front.v_rms.max(), 50))
    assert np.all(np.diff(floors) <= 1e-15)
    # a budget placed by effort_for is reached by the unconstrained optimum
    e = qp.effort_for(1.0)
    unconstrained = qp.front([e], box=False)
    assert _relative(unconstrained.v_rms[0], 1.0) < 1e-9


# (5) ------------------------------------------------------------------------------------


def test_zero_voltage_is_no_control(member, qp):
    constants, drive, state = member
    result = rollout(
        constants, drive, no_control, None, None, state, record_cost,
        weights=WEIGHTS.vibration_only(),
    )  # fmt: skip
    none = float(jnp.sum(result.recorded))
    zeros = np.zeros((qp.n_samples, 3, 3))
    assert _relative(qp.loss_vib(zeros), none) < 1e-12
    assert _relative(qp.loss_vib_none, none) < 1e-12
    front = qp.front([1e3])  # a huge effort: next to nothing is spent
    assert _relative(front.loss_vib[0], none) < 1e-6 and front.v_rms[0] < 1e-3
    assert _relative(front.loss_vib_none, none) < 1e-12


# (6) ------------------------------------------------------------------------------------


def test_cache_hits_and_misses(member, tmp_path):
    constants, drive, state = member
    efforts = [1e-6, 1e-5]
    first = bound_front(constants, drive, state, efforts, WEIGHTS, cache_dir=tmp_path)
    again = bound_front(constants, drive, state, efforts, WEIGHTS, cache_dir=tmp_path)
    assert not first.cached and again.cached
    for name in ("loss_vib", "sum_sq", "v_rms", "v_peak", "lower", "kkt", "voltages"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert again.loss_vib_none == first.loss_vib_none
    assert len(list(tmp_path.glob("*.npz"))) == 1 and not list(tmp_path.glob("*.tmp"))
    moved = PlantState(q=state.q.at[1, 2].add(1e-9), q_dot=state.q_dot)
    assert not bound_front(constants, drive, moved, efforts, WEIGHTS, cache_dir=tmp_path).cached
    other = constants.replace(omega=constants.omega.at[2, 0].multiply(1.001))
    assert not bound_front(other, drive, state, efforts, WEIGHTS, cache_dir=tmp_path).cached
    assert not bound_front(constants, drive, state, [1e-6], WEIGHTS, cache_dir=tmp_path).cached
    assert len(list(tmp_path.glob("*.npz"))) == 4
    no_cache = bound_front(constants, drive, state, efforts, WEIGHTS)
    np.testing.assert_array_equal(no_cache.loss_vib, first.loss_vib)


# the set floor ---------------------------------------------------------------------------


def test_set_floor_lies_below_the_set_points(member):
    constants, drive, state = member
    calm = PaperCircle(frequency_hz=10.0, n_rev=1, rest=0.0)  # 101 ms, N_c = 101
    members = [(constants, drive, state), (constants, _drive(constants, calm), None)]
    multipliers = np.logspace(-1, 3, 6)
    floor, fronts = bound_set(members, multipliers, WEIGHTS)
    scores = np.stack([f.loss_vib / f.loss_vib_none for f in fronts])
    np.testing.assert_allclose(floor.score, scores.mean(axis=0), rtol=1e-13)
    budgets = np.stack([f.v_rms for f in fronts])
    np.testing.assert_allclose(floor.budget, np.sqrt(np.mean(budgets**2, axis=0)), rtol=1e-13)
    assert np.all(floor.floor_at(floor.budget) <= floor.score + 1e-12)
    assert np.all(np.diff(floor.score[np.argsort(floor.budget)]) < 0)
    # the efforts are μ_k loss_vib_none,i / n_i; other efforts are refused
    n = fronts[0].n_values
    none = [f.loss_vib_none for f in fronts]
    np.testing.assert_allclose(fronts[1].efforts, set_efforts(multipliers, none, n)[1])
    with pytest.raises(ValueError, match="set multiplier"):
        set_floor([fronts[0], dataclasses.replace(fronts[1], loss_vib_none=1.0)])


# float32 ---------------------------------------------------------------------------------


def test_float32_member_agrees_with_its_rollout(qp):
    constants = model_constants(PARAMS, dtype=jnp.float32)
    motion = sample_motion(CIRCLE, PARAMS.geometry, PARAMS.dt, PARAMS.substeps, dtype=jnp.float32)
    drive = rigid_drive(motion, constants)
    model = quadratic(constants, drive, None, WEIGHTS)  # its replay check passes
    v = np.random.default_rng(3).uniform(-100, 100, size=(model.n_samples, 3, 3))
    assert _relative(model.loss_vib(v), replay_loss_vib(constants, drive, v)) < 1e-5
    # and the check refuses a wrong quadratic
    wrong = dataclasses.replace(model, constant=model.constant * 1.01)
    with pytest.raises(RuntimeError, match="disagrees with the rollout"):
        _check_against_rollout(wrong, constants, drive, None, WEIGHTS)
