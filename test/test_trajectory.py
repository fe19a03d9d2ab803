"""JointTrajectoryController semantics of core/trajectory.py."""

import numpy as np
import pytest

from skipvla_ros.core import trajectory as traj

LIMITS = traj.JointLimits.make(("a", "b"), [-1.0, -2.0], [1.0, 2.0], [1.0, 2.0])


def test_linear_interpolation_from_current_and_hold_at_end():
    t = traj.build(LIMITS, np.zeros(2), 10.0, ["a", "b"], [1.0, 2.0], [[0.5, 1.0], [0.5, 0.0]])
    assert np.allclose(t.sample(9.0), [0.0, 0.0])          # before the start: where it was
    assert np.allclose(t.sample(10.5), [0.25, 0.5])
    assert np.allclose(t.sample(11.5), [0.5, 0.5])
    assert np.allclose(t.sample(99.0), [0.5, 0.0])         # after the end: holds the last point
    assert t.end_time == pytest.approx(12.0)


def test_partial_joints_hold_the_others():
    t = traj.build(LIMITS, np.array([0.1, 0.2]), 0.0, ["b"], [1.0], [[1.0]])
    assert np.allclose(t.sample(1.0), [0.1, 1.0])


def test_cubic_with_velocities_passes_through_points():
    t = traj.build(LIMITS, np.zeros(2), 0.0, ["a", "b"], [1.0, 2.0], [[0.5, 0.5], [0.8, 0.8]],
                   velocities=[[0.5, 0.5], [0.0, 0.0]])
    assert np.allclose(t.sample(1.0), [0.5, 0.5])
    assert np.allclose(t.sample(2.0), [0.8, 0.8])


def test_point_at_time_zero_must_match_current():
    traj.build(LIMITS, np.zeros(2), 0.0, ["a", "b"], [0.0, 1.0], [[0.0, 0.0], [0.5, 0.5]])
    with pytest.raises(traj.TrajectoryRejected, match="time 0"):
        traj.build(LIMITS, np.zeros(2), 0.0, ["a", "b"], [0.0, 1.0], [[0.5, 0.0], [0.5, 0.5]])


@pytest.mark.parametrize("names,times,positions,velocities,reason", [
    (["a", "x"], [1.0], [[0.0, 0.0]], None, "unknown joint"),
    (["a", "a"], [1.0], [[0.0, 0.0]], None, "duplicate"),
    (["a", "b"], [], [], None, "no trajectory points"),
    (["a", "b"], [1.0], [[np.nan, 0.0]], None, "NaN"),
    (["a", "b"], [1.0], [[np.inf, 0.0]], None, "NaN or Inf"),
    (["a", "b"], [float("nan")], [[0.0, 0.0]], None, "NaN"),
    (["a", "b"], [1.0], [[1.5, 0.0]], None, "outside its limits"),
    (["a", "b"], [1.0, 0.5], [[0.1, 0.0], [0.2, 0.0]], None, "strictly increasing"),
    (["a", "b"], [-1.0], [[0.1, 0.0]], None, "strictly increasing"),
    (["a", "b"], [0.1], [[0.9, 0.0]], None, "velocity limit"),
    (["a", "b"], [1.0], [[0.1]], None, "do not match"),
    (["a", "b"], [1.0], [[0.1, 0.0]], [[5.0, 0.0]], "beyond its limit"),
    ([], [1.0], [[]], None, "no joint names"),
])
def test_bad_commands_are_rejected_with_a_reason(names, times, positions, velocities, reason):
    with pytest.raises(traj.TrajectoryRejected, match=reason):
        traj.build(LIMITS, np.zeros(2), 0.0, names, times, positions, velocities)



def test_a_cubic_segment_that_swings_past_a_limit_between_the_points_is_rejected():
    # Both points at joint a's upper limit, the first with a velocity out of it: the curve passes the limit.
    with pytest.raises(traj.TrajectoryRejected, match="swings to"):
        traj.build(LIMITS, np.array([1.0, 0.0]), 0.0, ["a"], [1.0, 2.0], [[1.0], [1.0]], [[0.99], [0.0]])


def test_a_rest_to_rest_segment_within_the_limit_on_average_is_accepted():
    # 0.5 rad in 0.6 s: 0.83 rad/s on average, 1.25 at its peak (the limit 1); JTC runs it, and the arbiter's
    # holds are such segments.
    traj.build(LIMITS, np.zeros(2), 0.0, ["a"], [0.6], [[0.5]], [[0.0]])


def test_a_dense_smooth_trajectory_with_its_velocities_is_accepted():
    t = np.linspace(0.01, 2.0, 200)
    q = 0.9 * np.sin(np.pi * t / 2.0) ** 2          # at rest at both ends, peak 1.41 rad/s > limit a: use b
    v = 0.9 * np.pi / 2.0 * np.sin(np.pi * t / 2.0 * 2) / 1.0
    traj.build(LIMITS, np.zeros(2), 0.0, ["b"], t, q[:, None], v[:, None])

def test_huge_command_is_rejected():
    n = 200_001
    with pytest.raises(traj.TrajectoryRejected, match="more than"):
        traj.build(LIMITS, np.zeros(2), 0.0, ["a", "b"], np.arange(1, n + 1) * 1.0, np.zeros((n, 2)))


def test_hold_stays():
    t = traj.hold(5.0, np.array([0.3, -0.2]))
    for s in (0.0, 5.0, 6.0, 100.0):
        assert np.allclose(t.sample(s), [0.3, -0.2])


def test_subset_keeps_the_limits_of_the_named_joints():
    sub = LIMITS.subset(["b"])
    assert sub.names == ("b",) and sub.lower[0] == -2.0 and sub.upper[0] == 2.0 and sub.velocity[0] == 2.0


def test_a_hair_outside_the_limits_is_clipped_not_rejected():
    t = traj.build(LIMITS, np.zeros(2), 0.0, ["a", "b"], [1.0], [[1.0 + 5e-4, 0.0]])
    assert t.sample(1.0)[0] == 1.0


def test_first_segment_checked_from_the_measured_position_when_given():
    grip = traj.JointLimits.make(("g",), [0.0], [0.09], [0.2])
    # Squeezing a 4 cm block: set-point 0, fingers at 0.04; a command to 0.04 moves nothing physically.
    with pytest.raises(traj.TrajectoryRejected, match="velocity"):
        traj.build(grip, np.zeros(1), 0.0, ["g"], [1 / 30], [[0.04]])
    t = traj.build(grip, np.zeros(1), 0.0, ["g"], [1 / 30], [[0.04]], measured=np.array([0.04]))
    assert t.sample(0.0)[0] == 0.0 and t.sample(1.0)[0] == 0.04


def test_a_squeeze_let_go_of_starts_from_the_fingers_and_one_kept_from_the_set_point():
    """Set-point 0, fingers on a 43 mm block. A release ramped from the fingers at the gripper's speed opens
    them at that speed: from the set-point, its first segment swept 0 -> 46 mm in 1/30 s and the fingers
    followed from 43 mm at 1.3 m/s. A command that keeps closing keeps the set-point (the squeeze)."""
    grip = traj.JointLimits.make(("g",), [0.0], [0.09], [0.2])
    fingers = np.array([0.043])
    times = np.arange(1, 8) / 30
    ramp = traj.rate_limit(fingers, np.full((7, 1), 0.065), np.array([0.2 / 30]))
    t = traj.build(grip, np.zeros(1), 0.0, ["g"], times, ramp, measured=fingers)
    setpoint = np.array([t.sample(x)[0] for x in np.linspace(0.0, times[-1], 200)])
    assert setpoint[0] == pytest.approx(0.043)
    assert np.max(np.diff(setpoint)) / (times[-1] / 199) <= 0.2 * 1.001
    kept = traj.build(grip, np.zeros(1), 0.0, ["g"], times, np.full((7, 1), 0.041), measured=fingers)
    assert kept.sample(0.0)[0] == 0.0 and kept.sample(1.0)[0] == pytest.approx(0.041)
    # an arm joint lagging its set-point and reversed: from where it is, not back through it
    arm = traj.build(LIMITS, np.array([0.50, 0.0]), 0.0, ["a"], [0.5], [[0.40]], measured=np.array([0.48, 0.0]))
    assert arm.sample(0.0)[0] == pytest.approx(0.48)
    ahead = traj.build(LIMITS, np.array([0.50, 0.0]), 0.0, ["a"], [0.5], [[0.60]], measured=np.array([0.48, 0.0]))
    assert ahead.sample(0.0)[0] == pytest.approx(0.50)            # on its way: from the set-point




def test_a_command_that_ended_before_its_receipt_is_rejected():
    # Stamped 5 s back (another clock), 2 s long: the set-point would be at its last point on receipt.
    with pytest.raises(traj.TrajectoryRejected, match="before it was received"):
        traj.build(LIMITS, np.zeros(2), 95.0, ["a"], [2.0], [[0.5]], now=100.0)



def test_a_command_stamped_in_the_past_starts_on_receipt_whole():
    # Stamped 1 s back, 2 s long: sampled from its stamp the set-point would jump half-way (0.25) on receipt.
    late = traj.build(LIMITS, np.zeros(2), 99.0, ["a"], [2.0], [[0.5]], now=100.0)
    assert np.allclose(late.sample(100.0), [0.0, 0.0]) and np.allclose(late.sample(101.0), [0.25, 0.0])
    assert late.end_time == pytest.approx(102.0)
    # In the future, it still waits for its stamp.
    assert traj.build(LIMITS, np.zeros(2), 103.0, ["a"], [2.0], [[0.5]], now=100.0).end_time == pytest.approx(105.0)

def test_rate_limit_turns_a_step_into_a_ramp_and_keeps_nan():
    out = traj.rate_limit(np.array([0.05]), np.array([[0.0], [0.0], [0.0], [0.0]]), np.array([0.02]))
    assert np.allclose(out[:, 0], [0.03, 0.01, 0.0, 0.0])
    assert np.isnan(traj.rate_limit(np.zeros(1), np.array([[np.nan], [0.0]]), np.array([0.1]))).all()
    out = traj.rate_limit(np.array([0.05]), np.zeros((3, 1)), np.array([0.02]), first_step=np.array([0.01]))
    assert np.allclose(out[:, 0], [0.04, 0.02, 0.0])   # a smaller first step from a start read a while ago


def test_the_drivers_estop_refuses_commands_while_on_and_counts_each_time_it_goes_on():
    estop = traj.Estop()
    estop.check()
    assert estop.set(True) is True and estop.set(True) is None       # a repeated true: no new hold
    with pytest.raises(traj.TrajectoryRejected, match="e-stop is on") as refused:
        estop.check()
    assert refused.value.kind == "estop" and estop.values() == {"estop": "on", "estops": 1}
    assert estop.set(False) is False and estop.set(False) is None
    estop.check()
    assert estop.values() == {"estop": "off", "estops": 1}
