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
