"""Unit: the arbiter's state machine (skipvla_ros.core.arbitration) on a fake clock, with its outputs recorded:
Eq. 10's hand-overs, the planner fallback, the watchdogs and their recovery, the chunk retries, holds, the
e-stop, latency hiding. The topic-level tests (test_arbiter, test_e2e, test_fault_injection) run the node."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from skipvla_ros.core import arbitration as arb
from skipvla_ros.core import robot_model
from skipvla_ros.core import trajectory as traj
from skipvla_ros.core.episode import DONE, ESTOP, FAULT, IDLE, PLANNER, VLA
from skipvla_ros.core.robot_model import ALL_JOINTS, ARM_JOINTS
from skipvla_ros.nodes.arbiter import ArbiterParams

Q0 = np.array([0.0, 0.8, 0.8, 0.0, 0.0, 0.0, 0.09])      # gripper open
Q_HOVER = np.array([0.3, 1.0, 0.9, 0.0, 0.0, 0.0, 0.09])


class Recorder:
    """arb.Outputs, recorded."""

    def __init__(self):
        self.modes, self.arm, self.gripper, self.plans, self.chunks, self.ended, self.logs = [], [], [], [], [], 0, []
        self.plan_setpoints: list[float | None] = []   # the gripper set-point each plan request carried
        self.unread: list[str] = []                   # request topics without a reader

    def publish_mode(self, mode):
        self.modes.append(mode)

    def command_arm(self, names, times, positions, velocities=None):
        self.arm.append((list(names), np.asarray(times, float), np.asarray(positions, float)))

    def command_gripper(self, times, openings, velocities=None):
        self.gripper.append((np.asarray(times, float), np.asarray(openings, float)))

    def request_plan(self, plan_id, gripper_setpoint):
        self.plans.append(plan_id)
        self.plan_setpoints.append(gripper_setpoint)

    def request_chunk(self, chunk_id, not_before):
        self.chunks.append((chunk_id, not_before))

    def episode_ended(self):
        self.ended += 1

    def unheard(self):
        return list(self.unread)

    def log(self, level, text, throttle_s=0.0):
        self.logs.append((level, text))


class Rig:
    """The state machine with a clock the test moves and a joint state it sets."""

    def __init__(self, **overrides):
        self.t = 100.0
        self.out = Recorder()
        self.p = dataclasses.replace(ArbiterParams(), **overrides)
        self.core = arb.Arbitration(self.p, self.out, lambda: self.t)
        self.q = Q0.copy()

    def step(self, seconds: float = 1 / 30, moving: float = 0.0):
        """``seconds`` pass with fresh joint states (arm speed ``moving``), one tick at the end."""
        self.t += seconds
        self.core.joint_state(self.q.copy(), self.t, np.full(6, moving))
        self.core.tick()

    def plan(self, q_goal=Q_HOVER, duration=2.0):
        times = np.linspace(0.0, duration, 11)[1:]
        positions = [list(self.q[:6] + (q_goal[:6] - self.q[:6]) * s / duration) for s in times]
        self.core.plan(self.core.plan_id, arb.Trajectory(list(ARM_JOINTS), times, positions))

    def chunk(self, grip_to=None, arm_delta=0.0, names=ALL_JOINTS, points=30):
        """A chunk from the measured joints: the arm moving by ``arm_delta`` per step, the gripper to ``grip_to``."""
        rows = []
        for i in range(1, points + 1):
            row = self.q.copy()
            row[:6] += arm_delta * i
            if grip_to is not None:
                row[6] = grip_to
            rows.append([row[ALL_JOINTS.index(n)] if n in ALL_JOINTS else 0.0 for n in names])
        times = np.arange(1, points + 1) / 30.0
        self.core.chunk(self.core.chunk_id, arb.Trajectory(list(names), times, rows))

    def settle_and_request(self):
        """VLA mode: ticks until the chunk request goes out (the arm at rest)."""
        sent = len(self.out.chunks)
        for _ in range(200):
            self.step()
            if len(self.out.chunks) > sent:
                return self.out.chunks[-1]
        raise AssertionError("no chunk request")


def ready_rig(**overrides) -> Rig:
    """A rig whose state machine has its first joint state."""
    rig = Rig(**overrides)
    rig.core.joint_state(rig.q.copy(), rig.t)
    return rig


@pytest.fixture
def rig():
    return ready_rig()


def test_planner_to_vla_at_the_hover_and_back_on_a_gripper_toggle(rig):
    assert rig.core.start_episode("put the red block in the box") == 1
    assert rig.core.mode == PLANNER and len(rig.out.plans) == 1
    rig.plan()
    names, _, positions = rig.out.arm[-1]
    assert names == list(ARM_JOINTS) and np.allclose(positions[-1], Q_HOVER[:6])
    rig.step()
    assert rig.core.mode == PLANNER                  # not there yet
    rig.t, rig.q = rig.core.plan_end, Q_HOVER.copy()  # its end, no tick before (latency hiding: its own tests)
    rig.step()
    assert rig.core.mode == VLA                      # within eps_d of the trajectory's end
    chunk_id, not_before = rig.settle_and_request()
    assert not_before == pytest.approx(rig.t)        # an observation taken once the arm rests
    rig.chunk(grip_to=0.0)
    _, steps, arm = rig.out.arm[-1]
    assert len(steps) == rig.p.n_action_steps and np.allclose(arm, Q_HOVER[:6])
    _, openings = rig.out.gripper[-1]
    assert openings[-1, 0] < openings[0, 0]          # closing, as a ramp
    moves = np.abs(np.diff(np.concatenate([[rig.q[6]], openings[:, 0]])))
    assert moves[0] == pytest.approx(arb.GRIPPER_FIRST_STEP * moves[1])   # the first from an older reading
    rig.q[6] = 0.02                                  # the gripper closed: g_s != g_{s-1}
    rig.step()
    assert rig.core.mode == PLANNER and len(rig.out.plans) == 2
    rig.core.set_success(True)
    rig.step()
    assert rig.core.mode == DONE and rig.core.episode.result == "success" and rig.out.ended == 1
    metrics = rig.core.metrics()
    assert metrics["switches"] == 2 and metrics["planner_calls"] == 2 and metrics["vla_chunk_queries"] == 1


def test_vla_only_never_asks_the_planner():
    rig = ready_rig(mode="vla_only")
    rig.core.start_episode("task")
    assert rig.core.mode == VLA
    rig.settle_and_request()
    rig.chunk(grip_to=0.0)
    rig.q[6] = 0.02
    for _ in range(5):
        rig.step()
    assert rig.core.mode == VLA and rig.out.plans == []


@pytest.mark.parametrize("failure", ["status", "superseded", "timeout", "out_of_limits"])
def test_a_failed_transit_falls_back_to_the_vla(rig, failure):
    rig.core.start_episode("task")
    if failure == "status":
        rig.core.plan_status(rig.core.plan_id, {"result": "no_target"}, False, "no box matches")
    elif failure == "superseded":      # another sender's request came after it: the planner serves the newest
        rig.core.plan_status(rig.core.plan_id, {"result": "superseded"}, False, "superseded by other-1")
    elif failure == "timeout":
        rig.step(rig.p.planner_timeout_s + 0.1)
    else:
        bad = Q_HOVER.copy()
        bad[0] = 9.0                                 # past joint1's limit
        arm_commands = len(rig.out.arm)
        rig.plan(q_goal=bad)
        assert len(rig.out.arm) == arm_commands      # nothing forwarded
        assert rig.core.rejected["plan"] == 1
    assert rig.core.mode == VLA and rig.core.episode.planner_fallbacks == 1
    rig.settle_and_request()                         # the VLA takes the transit


def test_stale_joint_states_hold_and_fault_then_fresh_ones_resume_the_activity(rig):
    rig.core.start_episode("task")
    rig.plan()
    rig.t += 2 * rig.p.joint_state_timeout_s        # no joint states meanwhile
    rig.core.tick()                                  # a late tick defers once (a starved process) ...
    rig.t += 1 / 30
    on_plan = rig.core._arm_setpoint(rig.t)
    rig.core.tick()                                  # ... the next one decides
    assert rig.core.mode == FAULT and "stale" in rig.core.episode.last_fault
    _, _, positions = rig.out.arm[-1]
    assert np.allclose(positions, [on_plan])         # held where the plan has the arm now
    plans = len(rig.out.plans)
    rig.step()
    assert rig.core.mode == PLANNER and len(rig.out.plans) == plans + 1   # a new plan from where the arm is
    assert rig.core.episode.faults == 1 and rig.core.episode.recoveries == 1


def test_a_fault_on_stale_joint_states_holds_where_the_command_has_the_arm_not_where_it_was_measured(rig):
    rig.core.start_episode("task")
    rig.plan(duration=2.0)
    for _ in range(15):                              # 0.5 s of the transit, the arm on it
        rig.q[:6] = rig.core._arm_setpoint(rig.t + 1 / 30)
        rig.step()
    measured = rig.q[:6].copy()
    rig.t += rig.p.joint_state_timeout_s + 0.05      # no states since
    rig.core.tick()                                  # a late tick defers once (a starved process)
    rig.t += 1 / 30
    setpoint = rig.core._arm_setpoint(rig.t)
    rig.core.tick()
    assert rig.core.mode == FAULT
    _, times, positions = rig.out.arm[-1]
    assert np.allclose(positions[-1], setpoint) and not np.allclose(positions[-1], measured, atol=1e-3)
    traj.build(rig.core.arm_limits, setpoint, 0.0, ARM_JOINTS, times, positions)   # the drivers accept it


def test_a_fault_on_stale_states_that_ends_the_episode_holds_on_the_command_too():
    rig = ready_rig(fault_timeout_s=0.5)
    rig.core.start_episode("task")
    rig.plan(duration=2.0)
    rig.t += 0.3
    rig.core.tick()
    rig.t += 1 / 30
    rig.core.tick()
    assert rig.core.mode == FAULT
    rig.t += 0.6                                     # never fresh again: the episode ends with a last hold
    setpoint = rig.core._arm_setpoint(rig.t)
    rig.core.tick()
    assert rig.core.episode.result == "fault"
    assert np.allclose(rig.out.arm[-1][2][-1], setpoint)


def test_states_measured_long_ago_are_stale_though_just_received():
    rig = Rig()                                      # a driver whose clock is 2 s behind this one's
    rig.core.start_episode("task")
    for _ in range(4):
        rig.t += 1 / 30
        rig.core.joint_state(rig.q.copy(), rig.t - 2.0)
        rig.core.tick()
    assert rig.core.mode == FAULT and "delivered late, or the driver's clock is behind" in rig.core.episode.last_fault



def test_a_state_from_long_ago_is_not_taken_for_a_restarted_driver(rig):
    # A jump back of more than a second is a restarted source only if the state is fresh: an old one (a
    # second publisher, a late delivery) taken would make the next hold drive the arm to where it was then.
    rig.core.start_episode("task")
    rig.step()
    rig.core.joint_state(rig.q + np.array([0.25, 0, 0, 0, 0, 0, 0]), rig.t - 1.5)
    assert rig.core.rejected["joint_state_out_of_order"] == 1 and np.allclose(rig.core.q, rig.q)
    rig.core.hold()
    _, _, positions = rig.out.arm[-1]
    assert np.allclose(positions, [rig.q[:6]])


def test_a_restarted_driver_whose_clock_went_back_is_followed(rig):
    rig.step()
    rig.t -= 5.0                                     # a simulator restarted: this clock went back with it
    rig.step()
    assert rig.core.rejected["joint_state_out_of_order"] == 0 and rig.core.q_stamp == pytest.approx(rig.t)


def test_a_state_stamped_ahead_of_the_clock_does_not_reject_the_good_ones_after_it(rig):
    rig.core.start_episode("task")
    rig.plan()
    rig.step()
    rig.core.joint_state(rig.q.copy(), rig.t + 0.8)  # one bad stamp
    for _ in range(10):
        rig.step()
    assert rig.core.rejected["joint_state_out_of_order"] == 0 and rig.core.mode == PLANNER


def test_a_success_published_again_and_again_settles_from_the_first(rig):
    rig = ready_rig(success_settle_s=0.5)
    rig.core.start_episode("task")
    rig.plan()
    for _ in range(30):                              # 1 s of a success source at 30 Hz
        rig.core.set_success(True)
        rig.step()
        if rig.core.mode == DONE:
            break
    assert rig.core.episode.result == "success" and rig.core.episode.end - rig.core.episode.start < 0.6


@pytest.mark.parametrize("value", ["nan", "inf", "-5"])
def test_status_times_that_are_no_times_leave_the_metrics_finite(rig, value):
    rig.core.start_episode("task")
    rig.core.plan_status(rig.core.plan_id, {"result": "success", "total_ms": value}, False, "")
    rig.core.vla_status("x", True, "", {"compute_ms": value, "emulated_wait_ms": "1.0"})
    assert rig.core.rejected["planner_status"] == 1 and rig.core.rejected["vla_status"] == 1
    assert all(np.isfinite(v) for v in (rig.core.episode.planner_compute_ms, rig.core.episode.vla_compute_s,
                                          rig.core.episode.vla_wait_s))


def test_request_ids_differ_between_arbiter_processes():
    a, b = ready_rig(), ready_rig()
    a.core.start_episode("task")
    b.core.start_episode("task")
    assert a.core.plan_id != b.core.plan_id          # a restarted arbiter's plan-1-1 is not its predecessor's

def test_chunks_that_fail_are_retried_then_fault_and_a_probe_answered_resumes():
    rig = ready_rig(mode="vla_only", chunk_retries=1)
    rig.core.start_episode("task")
    for _ in range(2):
        rig.settle_and_request()
        rig.core.vla_status(rig.core.chunk_id, False, "policy raised", {})
        rig.step()
    assert rig.core.mode == FAULT and "policy raised, after 2 requests" in rig.core.episode.last_fault
    rig.step(rig.p.fault_probe_period_s)
    assert rig.core.chunk_id is not None            # the probe, of an observation at or after it
    assert rig.out.chunks[-1] == (rig.core.chunk_id, rig.core.now())
    rig.chunk(arm_delta=0.001)
    assert rig.core.mode == VLA and rig.core.episode.recoveries == 1
    _, steps, _ = rig.out.arm[-1]
    assert len(steps) == rig.p.n_action_steps        # the probe's chunk is executed



def test_retries_and_a_pending_error_do_not_pass_into_the_next_request_or_episode():
    rig = ready_rig(mode="vla_only", chunk_retries=1)
    rig.core.start_episode("task")
    rig.settle_and_request()
    rig.core.vla_status(rig.core.chunk_id, False, "policy raised", {})
    rig.step()                                       # retry 1 of 1
    rig.settle_and_request()
    rig.core.vla_status(rig.core.chunk_id, False, "policy raised", {})
    rig.core.start_episode("task")                   # a new episode before the tick saw the error
    rig.settle_and_request()
    rig.step()
    assert rig.core.mode == VLA and rig.core.chunk_id is not None   # the old error did not fail the new request
    rig.core.vla_status(rig.core.chunk_id, False, "policy raised", {})
    rig.step()
    assert rig.core.mode == VLA and rig.core.chunk_retry == 1       # a retry, not a fault: its count started over


def test_a_chunk_asked_for_early_times_out_from_the_arrival_not_the_request():
    # Latency hiding asks one VLA latency before the trajectory ends; the VLA answers for an observation at
    # its end, so the timeout (and the latency measured) count from there.
    rig = ready_rig(vla_latency_prior_s=3.0, chunk_timeout_s=5.0)
    rig.core.start_episode("task")
    rig.plan(duration=4.0)
    end = rig.core.plan_end
    while not rig.out.chunks:
        rig.step()
    assert end - rig.t > 2.5
    rig.q = Q_HOVER.copy()
    while rig.t < end + 4.0:                         # 4 s past the arrival: 7 s after the request
        rig.step()
    assert rig.core.mode == VLA and len(rig.out.chunks) == 1 and rig.core.chunk_retry == 0
    rig.chunk()
    assert rig.core.vla_latency_s == pytest.approx(4.0, abs=0.05)

def test_a_fault_that_does_not_clear_ends_the_episode():
    rig = ready_rig(mode="vla_only", chunk_retries=0, fault_timeout_s=2.0)
    rig.core.start_episode("task")
    rig.settle_and_request()
    rig.step(rig.p.chunk_timeout_s + 0.1)
    assert rig.core.mode == FAULT
    for _ in range(3):
        rig.step(1.0)
    assert rig.core.mode == DONE and rig.core.episode.result == "fault"


@pytest.mark.parametrize("bad", ["unknown_joint", "nan", "too_fast", "unreadable"])
def test_a_bad_chunk_is_never_forwarded(bad):
    rig = ready_rig(mode="vla_only")
    rig.core.start_episode("task")
    rig.settle_and_request()
    arm_commands = len(rig.out.arm)
    if bad == "unknown_joint":
        rig.chunk(names=ARM_JOINTS + ("elbow",))
    elif bad == "nan":
        rig.chunk(arm_delta=float("nan"))
    elif bad == "too_fast":
        rig.chunk(arm_delta=0.5)                     # 15 rad/s
    else:
        rig.core.chunk(rig.core.chunk_id, ValueError("a point's positions do not match the 7 joint names"))
    forwarded = rig.out.arm[arm_commands:]
    assert all(len(times) == 1 and np.allclose(pos, [Q0[:6]]) for _, times, pos in forwarded)   # holds only
    assert rig.core.rejected["chunk"] == 1 and rig.core.chunk_error


def test_a_chunk_that_starts_where_the_arm_no_longer_is_is_asked_for_again():
    rig = ready_rig(mode="vla_only")
    rig.core.start_episode("task")
    rig.settle_and_request()
    stale_start = rig.q.copy()
    rig.q[:6] += 0.3                                 # the arm moved since the observation
    rig.core.joint_state(rig.q.copy(), rig.t)
    rows = [list(stale_start + 0.001 * i) for i in range(1, 26)]
    rig.core.chunk(rig.core.chunk_id, arb.Trajectory(list(ALL_JOINTS), np.arange(1, 26) / 30.0, rows))
    assert rig.core.episode.chunks_out_of_reach == 1 and rig.core.chunk_retry == 0
    rig.settle_and_request()                         # a new request, no failure counted


def test_a_gripper_target_beyond_its_travel_is_its_end_not_a_rejected_chunk():
    rig = ready_rig(mode="vla_only")
    rig.core.start_episode("task")
    for grip_to in (-0.005, 0.2):                    # a policy's "closed" below 0, "open" beyond the travel
        rig.settle_and_request()
        rig.chunk(grip_to=grip_to)
        _, openings = rig.out.gripper[-1]
        assert rig.core.rejected.get("chunk", 0) == 0 and rig.core.mode == VLA
        assert rig.core.grip_limits.lower[0] <= openings.min() and openings.max() <= rig.core.grip_limits.upper[0]
        rig.t += 2.0


def test_a_chunk_at_another_control_rate_is_rejected_with_the_reason():
    rig = ready_rig(mode="vla_only")
    rig.core.start_episode("task")
    rig.settle_and_request()
    rows = [list(rig.q)] * 30
    rig.core.chunk(rig.core.chunk_id, arb.Trajectory(list(ALL_JOINTS), np.arange(1, 31) / 15.0, rows))   # 15 Hz
    assert rig.core.rejected["chunk"] == 1 and "control_rate_hz" in rig.core.last_rejection
    rig.core.chunk_id, rig.core.chunk_error = None, None
    rig.settle_and_request()
    rig.core.chunk(rig.core.chunk_id, arb.Trajectory(list(ALL_JOINTS), np.array([0.1]), rows[:1]))  # one point
    assert rig.core.rejected["chunk"] == 2
    assert all(len(times) == 1 for _, times, _ in rig.out.arm)   # holds only: nothing run at twice its speed


def test_the_arm_speed_of_states_without_stamps_or_velocities_is_from_their_receipt():
    rig = Rig()
    rig.core.joint_state(rig.q.copy(), 0.0)
    rig.t += 0.05
    q = rig.q.copy()
    q[0] += 0.1
    rig.core.joint_state(q, 0.0)
    assert rig.core.speed == pytest.approx(2.0)


def test_a_settle_wait_left_from_before_does_not_skip_the_next_one():
    rig = ready_rig(mode="vla_only")
    rig.core.settle_since = rig.t - 10.0             # left by an episode that ended while the arm settled
    rig.core.start_episode("task")
    sent = len(rig.out.chunks)
    for _ in range(5):
        rig.step(moving=1.0)                         # the arm still moving: no observation of it asked for
    assert len(rig.out.chunks) == sent


def test_a_short_trajectory_is_overdue_only_some_time_after_its_end(rig):
    rig.core.start_episode("task")
    rig.plan(duration=0.15)
    for _ in range(9):                               # 0.3 s: 1.2x its duration long past, the arm lagging
        rig.step()
    assert rig.core.mode == PLANNER
    for _ in range(6):
        rig.step()
    assert rig.core.mode == VLA and rig.core.episode.planner_fallbacks == 1


def test_planner_times_count_for_this_episode_s_own_requests_only(rig):
    rig.core.start_episode("task")
    rig.core.plan_status("plan-7-3-beef", {"total_ms": "12.5"}, False, "")     # another arbiter's
    rig.core.plan_status(rig.core.plan_id, {"total_ms": "4.0"}, False, "")
    rig.core.set_success(True)
    while rig.core.mode != DONE:
        rig.step()
    rig.core.plan_status(rig.core.plan_id or "plan-1-1-" + rig.core.tag, {"total_ms": "9.0"}, False, "")  # late
    assert rig.core.episode.planner_compute_ms == pytest.approx(4.0)
    rig.core.start_episode("task")
    first = rig.core.plan_id
    rig.core.start_episode("another task")           # the one before aborted, its plan still computing
    rig.core.plan_status(first, {"total_ms": "7.0"}, False, "")
    assert rig.core.episode.planner_compute_ms == 0.0


def chunk_at_the_hover(rig, grip_to: float) -> None:
    """An episode planned to the hover, then in VLA mode with a chunk that drives the gripper to ``grip_to``."""
    rig.core.start_episode("task")
    rig.plan()
    rig.q = Q_HOVER.copy()
    rig.step()
    rig.settle_and_request()
    rig.chunk(grip_to=grip_to)


def squeeze_a_block(rig):
    """An episode in VLA mode whose chunk closed the gripper: the ramp to 0 done, fingers on a block at 30 mm."""
    chunk_at_the_hover(rig, 0.0)
    rig.t += 1.0
    rig.q[6] = 0.03


def test_a_hold_keeps_a_squeezing_gripper_at_its_set_point(rig):
    squeeze_a_block(rig)
    rig.core.hold()
    times, openings = rig.out.gripper[-1]
    assert openings[-1, 0] == pytest.approx(0.0)     # not the measured 30 mm: that would drop the block
    # and no faster than a driver accepts from where the fingers are (sim_arm and yam_driver check that)
    traj.build(rig.core.grip_limits, [0.0], 0.0, [robot_model.GRIPPER_JOINT], times, openings, measured=[0.03])


def test_a_grasp_a_chunk_left_short_of_the_block_is_closed_at_the_hand_over(rig):
    chunk_at_the_hover(rig, 0.046)                   # the chunk ends mid-close, above a 40 mm block
    rig.q[6] = 0.046                                 # closed by the hysteresis (< 50 mm), not on the block
    rig.step()
    assert rig.core.mode == PLANNER
    times, openings = rig.out.gripper[-1]
    assert openings[-1, 0] == pytest.approx(rig.core.grip_limits.lower[0])
    traj.build(rig.core.grip_limits, [0.046], 0.0, [robot_model.GRIPPER_JOINT], times, openings)  # drivers accept it
    rig.core.hold()                                  # a hold in the transit keeps squeezing
    assert rig.out.gripper[-1][1][-1, 0] == pytest.approx(rig.core.grip_limits.lower[0])


def follow_the_gripper(rig, ticks: int, stop_at: float = 0.0, lag_s: float = 0.0) -> None:
    """``ticks`` control periods in which the fingers follow the last gripper command ``lag_s`` late, stopped
    by an object at ``stop_at`` (opening) on their way in."""
    for _ in range(ticks):
        start, times, openings = rig.core.grip_command
        t = rig.t + 1 / 30 - lag_s - start
        if t >= times[0] - 1 / 30:        # before it: where the fingers were
            rig.q[6] = max(stop_at, float(np.interp(t, times, openings)))
        rig.step()


def test_a_grasp_of_an_object_wider_than_close_below_toggles_once_the_fingers_squeeze_it():
    """A 70 mm object (or a block turned onto an edge) stops the fingers above gripper_close_below: they read
    closed once they rest short of the set-point (0.2 s), and open again once they open by gripper_squeeze_m."""
    rig = ready_rig()
    chunk_at_the_hover(rig, 0.0)
    follow_the_gripper(rig, 9, stop_at=0.07)         # 0.3 s: at 70 mm after 3 ticks, at rest 0.2 s
    assert rig.core.mode == VLA
    follow_the_gripper(rig, 3, stop_at=0.07)
    assert rig.core.mode == PLANNER
    assert any("gripper closed (opening 70 mm, squeezing)" in text for _, text in rig.out.logs), rig.out.logs
    assert rig.out.gripper[-1][1][-1, 0] == pytest.approx(rig.core.grip_limits.lower[0])   # a grasp: held closed
    # the plan request says so: the planner reads the fingers 70 mm above it as holding the object
    assert rig.out.plan_setpoints[0] is None
    assert rig.out.plan_setpoints[-1] == pytest.approx(rig.core.grip_limits.lower[0])
    rig.plan()
    rig.t = rig.core.plan_end
    follow_the_gripper(rig, 1, stop_at=0.07)         # the transit: squeezing on, still closed
    assert rig.core.mode == VLA
    rig.settle_and_request()
    rig.chunk(grip_to=0.09)                          # the place: the fingers let go
    follow_the_gripper(rig, 10, stop_at=0.07)
    assert rig.core.mode == PLANNER
    assert any("gripper opened" in text for _, text in rig.out.logs)
    assert rig.out.plan_setpoints[-1] == pytest.approx(0.09, abs=0.002)   # open: at the fingers, not below


def squeezed_at_the_place_hover(rig, width: float) -> None:
    """A grasp of a ``width`` wide object read by the squeeze rule, the transit, and VLA mode at the place."""
    chunk_at_the_hover(rig, 0.0)
    follow_the_gripper(rig, 15, stop_at=width)
    assert rig.core.mode == PLANNER
    rig.plan()
    rig.t = rig.core.plan_end
    follow_the_gripper(rig, 1, stop_at=width)
    assert rig.core.mode == VLA
    rig.settle_and_request()


def test_a_release_that_opens_the_fingers_by_less_than_the_margin_is_read():
    rig = ready_rig()
    squeezed_at_the_place_hover(rig, 0.062)
    rig.chunk(grip_to=0.065)                         # the stand-in's release opening: 3 mm wider
    follow_the_gripper(rig, 10, stop_at=0.062)
    assert rig.core.mode == PLANNER and any("gripper opened" in text for _, text in rig.out.logs)


def test_a_block_turning_in_a_squeezing_grasp_is_no_release():
    rig = ready_rig()
    squeezed_at_the_place_hover(rig, 0.058)
    rig.chunk(grip_to=0.0)                           # held closed while the block turns onto an edge
    for opening in np.linspace(0.058, 0.066, 8):
        rig.q[6] = opening
        rig.step()
    follow_the_gripper(rig, 10, stop_at=0.066)
    assert rig.core.mode == VLA and not any("gripper opened" in text for _, text in rig.out.logs)


@pytest.mark.parametrize("lag_s", [0.0, 0.15])
def test_fingers_that_follow_a_close_late_are_no_squeeze(lag_s):
    """Fingers that follow a close late (a gripper's response) rest short of its set-point at first."""
    rig = ready_rig()
    chunk_at_the_hover(rig, 0.0)
    follow_the_gripper(rig, 30, stop_at=0.04, lag_s=lag_s)
    assert rig.core.mode == PLANNER
    closed = [text for _, text in rig.out.logs if "gripper closed" in text]
    assert len(closed) == 1 and "opening 4" in closed[0] and "squeezing" not in closed[0], closed


def test_without_the_squeeze_rule_a_wide_object_is_no_grasp():
    rig = ready_rig(gripper_squeeze_m=0.0)
    chunk_at_the_hover(rig, 0.0)
    follow_the_gripper(rig, 30, stop_at=0.07)
    assert rig.core.mode == VLA


def test_height_mode_a_place_ended_while_the_fingers_open_leaves_them_open():
    """The height rule ends a place once the end-effector is above the block put down, while the fingers
    open: under gripper_open_above they still read closed, and closing them at the hand-over took the block
    along on the transit (seen on `stack`, off the tower)."""
    rig = ready_rig(mode="height")
    rig.core.start_episode("stack")
    rig.plan()
    rig.q = Q_HOVER.copy()
    rig.q[6] = 0.03                                  # a block held at the hover, 1 cm under the end-effector
    block = rig.core.kinematics.fk(rig.q[:6])[0] - [0.0, 0.0, 0.01]
    rig.core.objects = {"red_block/0": tuple(block)}
    rig.step()
    assert rig.core.mode == VLA
    rig.settle_and_request()                         # the skill: a place
    rig.chunk(grip_to=0.065)
    sent = len(rig.out.gripper)
    rig.q[6] = 0.05                                  # opening, "closed" by the hysteresis
    rig.core.objects = {"red_block/0": tuple(block - [0.0, 0.0, 0.04])}
    for _ in range(5):                               # the place ended; the fingers rest (release_still_s)
        rig.step()
    assert rig.core.mode == PLANNER
    assert all(openings[-1, 0] >= 0.05 for _, openings in rig.out.gripper[sent:]), rig.out.gripper[sent:]


def test_height_mode_objects_of_a_frame_before_the_episode_are_the_last_layouts():
    """At an episode's start the height rule's objects are gone; those of a frame taken before the start (the
    last layout's, the reset moved them since) are dropped, the next ones kept."""
    rig = ready_rig(mode="height")
    rig.core.set_objects({"red_block/0": (0.3, 0.0, 0.02)}, rig.t)
    assert rig.core.objects == {"red_block/0": (0.3, 0.0, 0.02)}        # between episodes: kept
    rig.t += 1.0
    rig.core.start_episode("stack")
    assert rig.core.objects is None
    rig.core.set_objects({"red_block/0": (0.3, 0.0, 0.02)}, rig.t - 0.1)
    assert rig.core.objects is None
    rig.core.set_objects({"red_block/1": (0.2, 0.1, 0.02)}, rig.t)
    assert rig.core.objects == {"red_block/1": (0.2, 0.1, 0.02)}
    rig.core.set_objects({"red_block/2": (0.2, 0.1, 0.02)}, 0.0)         # unstamped: taken now
    assert rig.core.objects == {"red_block/2": (0.2, 0.1, 0.02)}
    assert not any(level == "warn" for level, _ in rig.out.logs)
    rig.t += 2.0                                                           # still before the start, 2 s in
    rig.core.set_objects({"red_block/0": (0.3, 0.0, 0.02)}, rig.t - 3.0)
    assert rig.core.objects == {"red_block/2": (0.2, 0.1, 0.02)}
    assert any(level == "warn" and "before the episode's start" in text for level, text in rig.out.logs)


def place_opening(rig):
    """A grasp, the transit, and a place whose chunk opens the gripper: VLA mode, the fingers on the block."""
    chunk_at_the_hover(rig, 0.0)
    rig.q[6] = 0.04
    rig.step()
    assert rig.core.mode == PLANNER                  # the grasp ended
    rig.plan()
    rig.t = rig.core.plan_end
    rig.step()
    assert rig.core.mode == VLA
    rig.settle_and_request()
    rig.chunk(grip_to=0.065)


def test_the_hand_over_after_a_place_waits_for_the_fingers_to_rest(rig):
    """Read open at 60 mm, the fingers still opening: the plan waits until they rest (its transit starts from
    their final opening; a last place's success comes with the release), the VLA's chunk running on."""
    place_opening(rig)
    plans, chunks, arm = len(rig.out.plans), len(rig.out.chunks), len(rig.out.arm)
    for opening in (0.05, 0.055, 0.061, 0.063, 0.065):   # toggled open at 61 mm
        rig.q[6] = opening
        rig.step()
    ticks = 0
    while rig.core.mode == VLA and ticks < 30:
        rig.step()
        ticks += 1
    assert rig.core.mode == PLANNER and len(rig.out.plans) == plans + 1
    assert 2 <= ticks <= 4                           # release_still_s (0.1 s) at rest at 65 mm
    assert len(rig.out.chunks) == chunks and len(rig.out.arm) == arm + 1   # the chunk ran on; then a hold
    assert "gripper opened (opening 61 mm); fingers at rest at 65 mm" in rig.out.logs[-1][1]


def test_fingers_that_do_not_come_to_rest_hand_over_after_release_wait_s():
    rig = ready_rig(release_wait_s=0.5)
    place_opening(rig)
    rig.q[6] = 0.061
    rig.step()
    for _ in range(14):                              # 1.5 mm a tick: never at rest
        rig.q[6] += 0.0015
        rig.step()
        assert rig.core.mode == VLA
    for _ in range(2):
        rig.q[6] += 0.0015
        rig.step()
    assert rig.core.mode == PLANNER
    assert any("release_wait_s" in text for _, text in rig.out.logs)


def test_a_last_place_succeeds_while_the_fingers_come_to_rest(rig):
    place_opening(rig)
    rig.q[6] = 0.061
    rig.step()
    rig.core.set_success(True)
    rig.step()
    assert rig.core.mode == DONE and rig.out.modes[-2:] == [VLA, DONE]


def test_a_fault_while_the_fingers_come_to_rest_resumes_with_the_transit(rig):
    place_opening(rig)
    rig.q[6] = 0.061
    rig.step()
    rig.t += 2 * rig.p.joint_state_timeout_s        # no joint states meanwhile
    rig.core.tick()
    rig.t += 1 / 30
    rig.core.tick()
    assert rig.core.mode == FAULT
    plans = len(rig.out.plans)
    rig.step()
    assert rig.core.mode == PLANNER and len(rig.out.plans) == plans + 1


def test_a_hold_in_the_next_episode_does_not_close_the_gripper_to_the_last_ones_squeeze(rig):
    squeeze_a_block(rig)                             # when the episode ends
    rig.core.end_by_operator(True)
    rig.q = Q0.copy()                                # the scene reset: fingers open
    rig.core.joint_state(rig.q.copy(), rig.t)
    rig.core.start_episode("next")
    rig.core.hold()
    assert rig.out.gripper[-1][1][-1, 0] == pytest.approx(Q0[6])


def test_the_estop_ends_the_episode_and_refuses_tasks_until_reset(rig):
    rig.core.start_episode("task")
    rig.core.hold()
    rig.core.estop(held_ms=1.5)
    assert rig.core.mode == ESTOP and rig.core.episode.result == "estop" and rig.core.estop_hold_ms == 1.5
    assert rig.core.start_episode("another") is None
    rig.step()
    assert rig.core.mode == ESTOP
    assert rig.core.estop_reset() and rig.core.mode == IDLE and not rig.core.estop_reset()
    assert rig.core.start_episode("another") == 2


def test_a_task_before_the_first_joint_state_waits_for_it():
    rig = Rig()
    assert rig.core.start_episode("task") == 1 and rig.core.episode is None
    rig.step()
    assert rig.core.episode is not None and rig.core.mode == PLANNER


def test_a_task_before_its_requests_have_readers_waits_for_them_then_starts_all_the_same():
    # Seen: an arbiter started beside a running graph published its first plan request before discovery had
    # matched the planner; it was lost, and the transit fell back to the VLA after planner_timeout_s.
    rig = ready_rig(start_wait_s=2.0)
    rig.out.unread = ["/skipvla/planner/request"]
    rig.core.start_episode("task")
    rig.step()
    assert rig.core.episode is None and not rig.out.plans
    rig.out.unread = []
    rig.step()
    assert rig.core.mode == PLANNER and len(rig.out.plans) == 1
    rig.out.unread = ["/skipvla/vla/request"]         # a VLA node that never comes: started after the wait
    rig.core.start_episode("next task")
    for _ in range(int(2.0 * 30)):
        rig.step()
    assert rig.core.episode.number == 1
    rig.step()
    assert rig.core.episode.number == 2 and any("started without a reader of /skipvla/vla/request" in text
                                                 for _, text in rig.out.logs)


@pytest.mark.parametrize("latency", ["measured", "prior"])
def test_latency_hiding_asks_for_the_first_chunk_before_the_arrival_and_executes_it_there(latency):
    rig = ready_rig(vla_latency_prior_s=0.5 if latency == "prior" else 0.0)  # prior: the first skill after a start
    if latency == "measured":
        rig.core.vla_latency_s = 0.5                 # as measured on an earlier chunk
    rig.core.start_episode("task")
    rig.plan(duration=1.0)
    end = rig.core.plan_end
    while not rig.out.chunks:
        rig.step()
    chunk_id, not_before = rig.out.chunks[-1]
    assert rig.core.mode == PLANNER and not_before == pytest.approx(end) and end - rig.t < 0.5
    rig.q = Q_HOVER.copy()
    rig.chunk(grip_to=0.0)                           # arrives in planner mode: kept
    arm_commands = len(rig.out.arm)
    rig.step()                                       # at the hover: executed on the switch, no new request
    assert rig.core.mode == VLA and len(rig.out.arm) == arm_commands + 1 and rig.out.chunks[-1][0] == chunk_id


def test_without_a_latency_the_first_chunk_is_not_asked_for_while_the_trajectory_runs():
    rig = ready_rig(vla_latency_prior_s=0.0)
    rig.core.start_episode("task")
    rig.plan(duration=1.0)
    while rig.t + 1 / 30 < rig.core.plan_end:
        rig.step()
        assert not rig.out.chunks, f"asked for {rig.core.plan_end - rig.t:.2f} s before the trajectory's end"
    for _ in range(3):                               # its time up, the arm still short of eps_d (tracking lag)
        rig.step()
    assert rig.core.mode == PLANNER and not rig.out.chunks   # no observation of the arm still moving asked for
    rig.q = Q_HOVER.copy()
    while not rig.out.chunks:
        rig.step()
    assert rig.core.mode == VLA, "asked for on the arrival, in VLA mode"


@pytest.mark.parametrize("hiding", [True, False])
def test_an_arrival_before_the_trajectory_moved_waits_for_its_end(hiding):
    # The trajectory starts within eps_d of its end (the hover above where the arm is, at another wrist yaw):
    # the arm at rest before it moves is no observation to start the chunk from (seen on `stack` in height
    # mode: such chunks came back out of reach, one after the arbiter's start check passed it).
    rig = ready_rig(latency_hiding=hiding, vla_latency_prior_s=0.3)
    rig.core.start_episode("task")
    rig.plan(q_goal=rig.q + np.array([0, 0, 0, 0, 0, 1.5, 0]), duration=1.0)
    end = rig.core.plan_end
    rig.step()
    assert rig.core.mode == VLA                      # the wrist's yaw does not move the TCP
    while rig.t + 1 / 30 < end - 0.3:
        rig.step()
        assert not rig.out.chunks, f"asked for {end - rig.t:.2f} s before the trajectory's end"
    chunk_id, not_before = rig.settle_and_request()
    if hiding:
        assert not_before == pytest.approx(end) and rig.t < end   # asked for early, observed at the end
    else:
        assert rig.t >= end and not_before == pytest.approx(rig.t)


def test_bad_params_are_refused():
    with pytest.raises(ValueError, match="gripper_close_below"):
        Rig(gripper_close_below=0.08, gripper_open_above=0.07)
