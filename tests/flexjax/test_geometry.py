"""3-PRR layout and inverse kinematics (MODEL.md §1)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flexjax import Geometry
from flexjax.geometry import HOME_POSE, forward_link_ends, inverse_kinematics, platform_joints
from tests.flexjax._reference import MODEL_HOME_RHO, ik_reference, layout

GEOMETRY = Geometry()


@jax.jit
def _solve(pose):
    rho, beta, margin = inverse_kinematics(pose, GEOMETRY)
    return (
        rho,
        beta,
        margin,
        forward_link_ends(rho, beta, GEOMETRY),
        platform_joints(pose, GEOMETRY),
    )


def test_guide_origins_and_angles_match_model_md():
    """A_i = (0.300, −0.1732), (0, 0.3464), (−0.300, −0.1732); α = 120°, 240°, 0°; guide i
    points from A_i towards A_{i+1}."""
    origins = np.array(GEOMETRY.guide_origins)
    np.testing.assert_allclose(origins, [[0.3, -0.1732], [0.0, 0.3464], [-0.3, -0.1732]], atol=5e-5)
    alpha = np.array(GEOMETRY.guide_angles)
    np.testing.assert_allclose(np.degrees(alpha), [120, 240, 0])
    for i in range(3):
        towards = origins[(i + 1) % 3] - origins[i]
        np.testing.assert_allclose(
            towards / np.linalg.norm(towards), [np.cos(alpha[i]), np.sin(alpha[i])], atol=1e-12
        )


def test_home_joints_face_guide_midpoints():
    """At home (0, 0, π/6) each C_i lies on the ray from the centre to the midpoint of guide i,
    at |c_i| = 0.120/√3 m."""
    joints = np.asarray(platform_joints(jnp.array(HOME_POSE), GEOMETRY))
    origins = np.array(GEOMETRY.guide_origins)
    np.testing.assert_allclose(np.linalg.norm(joints, axis=1), 0.12 / math.sqrt(3), rtol=1e-14)
    for i in range(3):
        mid = (origins[i] + origins[(i + 1) % 3]) / 2
        np.testing.assert_allclose(
            joints[i] / np.linalg.norm(joints[i]), mid / np.linalg.norm(mid), atol=1e-14
        )


def test_home_pose_slider_positions():
    """ρ_i = 0.12912 m for all three sliders at home (MODEL.md §1), equal to the NumPy IK."""
    rho, beta, margin, *_ = _solve(jnp.array(HOME_POSE))
    np.testing.assert_allclose(rho, MODEL_HOME_RHO, atol=5e-6)
    ref_rho, ref_beta, _, _ = ik_reference(HOME_POSE)
    np.testing.assert_allclose(rho, ref_rho, rtol=1e-14)
    np.testing.assert_allclose(beta, ref_beta, atol=1e-14)
    assert np.all(np.asarray(margin) > 0)


poses = st.tuples(
    st.floats(-0.03, 0.03),
    st.floats(-0.03, 0.03),
    st.floats(math.pi / 6 - 0.15, math.pi / 6 + 0.15),
)


@settings(max_examples=60, deadline=None)
@given(poses)
def test_ik_closes_the_loop(pose):
    """For reachable poses: B_i + L(cos β_i, sin β_i) = C_i, |C_i − B_i| = L, ρ in the stroke,
    and the root is the one nearer A_i (the smaller of the two real roots of the quadratic)."""
    rho, beta, margin, ends, joints = (np.asarray(a) for a in _solve(jnp.array(pose)))
    _, _, other_root, disc = ik_reference(pose)
    assert np.all(disc > 0)
    assert np.all(margin > 0)
    np.testing.assert_allclose(ends, joints, atol=1e-14)
    origins, directions, _, _ = layout()
    sliders = origins + rho[:, None] * directions
    np.testing.assert_allclose(np.linalg.norm(joints - sliders, axis=1), 0.2, rtol=1e-13)
    assert np.all((rho >= 0) & (rho <= 0.25))
    assert np.all(np.abs(rho) <= np.abs(other_root))
    # The quadratic ρ² − 2bρ + c has two roots; the other one also closes the loop.
    far_sliders = origins + other_root[:, None] * directions
    np.testing.assert_allclose(np.linalg.norm(joints - far_sliders, axis=1), 0.2, rtol=1e-12)


def test_ik_vmaps_over_poses():
    """IK is pure JAX: vmapped over a batch it equals the NumPy reference pose by pose."""
    rng = np.random.default_rng(0)
    batch = np.column_stack(
        [rng.uniform(-0.02, 0.02, 32), rng.uniform(-0.02, 0.02, 32), rng.uniform(0.4, 0.6, 32)]
    )
    rho, beta, _ = jax.vmap(lambda p: inverse_kinematics(p, GEOMETRY))(jnp.asarray(batch))
    for k, pose in enumerate(batch):
        ref_rho, ref_beta, _, _ = ik_reference(pose)
        np.testing.assert_allclose(rho[k], ref_rho, rtol=1e-13)
        np.testing.assert_allclose(np.cos(beta[k] - ref_beta), 1.0, atol=1e-14)


def test_unreachable_pose_gives_negative_margin_and_finite_values():
    """A pose with no real root: finite ρ, β (never NaN), negative margin, finite gradient."""
    pose = jnp.array([0.3, 0.3, math.pi / 6])
    _, _, _, disc = ik_reference(np.asarray(pose))
    assert np.any(disc < 0)
    rho, beta, margin, *_ = _solve(pose)
    assert np.all(np.isfinite(rho)) and np.all(np.isfinite(beta))
    assert np.any(np.asarray(margin) < 0)
    grad = jax.jacfwd(lambda p: inverse_kinematics(p, GEOMETRY)[0])(pose)
    assert np.all(np.isfinite(grad))


def test_stroke_violation_gives_negative_margin():
    """(−0.1, 0, π/6) has a real root for link 1 but ρ_1 ≈ 0.289 m > 0.25 m: margin < 0."""
    pose = (-0.1, 0.0, math.pi / 6)
    ref_rho, _, _, disc = ik_reference(pose)
    assert disc[0] > 0 and ref_rho[0] > 0.25
    _, _, margin, *_ = _solve(jnp.array(pose))
    np.testing.assert_allclose(margin[0], 0.25 - ref_rho[0], rtol=1e-12)
