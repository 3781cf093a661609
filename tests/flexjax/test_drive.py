"""Scenarios: sampling of the joint motion and unreachable trajectories (MODEL.md §1, §4)."""

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import Geometry, PaperCircle, PointToPoint, UnreachableError, sample_motion
from flexjax.geometry import HOME_POSE
from tests.flexjax._reference import circle_joint_motion, ik_reference

GEOMETRY = Geometry()
HOME = np.array(HOME_POSE)
MESSAGE = re.compile(
    r"t=(?P<t>[-+0-9.eE]+) s: x_p=(?P<x>[-+0-9.eE]+) m, y_p=(?P<y>[-+0-9.eE]+) m, "
    r"phi_p=(?P<phi>[-+0-9.eE]+) rad"
)


def _quintic_pose(start, end, move_time, t):
    s = np.clip(np.asarray(t, dtype=float) / move_time, 0, 1)[..., None]
    return start + (end - start) * (s**3 * (10 - 15 * s + 6 * s**2))


def _first_unreachable(poses, times):
    for t, pose in zip(times, poses, strict=True):
        rho, _, _, disc = ik_reference(pose)
        if np.any(disc < 0) or np.any(rho < 0) or np.any(rho > 0.25):
            return t
    return None


def _parse(error):
    match = MESSAGE.search(str(error))
    assert match, f"message does not name time and pose: {error}"
    return {k: float(v) for k, v in match.groupdict().items()}


@pytest.mark.parametrize(
    "end, why",
    [
        ((0.3, 0.3, math.pi / 6), "no real IK root"),
        ((-0.1, 0.0, math.pi / 6), "slider 1 past 0.25 m"),
    ],
)
def test_point_to_point_out_of_workspace_raises_naming_time_and_pose(end, why):
    """A move out of the workspace raises UnreachableError at the first unreachable sample
    (found here with NumPy IK), and the message gives that time and the pose there."""
    end = np.array(end)
    move = PointToPoint(start=jnp.asarray(HOME), end=jnp.asarray(end), move_time=0.2, rest=0.05)
    with pytest.raises(UnreachableError) as info:
        sample_motion(move, GEOMETRY, dt=1e-4, substeps=1)
    assert isinstance(info.value, ValueError)
    named = _parse(info.value)
    times = np.arange(0, 2500) * 1e-4
    expected_t = _first_unreachable(_quintic_pose(HOME, end, 0.2, times), times)
    assert expected_t is not None, why
    assert abs(named["t"] - expected_t) <= 1e-4 + 1e-9, (named, expected_t)
    expected_pose = _quintic_pose(HOME, end, 0.2, named["t"])
    np.testing.assert_allclose(
        [named["x"], named["y"], named["phi"]], expected_pose, rtol=2e-5, atol=1e-9
    )
    assert "rho" in str(info.value)


def test_stroke_violation_reports_the_slider_position():
    """Leaving the stroke [0, 0.25] m (with a real IK root) raises; the slider positions in
    the message show ρ_1 > 0.25."""
    move = PointToPoint(
        start=jnp.asarray(HOME), end=jnp.array([-0.1, 0.0, math.pi / 6]), move_time=0.2
    )
    with pytest.raises(UnreachableError) as info:
        sample_motion(move, GEOMETRY, dt=1e-4, substeps=1)
    rho_text = re.search(r"rho=\[([^\]]+)\]", str(info.value)).group(1)
    rho = np.array([float(v) for v in rho_text.split()])
    assert rho[0] > 0.25 - 1e-4


def test_large_circle_is_unreachable():
    """A paper circle of radius 0.2 m leaves the workspace: UnreachableError naming t and pose,
    where the named pose is on that circle."""
    circle = PaperCircle(radius=0.2)
    with pytest.raises(UnreachableError) as info:
        sample_motion(circle, GEOMETRY, dt=1e-4, substeps=1)
    named = _parse(info.value)
    assert 0 <= named["t"] <= circle.duration
    assert math.hypot(named["x"] - circle.center_x, named["y"] - circle.center_y) == pytest.approx(
        0.2, rel=1e-4
    )


def test_unchecked_scenario_stays_finite():
    """With check=False an unreachable trajectory gives finite values (never NaN)."""
    scenario = sample_motion(
        PaperCircle(radius=0.2), GEOMETRY, dt=1e-4, substeps=1, duration=0.05, check=False
    )
    for leaf in (scenario.nodes.rho, scenario.nodes.rho_dd, scenario.nodes.beta_dd):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_scenario_sampling_grid():
    """Samples at t = n T_c, n = 0 … N_c; nodes at the 3-point Gauss–Legendre points of
    every plant step; the motion there equals the closed form."""
    scenario = sample_motion(PaperCircle(), GEOMETRY, dt=1e-4, substeps=2, duration=0.01)
    np.testing.assert_allclose(scenario.t_samples, np.arange(51) * 2e-4, atol=1e-15)
    assert scenario.nodes.rho.shape == (100, 3, 3)
    assert scenario.mid.rho.shape == (100, 3)
    gauss = (np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)]) + 1) / 2
    node_t = (np.arange(100)[:, None] + gauss[None]) * 1e-4
    reference = circle_joint_motion(node_t.ravel())
    np.testing.assert_allclose(
        np.asarray(scenario.nodes.rho_dd).reshape(-1, 3), reference[2], rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(scenario.mid.beta_d),
        circle_joint_motion((np.arange(100) + 0.5) * 1e-4)[4],
        atol=1e-12,
    )


# --------------------------------------------------------------------------------------
# forcing, quasi-static response, preview


def test_quasi_static_response_is_the_forcing_over_omega_squared(constants, params):
    """A slow move (1 s point-to-point) is quasi-static: the plant's own response to the
    rigid forcing of the drive, integrated without control, follows q = f / ω² within
    a percent of its peak once the start transient has decayed."""
    import jax

    from flexjax.control import no_control
    from flexjax.drive import quasi_static, rigid_drive
    from flexjax.rollout import record_trace, rollout

    home = np.asarray(HOME_POSE)
    move = PointToPoint(start=jnp.asarray(home), end=jnp.asarray(home + [0.012, 0.008, 0.02]),
                        move_time=1.0, rest=0.0)  # fmt: skip
    motion = sample_motion(move, params.geometry, params.dt, params.substeps)
    drive = rigid_drive(motion, constants)
    run = jax.jit(rollout, static_argnames=("controller", "record"))
    q = np.asarray(run(constants, drive, no_control, record=record_trace).recorded.q)
    q_qs = np.asarray(quasi_static(constants, motion.samples))[:-1]  # (N_c, 3, r)
    settled = slice(q.shape[0] // 5, None)  # mode 1 decays in ~0.04 s
    for link in range(3):
        peak = np.abs(q_qs[settled, link, 0]).max()
        error = np.abs(q[settled, link, 0] - q_qs[settled, link, 0]).max()
        assert peak > 0 and error < 0.01 * peak, (link, error, peak)


def test_drive_of_node_forcing_is_rigid_drive(constants, params):
    """The env's randomised pools integrate `node_forcing` per step with `drive_of`: the
    same increments as `rigid_drive` of the whole motion."""
    from flexjax.drive import drive_of, forcing_weights, node_forcing, rigid_drive

    motion = sample_motion(PaperCircle(rest=0.01), params.geometry, params.dt, 10)
    whole = rigid_drive(motion, constants)
    nodes = node_forcing(motion, constants.guide_angle)
    rows = drive_of(nodes, constants, forcing_weights(constants))
    for a, b in zip((whole.dq, whole.dv, whole.beta_d_sq), (rows.dq, rows.dv, rows.beta_d_sq),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14 * float(jnp.abs(a).max()))


def test_preview_reads_ahead_and_holds_the_end(params):
    from flexjax.drive import commanded, preview

    motion = sample_motion(PaperCircle(rest=0.01), params.geometry, params.dt, 10)
    plan = commanded(motion)
    n = plan.rho_dd.shape[0]
    window = preview(plan, jnp.asarray(5), 3)
    np.testing.assert_array_equal(window.rho_dd, plan.rho_dd[5:9])
    end = preview(plan, jnp.asarray(n - 2), 3)
    np.testing.assert_array_equal(
        end.beta_dd, np.asarray(plan.beta_dd)[[n - 2, n - 1, n - 1, n - 1]]
    )
