"""Rollouts: batching, control substeps and differentiability."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import (
    Geometry,
    PaperCircle,
    PlantParams,
    PlantState,
    model_constants,
    rigid_drive,
    rollout,
    rollout_batch,
    sample_motion,
)
from flexjax.control import ModalGains, constant_voltage, modal_feedback, no_control
from tests.flexjax._reference import rollout_jit

DURATION = 0.03  # 300 plant steps: short, but with the 1 ms start ramp inside
GEOMETRY = Geometry()
BATCH = 3


def rollout_batch_jit(constants, drive, controller, *args, in_axes=None, **kwargs):
    """`rollout_batch` under jit (controller, in_axes and the keyword arguments closed over)."""

    def run(constants, drive, *args):
        return rollout_batch(constants, drive, controller, *args, in_axes=in_axes, **kwargs)

    return jax.jit(run)(constants, drive, *args)


def _stack(trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _drive(constants, circle=None, substeps=1):
    circle = PaperCircle() if circle is None else circle
    motion = sample_motion(circle, GEOMETRY, constants.dt, substeps, duration=DURATION)
    return rigid_drive(motion, constants)


def _initial_states(seed=0, n=BATCH):
    rng = np.random.default_rng(seed)
    return [
        PlantState(
            q=jnp.asarray(rng.normal(size=(3, 5)) * 1e-6),
            q_dot=jnp.asarray(rng.normal(size=(3, 5)) * 1e-3),
        )
        for _ in range(n)
    ]


def _gains(constants, g_v=20.0, g_q=500.0):
    return ModalGains.build(constants, jnp.full((3, 3), g_q), jnp.full((3, 3), g_v))


def _assert_batch_equals_loop(batched, singles):
    """Every leaf of the batched result equals the stacked single results to ~1e−12."""
    for name in ("state", "recorded"):
        got = jax.tree.leaves(getattr(batched, name))
        want = jax.tree.leaves(_stack([getattr(s, name) for s in singles]))
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            scale = float(jnp.abs(w).max()) or 1.0
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-12 * scale)


@pytest.fixture(scope="module")
def setup():
    constants = model_constants(PlantParams())
    return constants, _drive(constants), _gains(constants)


def test_batched_initial_state_equals_loop(setup):
    """rollout_batch over B initial states equals a loop of rollout (shared drive and gains)."""
    constants, drive, gains = setup
    states = _initial_states()
    singles = [
        rollout_jit(constants, drive, modal_feedback, controller_params=gains, initial_state=s)
        for s in states
    ]
    batched = rollout_batch_jit(
        constants,
        drive,
        modal_feedback,
        controller_params=gains,
        initial_state=_stack(states),
        in_axes={"initial_state": 0},
    )
    assert batched.recorded.q.shape == (BATCH, 300, 3, 5)
    _assert_batch_equals_loop(batched, singles)


def test_batched_controller_params_equals_loop(setup):
    """rollout_batch over B sets of modal gains (different g_v, g_q) equals a loop."""
    constants, drive, _ = setup
    gains = [_gains(constants, g_v, g_q) for g_v, g_q in ((0.0, 0.0), (15.0, 200.0), (40.0, 300.0))]
    state = _initial_states(1, 1)[0]
    singles = [
        rollout_jit(constants, drive, modal_feedback, controller_params=g, initial_state=state)
        for g in gains
    ]
    batched = rollout_batch_jit(
        constants,
        drive,
        modal_feedback,
        controller_params=_stack(gains),
        initial_state=state,
        in_axes={"controller_params": 0},
    )
    _assert_batch_equals_loop(batched, singles)
    # The gains matter: the three rollouts differ.
    assert float(jnp.abs(batched.recorded.q[0] - batched.recorded.q[2]).max()) > 1e-3 * float(
        jnp.abs(batched.recorded.q).max()
    )


def test_batched_constants_equals_loop(setup):
    """rollout_batch over B plants with perturbed ω (stacked with jax.tree.map) equals a loop;
    the initial state defaults to rest for each member."""
    constants, drive, gains = setup
    plants = [constants.replace(omega=constants.omega * f) for f in (0.9, 1.0, 1.1)]
    singles = [rollout_jit(c, drive, modal_feedback, controller_params=gains) for c in plants]
    batched = rollout_batch_jit(
        _stack(plants), drive, modal_feedback, controller_params=gains, in_axes={"constants": 0}
    )
    _assert_batch_equals_loop(batched, singles)
    assert float(jnp.abs(batched.recorded.q[0] - batched.recorded.q[2]).max()) > 1e-2 * float(
        jnp.abs(batched.recorded.q).max()
    )


def test_batched_drive_equals_loop(setup):
    """rollout_batch over B trajectories (rigid_drive of circles of 5, 10, 15 mm, stacked)
    equals a loop."""
    constants, _, gains = setup
    drives = [_drive(constants, PaperCircle(radius=r)) for r in (0.005, 0.010, 0.015)]
    singles = [rollout_jit(constants, d, modal_feedback, controller_params=gains) for d in drives]
    batched = rollout_batch_jit(
        constants, _stack(drives), modal_feedback, controller_params=gains, in_axes={"drive": 0}
    )
    _assert_batch_equals_loop(batched, singles)
    # Linear plant, drive ∝ radius to first order: the 15 mm response is about 3× the 5 mm one.
    ratio = float(jnp.abs(batched.recorded.q[2]).max() / jnp.abs(batched.recorded.q[0]).max())
    assert 2.5 < ratio < 3.5


def test_batched_everything_equals_loop(setup):
    """All five inputs batched at once (plants, drives, gains, controller states, initial
    states) equal a loop over the members. The controller holds its voltage every other
    sample; its state (counter, held voltage) starts differently per member."""
    constants, _, _ = setup
    plants = [constants.replace(omega=constants.omega * f) for f in (0.95, 1.0, 1.05)]
    drives = [
        _drive(c, PaperCircle(radius=r)) for c, r in zip(plants, (0.005, 0.01, 0.012), strict=True)
    ]
    gains = [_gains(c, g_v) for c, g_v in zip(plants, (5.0, 10.0, 30.0), strict=True)]
    controller_states = [
        (jnp.asarray(count), jnp.full((3, 3), volts))
        for count, volts in ((0, 0.0), (1, 10.0), (1, -20.0))
    ]
    states = _initial_states(2)
    singles = [
        rollout_jit(c, d, HELD_TWICE, controller_params=g, controller_state=k, initial_state=s)
        for c, d, g, k, s in zip(plants, drives, gains, controller_states, states, strict=True)
    ]
    batched = rollout_batch_jit(
        _stack(plants),
        _stack(drives),
        HELD_TWICE,
        controller_params=_stack(gains),
        controller_state=_stack(controller_states),
        initial_state=_stack(states),
        in_axes={
            "constants": 0,
            "drive": 0,
            "controller_params": 0,
            "controller_state": 0,
            "initial_state": 0,
        },
    )
    _assert_batch_equals_loop(batched, singles)
    np.testing.assert_array_equal(batched.controller_state[0], [300, 301, 301])
    np.testing.assert_allclose(batched.recorded.v_act[1, 0], 10.0)  # the held start voltage


def _axes(constants, *batched):
    """in_axes of `constants` with a batch axis on the leaves `batched` only."""
    return jax.tree.map(lambda _: None, constants).replace(**{name: 0 for name in batched})


def test_batched_constants_fields_equal_loop(setup):
    """in_axes={"constants": 0 on omega and sensor_constant}: those leaves (B, ...),
    every other leaf of the constants shared, equals a loop over the plants; the initial
    state defaults to rest for each member."""
    constants, drive, gains = setup
    factors = ((0.95, 1.1), (1.0, 1.0), (1.05, 0.9))
    plants = [
        constants.replace(omega=constants.omega * f, sensor_constant=constants.sensor_constant * s)
        for f, s in factors
    ]
    singles = [rollout_jit(c, drive, modal_feedback, controller_params=gains) for c in plants]
    some = constants.replace(
        omega=jnp.stack([c.omega for c in plants]),
        sensor_constant=jnp.stack([c.sensor_constant for c in plants]),
    )
    batched = rollout_batch_jit(
        some,
        drive,
        modal_feedback,
        controller_params=gains,
        in_axes={"constants": _axes(constants, "omega", "sensor_constant")},
    )
    assert batched.recorded.q.shape == (BATCH, 300, 3, 5)
    _assert_batch_equals_loop(batched, singles)


def test_in_axes_are_checked(setup):
    """in_axes entries must be 0 or None, a prefix of the input, on an input name."""
    constants, drive, gains = setup
    with pytest.raises(ValueError, match="0 or None"):
        rollout_batch(constants, drive, no_control, in_axes={"constants": 1})
    with pytest.raises(ValueError, match="not a prefix"):
        rollout_batch(constants, drive, no_control, in_axes={"constants": (0, None)})
    with pytest.raises(ValueError, match="scalar leaf"):
        axes = _axes(constants, "omega").replace(v_saturation=0)
        rollout_batch(constants.replace(omega=constants.omega[None]), drive, no_control,
                      in_axes={"constants": axes})  # fmt: skip
    with pytest.raises(ValueError, match="nonsense"):
        rollout_batch(constants, drive, no_control, in_axes={"nonsense": 0})
    with pytest.raises(ValueError, match="batches no array"):
        rollout_batch(constants, drive, no_control, in_axes={"controller_params": 0})


def test_vmap_of_rollout_equals_rollout_batch(setup):
    """jax.vmap of rollout over initial states and gains equals rollout_batch."""
    constants, drive, _ = setup
    states = _stack(_initial_states(3))
    gains = _stack([_gains(constants, g_v) for g_v in (1.0, 10.0, 50.0)])
    vmapped = jax.jit(
        jax.vmap(
            lambda g, s: rollout(
                constants, drive, modal_feedback, controller_params=g, initial_state=s
            ),
        )
    )(gains, states)
    batched = rollout_batch_jit(
        constants,
        drive,
        modal_feedback,
        controller_params=gains,
        initial_state=states,
        in_axes={"controller_params": 0, "initial_state": 0},
    )
    for a, b in zip(
        jax.tree.leaves((vmapped.state, vmapped.recorded)),
        jax.tree.leaves((batched.state, batched.recorded)),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * (float(jnp.abs(b).max()) or 1.0))


def test_rollout_batch_rejects_bad_batch_specs(setup):
    """Unknown names, and batched inputs of different sizes, raise ValueError."""
    constants, drive, gains = setup
    with pytest.raises(ValueError, match="nonsense"):
        rollout_batch(constants, drive, no_control, in_axes={"nonsense": 0})
    states = _stack(_initial_states(4, 2))
    with pytest.raises(ValueError, match="batch size"):
        rollout_batch(
            constants,
            drive,
            modal_feedback,
            controller_params=_stack([gains] * 3),
            initial_state=states,
            in_axes={"controller_params": 0, "initial_state": 0},
        )


def _held_every(n):
    """A controller wrapper that recomputes modal_feedback every n-th sample and holds it
    in between (a zero-order hold of n plant steps, built from a substeps = 1 rollout)."""

    def controller(params, state, measurement):
        count, held = state
        fresh, _ = modal_feedback(params, None, measurement)
        v = jnp.where(count % n == 0, fresh, held)
        return v, (count + 1, v)

    return controller


HELD_TWICE = _held_every(2)


def test_substeps_hold_the_voltage_over_the_control_period():
    """control_period = 2 dt (2 plant steps per sample) equals a dt-sampled rollout whose
    controller updates every 2nd sample and holds its voltage in between."""
    params_2 = PlantParams(control_period=2e-4)
    assert params_2.substeps == 2
    constants_2 = model_constants(params_2)
    constants_1 = model_constants(PlantParams())
    drive_2 = _drive(constants_2, substeps=2)
    drive_1 = _drive(constants_1, substeps=1)
    # Same plant steps, so the same forcing (to round-off); use one drive for both runs.
    np.testing.assert_allclose(
        drive_2.dq, drive_1.dq, rtol=1e-13, atol=1e-13 * float(jnp.abs(drive_1.dq).max())
    )
    gains = _gains(constants_1, g_v=30.0, g_q=1000.0)
    state = _initial_states(5, 1)[0]
    sub = rollout_jit(
        constants_2, drive_1, modal_feedback, controller_params=gains, initial_state=state
    )
    held0 = (jnp.asarray(0), jnp.zeros((3, 3)))
    ref = rollout_jit(
        constants_1,
        drive_1,
        HELD_TWICE,
        controller_params=gains,
        controller_state=held0,
        initial_state=state,
    )
    assert sub.recorded.q.shape == (150, 3, 5)
    for name in ("q", "q_dot", "v_act", "v_sensor", "w_patch"):
        want = getattr(ref.recorded, name)[::2]
        np.testing.assert_allclose(
            getattr(sub.recorded, name), want, rtol=0, atol=1e-12 * float(jnp.abs(want).max())
        )
    np.testing.assert_allclose(
        sub.state.q, ref.state.q, rtol=0, atol=1e-12 * float(jnp.abs(ref.state.q).max())
    )
    # The hold matters: updating every plant step gives a different answer.
    every = rollout_jit(
        constants_1, drive_1, modal_feedback, controller_params=gains, initial_state=state
    )
    assert float(jnp.abs(every.state.q - sub.state.q).max()) > 1e-9 * float(
        jnp.abs(sub.state.q).max()
    )


def test_substeps_with_constant_voltage_match_single_steps():
    """Under a constant voltage the control period is irrelevant: substeps = 2 equals
    substeps = 1 at the common sample times."""
    constants_2 = model_constants(PlantParams(control_period=2e-4))
    constants_1 = model_constants(PlantParams())
    voltage = jnp.full((3, 3), 40.0)
    sub = rollout_jit(
        constants_2, _drive(constants_2, substeps=2), constant_voltage, controller_params=voltage
    )
    one = rollout_jit(constants_1, _drive(constants_1), constant_voltage, controller_params=voltage)
    np.testing.assert_allclose(
        sub.recorded.q,
        one.recorded.q[::2],
        rtol=0,
        atol=1e-12 * float(jnp.abs(one.recorded.q).max()),
    )
    np.testing.assert_allclose(
        sub.state.q, one.state.q, rtol=0, atol=1e-12 * float(jnp.abs(one.state.q).max())
    )


def test_the_cost_lives_on_the_plant_grid():
    """A period's cost is the sum over its plant steps of c · dt: a 2-substep rollout's
    costs equal the pairwise sums of the costs of a 1-substep rollout under the same held
    voltages, and they are the objective's rate at each plant step's start times dt."""
    from flexjax.objective import ObjectiveWeights, cost_rate
    from flexjax.rollout import record_trace

    weights = ObjectiveWeights(effort=0.2)
    constants_2 = model_constants(PlantParams(control_period=2e-4))
    constants_1 = model_constants(PlantParams())
    voltage = jnp.full((3, 3), 40.0)

    def both(constants, sample):
        return record_trace(constants, sample), sample.cost, sample.since_stop

    run = functools.partial(rollout_jit, controller_params=voltage, record=both, weights=weights)
    _, cost_2, _ = run(constants_2, _drive(constants_2, substeps=2), constant_voltage).recorded
    trace, cost_1, since = run(constants_1, _drive(constants_1), constant_voltage).recorded
    np.testing.assert_allclose(cost_2, cost_1.reshape(-1, 2).sum(axis=1), rtol=1e-11)
    rates = jax.vmap(lambda q, q_dot, v, t: cost_rate(weights, constants_1, q, q_dot, v, v, t))(
        trace.q, trace.q_dot, trace.v_act, since
    )
    np.testing.assert_allclose(cost_1, rates * constants_1.dt, rtol=1e-13)
    assert float(jnp.min(cost_1)) > 0


def _loss(constants, drive, gains, state, g_v):
    result = rollout(
        constants,
        drive,
        modal_feedback,
        controller_params=gains.replace(g_v=g_v),
        initial_state=state,
    )
    return jnp.sum((result.recorded.w_patch / 1e-6) ** 2)


def test_gradient_wrt_velocity_gains_matches_finite_difference(setup):
    """jax.grad of Σ w_patch² through a 300-step rollout w.r.t. g_v (3 × 3) equals central
    finite differences, entry by entry on a few entries and along a random direction."""
    constants, drive, _ = setup
    gains = _gains(constants, g_v=20.0, g_q=500.0)
    state = _initial_states(6, 1)[0]
    loss = jax.jit(functools.partial(_loss, constants, drive, gains, state))
    g_v = jnp.asarray(np.random.default_rng(7).uniform(10, 30, size=(3, 3)))
    grad = np.asarray(jax.jit(jax.grad(loss))(g_v))
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0
    h = 1e-3
    for index in ((0, 0), (1, 1), (2, 0), (0, 2)):
        e = np.zeros((3, 3))
        e[index] = h
        fd = (float(loss(g_v + e)) - float(loss(g_v - e))) / (2 * h)
        assert fd == pytest.approx(grad[index], rel=1e-6, abs=1e-9 * np.abs(grad).max())
    direction = np.random.default_rng(8).normal(size=(3, 3))
    fd = (float(loss(g_v + h * direction)) - float(loss(g_v - h * direction))) / (2 * h)
    assert fd == pytest.approx(float(np.sum(grad * direction)), rel=1e-6)
