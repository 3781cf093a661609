"""The differentiable cost rate of `flexjax.objective` against hand-computed values on
constructed states: deflection (patch centres and tip) and energy terms, phase split,
settling weight, effort, and the saturation penalty (zero below V_sat, with a nonzero
gradient above)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax.objective import ObjectiveWeights, cost_rate, voltage_rate
from tests.flexjax._reference import mode_shape, pinned_free_roots, rollout_jit

M = 3  # patches per link
R = 5  # simulated modes


def rate(weights, constants, q=None, q_dot=None, v_cmd=None, since_stop=-0.1) -> float:
    """cost_rate of the given state and command; v_act is the clipped command."""
    z = np.zeros((3, R))
    q = jnp.asarray(z if q is None else q)
    q_dot = jnp.asarray(z if q_dot is None else q_dot)
    v_cmd = jnp.zeros((3, M)) if v_cmd is None else jnp.asarray(v_cmd, dtype=float)
    v_sat = constants.v_saturation
    v_act = jnp.clip(v_cmd, -v_sat, v_sat)
    return cost_rate(weights, constants, q, q_dot, v_cmd, v_act, jnp.asarray(since_stop))


ONLY_VIBRATION = dict(effort=0.0, saturation=0.0)


def test_deflection_term_by_hand(constants, params):
    """The mean of (w / w_ref)² over the three patch centres and the tip of each link,
    with Y_j(x) of eq. (2) written out independently of flexjax.modes."""
    weights = ObjectiveWeights(**ONLY_VIBRATION)
    q = np.zeros((3, R))
    q[0, 0], q[1, 1], q[2, 4] = 2e-5, -1e-5, 3e-6
    link = params.link
    points = np.array([*params.patches.centers, link.length])  # patch centres, then the tip
    shapes = mode_shape(pinned_free_roots(R), points, link.mass, link.length)  # (m + 1, r)
    w = q @ shapes.T  # (3, m + 1)
    expected = np.mean((w / 1e-5) ** 2)
    got = rate(weights, constants, q=q)
    np.testing.assert_allclose(float(got), expected, rtol=1e-12)
    tip_share = np.sum(w[:, -1] ** 2) / np.sum(w**2)
    assert expected > 0 and tip_share > 0.1  # the tip is read, and weighs


def test_energy_term_by_hand(constants):
    weights = ObjectiveWeights(vibration="energy", energy_ref=2e-5, **ONLY_VIBRATION)
    q = np.full((3, R), 1e-6)
    q_dot = np.full((3, R), 2e-3)
    omega = np.asarray(constants.omega)
    expected = np.sum(omega**2 * q**2 + q_dot**2) / 2e-5
    got = rate(weights, constants, q=q, q_dot=q_dot)
    np.testing.assert_allclose(float(got), expected, rtol=1e-13)


@pytest.mark.parametrize(
    "since_stop, factor",
    [
        (-0.2, 2.0),  # moving: the motion weight
        (-1e-9, 2.0),
        (0.0, 3.0),  # the stop itself is residual, no settling weight yet
        (0.05, 3.0 * (1 + 0.5 * 0.5)),  # residual × (1 + settling · t / τ_s)
        (0.2, 3.0 * (1 + 0.5 * 2.0)),
    ],
)
def test_phase_split_and_settling_weight(constants, since_stop, factor):
    weights = ObjectiveWeights(
        motion=2.0, residual=3.0, settling=0.5, settling_time_s=0.1, **ONLY_VIBRATION
    )
    unit = ObjectiveWeights(motion=1.0, residual=1.0, settling=0.0, **ONLY_VIBRATION)
    q = np.zeros((3, R))
    q[1, 0] = 1e-5
    base = float(rate(unit, constants, q=q, since_stop=-1.0))
    got = float(rate(weights, constants, q=q, since_stop=since_stop))
    np.testing.assert_allclose(got, factor * base, rtol=1e-13)


def test_effort_term_by_hand(constants):
    weights = ObjectiveWeights(effort=0.1, voltage_ref_v=10.0, saturation=0.0)
    volts = np.array([[5.0, -5.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 20.0]])
    expected = 0.1 * np.mean((volts / 10.0) ** 2)
    got = rate(weights, constants, v_cmd=volts)
    np.testing.assert_allclose(float(got), expected, rtol=1e-13)


def test_saturation_penalty_only_above_v_sat(constants):
    weights = ObjectiveWeights(effort=0.0, saturation=2.0, voltage_ref_v=10.0)
    v_sat = float(constants.v_saturation)
    below = np.full((3, M), 0.99 * v_sat)
    below[0, 0] = -0.99 * v_sat
    assert float(rate(weights, constants, v_cmd=below)) == 0.0
    above = np.zeros((3, M))
    above[0, 1] = v_sat + 10.0
    above[2, 2] = -(v_sat + 20.0)
    expected = 2.0 * np.mean((np.maximum(np.abs(above) - v_sat, 0) / 10.0) ** 2)
    got = float(rate(weights, constants, v_cmd=above))
    np.testing.assert_allclose(got, expected, rtol=1e-13)


def test_saturation_penalty_gradient(constants):
    """The penalty acts on the command: above V_sat its gradient is nonzero (where the
    clipped voltage's is zero), below it is exactly zero."""
    weights = ObjectiveWeights(effort=0.0, saturation=1.0, voltage_ref_v=10.0)
    v_sat = float(constants.v_saturation)

    def cost(v_cmd):
        return rate(weights, constants, v_cmd=v_cmd)

    volts = np.zeros((3, M))
    volts[0, 0], volts[1, 1], volts[2, 2] = v_sat + 10.0, -(v_sat + 5.0), 0.5 * v_sat
    grad = np.asarray(jax.grad(cost)(jnp.asarray(volts)))
    n = 3 * M
    scale = 2 / (10.0**2 * n)
    np.testing.assert_allclose(grad[0, 0], scale * 10.0, rtol=1e-12)
    np.testing.assert_allclose(grad[1, 1], -scale * 5.0, rtol=1e-12)
    mask = np.ones((3, M), bool)
    mask[0, 0] = mask[1, 1] = False
    assert np.all(grad[mask] == 0.0)


def test_terms_add_up(constants):
    weights = ObjectiveWeights()
    q = np.zeros((3, R))
    q[0, 0] = 1e-5
    volts = np.zeros((3, M))
    volts[0, 0] = 200.0
    parts = [
        ObjectiveWeights(effort=0.0, saturation=0.0),
        ObjectiveWeights(motion=0.0, residual=0.0, saturation=0.0),
        ObjectiveWeights(motion=0.0, residual=0.0, effort=0.0),
    ]
    total = float(rate(weights, constants, q=q, v_cmd=volts))
    pieces = [float(rate(w, constants, q=q, v_cmd=volts)) for w in parts]
    assert all(p > 0 for p in pieces)
    np.testing.assert_allclose(total, sum(pieces), rtol=1e-13)


def test_vibration_only_drops_effort_and_saturation(constants):
    """`loss_vib`'s weights: the same vibration term, no voltage terms."""
    weights = ObjectiveWeights(effort=0.3, saturation=2.0)
    q = np.full((3, R), 1e-6)
    volts = np.full((3, M), 200.0)
    only = weights.vibration_only()
    assert (only.effort, only.saturation) == (0.0, 0.0) and hash(only) == hash(only)
    np.testing.assert_allclose(
        float(rate(only, constants, q=q, v_cmd=volts)),
        float(rate(weights, constants, q=q)) - float(rate(weights, constants)),
        rtol=1e-13,
    )


def test_voltage_rate_is_the_voltage_part_of_cost_rate(constants):
    """`voltage_rate` by hand (effort on V_a, saturation penalty on V_cmd beyond V_sat),
    and cost_rate = its vibration-only rate + voltage_rate, whatever the state."""
    weights = ObjectiveWeights(effort=0.3, saturation=2.0, voltage_ref_v=10.0)
    v_sat = float(constants.v_saturation)
    v_cmd = np.array([[5.0, -200.0, 0.0], [160.0, 0.0, -1.0], [0.0, 30.0, 150.0]])
    v_act = np.clip(v_cmd, -v_sat, v_sat)
    by_hand = 0.3 * np.mean((v_act / 10.0) ** 2) + 2.0 * np.mean(
        (np.maximum(np.abs(v_cmd) - v_sat, 0.0) / 10.0) ** 2
    )
    got = float(voltage_rate(weights, constants.v_saturation, jnp.asarray(v_cmd), v_act))
    np.testing.assert_allclose(got, by_hand, rtol=1e-13)
    q = np.full((3, R), 2e-6)
    full = float(rate(weights, constants, q=q, v_cmd=v_cmd, since_stop=0.03))
    vib = float(rate(weights.vibration_only(), constants, q=q, v_cmd=v_cmd, since_stop=0.03))
    np.testing.assert_allclose(full, vib + got, rtol=1e-13)
    # A lower limit (the harness's equal-voltage rows lower V_sat): more penalty.
    lower = float(voltage_rate(weights, 100.0, jnp.asarray(v_cmd), np.clip(v_cmd, -100, 100)))
    assert lower > got


def sine_voltages(amplitude, state, measurement):
    """Nine phase-shifted 40 Hz sines of `amplitude` V: beyond ±V_sat part of the time."""
    phase = 2 * jnp.pi * 40.0 * measurement.t + jnp.arange(9.0).reshape(3, 3)
    return amplitude * jnp.sin(phase), state


def _voltages_and_cost(constants, sample):
    return sample.v_cmd, sample.v_act, sample.cost


def test_full_loss_is_the_vibration_loss_plus_the_voltage_terms():
    """A kernel run with the full weights against one with `vibration_only()` plus
    voltage_rate × T_c of each period's held voltages (1 ms periods of 10 plant steps,
    saturating sines, the paper circle's start and stop): equal per period and in sum to
    round-off — what the harness does to obtain `loss` beside `loss_vib`."""
    params = fj.PlantParams.timed(5, 1e-4, 1e-3, 150.0)
    constants = fj.model_constants(params)
    trajectory = fj.PaperCircle(n_rev=1, rest=0.05)
    motion = fj.sample_motion(trajectory, params.geometry, params.dt, params.substeps)
    drive = fj.rigid_drive(motion, constants)
    weights = ObjectiveWeights(effort=0.2, saturation=3.0)
    amplitude = jnp.asarray(180.0)
    full = rollout_jit(
        constants, drive, sine_voltages, amplitude, record=_voltages_and_cost, weights=weights
    ).recorded
    vib = rollout_jit(
        constants, drive, sine_voltages, amplitude, record=_voltages_and_cost,
        weights=weights.vibration_only(),
    ).recorded  # fmt: skip
    v_cmd, v_act, cost = (np.asarray(x) for x in full)
    np.testing.assert_array_equal(np.asarray(vib[1]), v_act)  # the same run
    per_period = jax.vmap(lambda c, a: voltage_rate(weights, constants.v_saturation, c, a))(
        jnp.asarray(v_cmd), jnp.asarray(v_act)
    )
    voltage = np.asarray(per_period) * params.control_period
    assert np.abs(v_cmd).max() > 170 and np.abs(v_act).max() == 150.0  # the penalty acts
    cost_vib = np.asarray(vib[2])
    assert voltage.sum() > 0.02 * cost_vib.sum() > 0  # both parts weigh
    np.testing.assert_allclose(cost_vib + voltage, cost, rtol=1e-12, atol=0)
    assert cost_vib.sum() + voltage.sum() == pytest.approx(cost.sum(), rel=1e-13)


@pytest.mark.parametrize(
    "changes",
    [{"motion": -1.0}, {"effort": float("inf")}, {"voltage_ref_v": 0.0}, {"vibration": "rms"}],
)
def test_weights_are_validated(changes):
    with pytest.raises(ValueError):
        ObjectiveWeights(**changes)
