"""Trajectories and their joint motion (MODEL.md §1–2)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import Geometry, PaperCircle, PointToPoint, RandomSmooth
from flexjax.geometry import HOME_POSE
from flexjax.kinematics import joint_motion
from tests.flexjax._reference import circle_joint_motion, circle_time_scaling, ik_reference

GEOMETRY = Geometry()
HOME = jnp.array(HOME_POSE)
FIELDS = ("rho", "rho_d", "rho_dd", "beta", "beta_d", "beta_dd")


@jax.jit
def _pose_derivatives(trajectory, t):
    """p(t), ṗ(t), p̈(t) by forward-mode differentiation (one compilation per family)."""
    velocity = jax.jacfwd(trajectory.pose)
    return trajectory.pose(t), velocity(t), jax.jacfwd(velocity)(t)


def _motion(trajectory, times):
    return joint_motion(trajectory, GEOMETRY, jnp.asarray(times, dtype=jnp.float64))


def _assert_derivatives_match_finite_differences(trajectory, times, h):
    """ρ̇, ρ̈, β̇, β̈ against central differences of ρ and β (first and second)."""
    times = np.asarray(times)
    centre = _motion(trajectory, times)
    plus = _motion(trajectory, times + h)
    minus = _motion(trajectory, times - h)
    for name in ("rho", "beta"):
        value = np.asarray(getattr(centre, name))
        up, down = np.asarray(getattr(plus, name)), np.asarray(getattr(minus, name))
        first = (up - down) / (2 * h)
        second = (up - 2 * value + down) / h**2
        exact_d = np.asarray(getattr(centre, name + "_d"))
        exact_dd = np.asarray(getattr(centre, name + "_dd"))
        np.testing.assert_allclose(
            first, exact_d, rtol=0, atol=1e-6 * np.abs(exact_d).max() + 1e-12, err_msg=name
        )
        np.testing.assert_allclose(
            second, exact_dd, rtol=0, atol=1e-4 * np.abs(exact_dd).max() + 1e-9, err_msg=name
        )


def test_circle_joint_motion_matches_closed_form():
    """joint_motion of the paper circle equals the closed-form implicit differentiation of
    the loop closure, over the ramps, the cruise, the knots and the rest."""
    circle = PaperCircle()
    t = np.concatenate(
        [np.linspace(0, 2e-3, 41), np.linspace(0.0, 1.3, 131), [1e-3, 0.999, 1.0, 1.001, 1.0005]]
    )
    motion = _motion(circle, t)
    reference = circle_joint_motion(t)
    for name, ref in zip(FIELDS, reference, strict=True):
        value = np.asarray(getattr(motion, name))
        if name == "beta":
            np.testing.assert_allclose(np.cos(value - ref), 1.0, atol=1e-14)
        else:
            np.testing.assert_allclose(
                value, ref, rtol=0, atol=1e-10 * np.abs(ref).max() + 1e-14, err_msg=name
            )


@pytest.mark.parametrize(
    "times, h",
    [
        (np.array([0.2e-3, 0.5e-3, 0.8e-3]), 2e-7),  # inside the 1 ms start ramp
        (np.array([0.1, 0.3333, 0.61, 0.9]), 1e-5),  # cruise
        (np.array([1.0002, 1.0007]), 2e-7),  # inside the stop ramp
    ],
)
def test_circle_derivatives_match_finite_differences(times, h):
    """JAX derivatives of the paper circle equal central differences away from the knots."""
    _assert_derivatives_match_finite_differences(PaperCircle(), times, h)


def test_point_to_point_derivatives_match_finite_differences():
    """Quintic point-to-point move: JAX derivatives equal central differences."""
    move = PointToPoint(
        start=HOME, end=HOME + jnp.array([0.01, -0.015, 0.05]), move_time=0.2, delay=0.05
    )
    _assert_derivatives_match_finite_differences(move, np.array([0.07, 0.12, 0.16, 0.24]), 1e-5)


def test_random_smooth_derivatives_match_finite_differences():
    """Random smooth trajectory: JAX derivatives equal central differences (window and cruise)."""
    trajectory = RandomSmooth.sample(jax.random.PRNGKey(3))
    _assert_derivatives_match_finite_differences(
        trajectory, np.array([0.02, 0.3, 0.71, 0.97]), 1e-5
    )


@pytest.mark.parametrize("t_ramp", [1e-3, 1e-2])
def test_time_scaling_derivatives_at_knots(t_ramp):
    """At the knots t = 0, t_r, t_stop − t_r, t_stop (and inside the pieces) τ, τ̇, τ̈ from
    JAX equal the closed form; both one-sided limits agree there, so any averaging artefact
    (jnp.clip gives 0.5 of a one-sided derivative) would show."""
    circle = PaperCircle(t_ramp=t_ramp)
    t_stop = circle.motion_time
    knots = [0.0, t_ramp, t_stop - t_ramp, t_stop]
    inside = [0.3 * t_ramp, 0.5, t_stop - 0.4 * t_ramp, t_stop + 0.1]
    tau = circle.time_scaling
    tau_d = jax.grad(tau)
    tau_dd = jax.grad(tau_d)
    for t in knots + inside:
        ref_tau, ref_d, ref_dd = (float(v) for v in circle_time_scaling(t, t_ramp, 5.0, 5))
        t_arr = jnp.asarray(t, dtype=jnp.float64)
        assert float(tau(t_arr)) == pytest.approx(ref_tau, abs=1e-13)
        assert float(tau_d(t_arr)) == pytest.approx(ref_d, abs=1e-12), t
        assert float(tau_dd(t_arr)) == pytest.approx(ref_dd, abs=1e-9 / t_ramp), t
    # One-sided limits at the knots, from the pieces on each side.
    eps = 1e-9 * t_ramp
    for t in knots[1:]:
        left = circle_time_scaling(t - eps, t_ramp, 5.0, 5)
        right = circle_time_scaling(t + eps, t_ramp, 5.0, 5)
        at = (float(tau_d(jnp.float64(t))), float(tau_dd(jnp.float64(t))))
        assert (
            at[0]
            == pytest.approx(float(left[1]), abs=1e-7)
            == pytest.approx(float(right[1]), abs=1e-7)
        )
        assert abs(at[1] - float(right[2])) < 1e-6 / t_ramp
        assert abs(at[1] - float(left[2])) < 1e-6 / t_ramp
    # The knot values themselves: τ̇ = 1, 1, 0 and τ̈ = 0 (not 0.5 of anything).
    assert [float(tau_d(jnp.float64(t))) for t in knots] == pytest.approx(
        [0.0, 1.0, 1.0, 0.0], abs=1e-12
    )
    assert [float(tau_dd(jnp.float64(t))) for t in knots] == pytest.approx(
        [0, 0, 0, 0], abs=1e-9 / t_ramp
    )


def test_circle_rho_dd_at_knots_is_continuous():
    """ρ̈ from joint_motion at the ramp knots equals its value just beside them (no jump)."""
    circle = PaperCircle()
    for knot in (circle.t_ramp, circle.motion_time - circle.t_ramp, circle.motion_time):
        motion = _motion(circle, np.array([knot - 1e-9, knot, knot + 1e-9]))
        rho_dd = np.asarray(motion.rho_dd)
        np.testing.assert_allclose(rho_dd[1], rho_dd[0], atol=1e-3)
        np.testing.assert_allclose(rho_dd[1], rho_dd[2], atol=1e-3)


def test_circle_makes_exactly_n_revolutions_then_rests():
    """The unwrapped angle around the centre grows by exactly 2π n_rev; after motion_time
    the pose is constant and ρ̇ = ρ̈ = β̇ = β̈ = 0."""
    for n_rev in (1, 5):
        circle = PaperCircle(n_rev=n_rev)
        t = np.linspace(0, circle.motion_time, 20001)
        pose = np.asarray(jax.vmap(circle.pose)(jnp.asarray(t)))
        angle = np.unwrap(np.arctan2(pose[:, 1] - circle.center_y, pose[:, 0] - circle.center_x))
        assert angle[-1] - angle[0] == pytest.approx(2 * math.pi * n_rev, abs=1e-9)
        np.testing.assert_allclose(np.hypot(pose[:, 0] + 0.01, pose[:, 1]), 0.01, rtol=1e-12)
        np.testing.assert_allclose(pose[:, 2], math.pi / 6)
        after = np.linspace(circle.motion_time, circle.duration, 50)
        motion = _motion(circle, after)
        np.testing.assert_allclose(
            np.asarray(motion.pose), np.broadcast_to(pose[0], (50, 3)), atol=1e-15
        )
        for name in ("rho_d", "rho_dd", "beta_d", "beta_dd"):
            np.testing.assert_allclose(np.asarray(getattr(motion, name)), 0.0, atol=1e-12)
    assert PaperCircle().motion_time == pytest.approx(1.001)
    assert PaperCircle().duration == pytest.approx(1.301)


def test_circle_slider_acceleration_peaks():
    """max |ρ̈| ≈ 690 m/s² during the 1 ms ramp and ≈ 12 m/s² in steady motion (MODEL.md §2)."""
    circle = PaperCircle()
    ramp = np.asarray(_motion(circle, np.arange(0, 2001) * 1e-6).rho_dd)
    steady = np.asarray(_motion(circle, np.linspace(0.01, 0.99, 9801)).rho_dd)
    assert np.abs(ramp).max() == pytest.approx(690, rel=0.05)
    assert np.abs(steady).max() == pytest.approx(12, rel=0.05)


def test_point_to_point_rests_at_its_poses():
    """PointToPoint sits at `start` until `delay`, reaches `end` at motion_time, at rest
    (velocity and acceleration zero) at both ends; halfway it is at the mean pose, moving at
    the quintic's peak speed 1.875 Δ/T."""
    start = HOME
    end = HOME + jnp.array([0.012, 0.008, -0.04])
    move = PointToPoint(start=start, end=end, move_time=0.2, rest=0.1, delay=0.05)
    for t in (0.0, 0.03, 0.05):
        np.testing.assert_allclose(move.pose(jnp.float64(t)), start, atol=1e-15)
    for t in (0.25, 0.3, 0.35):
        np.testing.assert_allclose(move.pose(jnp.float64(t)), end, atol=1e-15)
    for t in (0.0, 0.05, 0.25, 0.3):
        _, velocity, acceleration = _pose_derivatives(move, jnp.float64(t))
        np.testing.assert_allclose(velocity, 0.0, atol=1e-12)
        np.testing.assert_allclose(acceleration, 0.0, atol=1e-10)
    pose, velocity, _ = _pose_derivatives(move, jnp.float64(0.15))
    np.testing.assert_allclose(pose, (start + end) / 2, atol=1e-15)
    np.testing.assert_allclose(velocity, 1.875 * (end - start) / 0.2, rtol=1e-12)
    assert move.duration == pytest.approx(0.35)


def test_random_smooth_is_deterministic_and_starts_and_ends_at_home():
    """sample(key) is a pure function of the key; each sample starts and ends at home at
    rest, stays in its box and is reachable everywhere (NumPy IK, real roots, stroke)."""
    first = RandomSmooth.sample(jax.random.PRNGKey(7))
    again = RandomSmooth.sample(jax.random.PRNGKey(7))
    other = RandomSmooth.sample(jax.random.PRNGKey(8))
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(first.amplitude, other.amplitude)
    t_grid = np.linspace(0, 1.3, 2601)
    for seed in range(6):
        trajectory = RandomSmooth.sample(jax.random.PRNGKey(seed))
        for t in (0.0, trajectory.motion_time, trajectory.duration):
            pose, velocity, acceleration = _pose_derivatives(trajectory, jnp.float64(t))
            np.testing.assert_allclose(pose, HOME, atol=1e-15)
            np.testing.assert_allclose(velocity, 0.0, atol=1e-12)
            np.testing.assert_allclose(acceleration, 0.0, atol=1e-9)
        pose = np.asarray(jax.vmap(trajectory.pose)(jnp.asarray(t_grid)))
        offset = np.abs(pose - np.asarray(HOME))
        assert (
            offset[:, :2].max() <= 0.015 + 1e-15 and offset[:, 2].max() <= math.radians(3) + 1e-15
        )
        for p in pose[::10]:
            rho, _, _, disc = ik_reference(p)
            assert np.all(disc > 0) and np.all((rho > 0) & (rho < 0.25))
        assert np.all(np.asarray(_motion(trajectory, t_grid).margin) > 0)


# --------------------------------------------------------------------------------------
# the sampler of training, validation and test sets


def test_sampler_is_seeded_per_split_and_of_one_length():
    from flexjax.trajectories import describe_trajectory, sample_trajectories

    a = sample_trajectories("train", 7, 10, 1.3)
    b = sample_trajectories("train", 7, 10, 1.3)
    c = sample_trajectories("train", 8, 10, 1.3)
    d = sample_trajectories("test", 7, 10, 1.3)
    assert len(a) == 10 and {type(t).__name__ for t in a} == {
        "PaperCircle", "RandomSmooth", "PointToPoint",
    }  # fmt: skip
    assert all(math.isclose(t.duration, 1.3, abs_tol=1e-9) for t in a)
    described = [describe_trajectory(t) for t in a]
    assert described == [describe_trajectory(t) for t in b]
    assert described != [describe_trajectory(t) for t in c]
    # The same seed in another split draws other trajectories, family by family.
    other = [describe_trajectory(t) for t in d]
    assert all(x != y for x, y in zip(described, other, strict=True))


def test_splits_are_disjoint_by_content_and_never_hold_the_paper_circle():
    from flexjax.trajectories import (
        SPLITS,
        check_disjoint,
        sample_trajectories,
        trajectory_hash,
    )

    sets = {split: sample_trajectories(split, 0, 24, 1.301) for split in SPLITS}
    hashes = check_disjoint(sets)
    every = [h for split in SPLITS for h in hashes[split]]
    assert len(set(every)) == len(every)
    paper = trajectory_hash(PaperCircle())
    assert paper not in every
    # A trajectory in two sets is named, whatever object it is.
    clone = PaperCircle(radius=float(sets["train"][0].radius), center_x=sets["train"][0].center_x,
                        center_y=sets["train"][0].center_y, frequency_hz=sets["train"][0].frequency_hz,
                        n_rev=sets["train"][0].n_rev, t_ramp=sets["train"][0].t_ramp,
                        rest=sets["train"][0].rest)  # fmt: skip
    with pytest.raises(
        ValueError, match="trajectory 1 of set 'test' is trajectory 0 of set 'train'"
    ):
        check_disjoint({"train": sets["train"], "test": [sets["test"][0], clone]})


def test_content_hash_sees_motion_not_objects():
    from flexjax.trajectories import trajectory_hash

    assert trajectory_hash(PaperCircle()) == trajectory_hash(PaperCircle())
    assert trajectory_hash(PaperCircle()) != trajectory_hash(PaperCircle(radius=0.0100001))
    assert trajectory_hash(PaperCircle()) != trajectory_hash(PaperCircle(rest=0.31))


def test_single_family_mix_and_bad_splits():
    from flexjax.trajectories import TrajectoryMix, sample_trajectories

    smooth = sample_trajectories("test", 0, 3, 1.301, TrajectoryMix.only("random_smooth"))
    assert all(isinstance(t, RandomSmooth) and math.isclose(t.motion_time, 1.001) for t in smooth)
    moves = sample_trajectories(
        "test", 0, 3, 0.5,
        TrajectoryMix.only("point_to_point", rest_s=0.3, p2p_move_s=(0.2, 0.2)),
    )  # fmt: skip
    assert all(isinstance(t, PointToPoint) and t.move_time == 0.2 and t.delay == 0 for t in moves)
    with pytest.raises(ValueError, match="unknown split"):
        sample_trajectories("held-out", 0, 3, 1.3)
    with pytest.raises(ValueError, match="leaves no motion"):
        sample_trajectories("train", 0, 3, 0.2)
