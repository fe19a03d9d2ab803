"""Topic level: the arbiter's watchdogs and e-stop. The test plays the arm driver (a /joint_states publisher
it can stall), the planner and the VLA, so that each fault is provoked on purpose and timed on the wire;
one test runs the e-stop against sim_arm to see the arm really stop."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Header, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.episodes import metrics_values

ARM, ALL = robot_model.ARM_JOINTS, robot_model.ALL_JOINTS
TASK = "put the red block in the box"
PERIOD = 1.0 / 30.0          # the arbiter's control period (sim.yaml)
STALE = 0.25                 # joint_state_timeout_s (sim.yaml: this test's publisher thread stalls on a loaded machine)
Q0 = np.array([0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 0.09])


class FakeArm:
    """/joint_states at 100 Hz from the test, at ``q``; ``stall()`` stops it, ``resume()`` goes on."""

    def __init__(self, ros, q=Q0):
        self.pub = ros.publisher(topics.JOINT_STATES, JointState)
        self.ros, self.q, self.running, self.alive = ros, np.array(q, float), True, True
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while self.alive:
            if self.running:
                self.pub.publish(conversions.joint_state_msg(ALL, self.q, np.zeros(7), self.ros.now().to_msg()))
            time.sleep(0.01)

    def stall(self):
        self.running = False
        return time.monotonic()

    def resume(self):
        self.running = True

    def close(self):
        self.alive = False
        self.thread.join(1.0)


def _wire(ros):
    ros.modes = ros.subscribe(topics.MODE, String, qos="latched")
    ros.metrics = ros.subscribe(topics.METRICS, DiagnosticArray, qos="events")
    ros.diagnostics = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events")
    ros.plan_requests = ros.subscribe(topics.PLANNER_REQUEST, JointState, qos="events")
    ros.vla_requests = ros.subscribe(topics.VLA_REQUEST, Header, qos="events")
    ros.arm_commands = ros.subscribe(topics.ARM_COMMAND, JointTrajectory)
    ros.grip_commands = ros.subscribe(topics.GRIPPER_COMMAND, JointTrajectory)
    ros.plan_pub = ros.publisher(topics.PLANNER_TRAJECTORY, JointTrajectory, qos="events")
    ros.status_pub = ros.publisher(topics.PLANNER_STATUS, DiagnosticStatus, qos="events")
    ros.chunk_pub = ros.publisher(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events")
    ros.vla_status_pub = ros.publisher(topics.VLA_STATUS, DiagnosticStatus, qos="events")
    ros.task_pub = ros.publisher(topics.TASK, String, qos="latched")
    ros.estop_pub = ros.publisher(topics.ESTOP, Bool, qos="events")
    for pub in (ros.plan_pub, ros.status_pub, ros.chunk_pub, ros.vla_status_pub, ros.task_pub, ros.estop_pub):
        ros.wait_for_subscribers(pub)
    ros.modes.wait(lambda m: m.data == "idle", timeout=10)
    return ros


@pytest.fixture
def fake_arm_graph(graph):
    """The arbiter alone, with short timeouts; the test is the arm, the planner and the VLA."""
    def start(**params):
        graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 60.0, "joint_state_timeout_s": STALE,
                                       "chunk_timeout_s": 0.6,
                                       "chunk_retries": 1, "fault_probe_period_s": 0.3, "planner_timeout_s": 3.0,
                                       **params})
        ros = graph.client("test_safety")
        ros.__enter__()
        arm = FakeArm(ros)
        _wire(ros)
        opened.append((ros, arm))
        return ros, arm

    opened = []
    yield start
    for ros, arm in opened:
        arm.close()
        ros.close()


def _arbiter_value(msg, key):
    """``key`` of the arbiter's status in a /diagnostics array, or None (absent or empty)."""
    values = {kv.key: kv.value for st in msg.status if st.name == "arbiter" for kv in st.values}
    return values.get(key) or None


def is_hold(msg, q, n=6):
    return (len(msg.points) == 1 and np.allclose(msg.points[0].positions, q[:n], atol=1e-6)
            and np.allclose(msg.points[0].velocities, 0.0))


def plan_msg(request_id, q0, q1, duration=1.5):
    times = np.linspace(0.1, duration, 15)
    path = q0[:6] + (q1[:6] - q0[:6]) * (times / times[-1])[:, None]
    return conversions.trajectory_msg(ARM, times, path, frame_id=request_id)


def planner_ok(request_id):
    return DiagnosticStatus(name=request_id, values=[KeyValue(key="result", value="success")])


def chunk_msg(request_id, q, n=10):
    actions = np.repeat(np.asarray(q, float)[None, :], n, axis=0)
    return conversions.trajectory_msg(ALL, (np.arange(n) + 1) / 30.0, actions, frame_id=request_id)


def wait_until(condition, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.02)


def final_metrics(ros, timeout=10):
    return metrics_values(ros.metrics.wait(lambda m: metrics_values(m)["result"] != "running", timeout=timeout))


def test_stale_joint_states_hold_fault_then_resume(fake_arm_graph):
    ros, arm = fake_arm_graph()
    ros.task_pub.publish(String(data=TASK))
    request = ros.plan_requests.wait(timeout=5)
    ros.modes.wait(lambda m: m.data == "planner", timeout=5)
    ros.status_pub.publish(planner_ok(request.header.frame_id))
    ros.plan_pub.publish(plan_msg(request.header.frame_id, Q0, Q0 + 0.3, duration=3.0))
    ros.arm_commands.wait(lambda m: len(m.points) == 15, timeout=5)
    time.sleep(0.3)
    t_stall = arm.stall()
    # Held where the plan has the arm then (its states are stale): on the plan's line, some way along it
    # (this fake arm does not follow it; a driver's arm does)
    def on_the_plan(m):                              # every joint moved alike from Q0, as the plan moves them
        offset = np.asarray(m.points[0].positions) - Q0[:6] if len(m.points) == 1 else None
        return offset is not None and np.allclose(offset, offset[0], atol=1e-6) and is_hold(m, Q0 + offset[0])

    hold = ros.arm_commands.wait(on_the_plan, timeout=2, new=True)
    assert 0.0 < hold.points[0].positions[0] - Q0[0] < 0.3, hold.points[0].positions
    fault = ros.modes.wait(lambda m: m.data == "fault", timeout=2)
    held_after = [t for t, m in ros.arm_commands.items if m is hold][0] - t_stall
    # Within the timeout plus one control period; the rest is the wire and this test's own publisher thread (on
    # a loaded 2-core machine, tens of ms).
    print(f"/joint_states stalled -> hold on the wire: {held_after * 1e3:.0f} ms")
    assert held_after < STALE + PERIOD + 0.15, held_after
    assert fault is not None
    assert ros.plan_requests.count == 1  # nothing requested while faulted
    time.sleep(0.5)
    assert ros.plan_requests.count == 1
    # Fresh states again: the planner activity resumes with a new plan request from where the arm is.
    arm.resume()
    second = ros.plan_requests.wait(lambda m: m.header.frame_id != request.header.frame_id, timeout=3)
    ros.modes.wait(lambda m: m.data == "planner" and ros.modes.count >= 4, timeout=3)
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert values["result"] == "running" and int(values["faults"]) == 1 and int(values["recoveries"]) == 1
    assert "stale" in values["last_fault"] and float(values["time_fault_s"]) > 0.4
    assert second.header.frame_id


def test_chunk_timeout_retries_faults_and_a_probe_resumes(fake_arm_graph):
    ros, arm = fake_arm_graph(mode="vla_only")
    ros.task_pub.publish(String(data=TASK))
    first = ros.vla_requests.wait(timeout=5)
    # Nobody answers: one retry after chunk_timeout_s (hold), then fault with the reason.
    retry = ros.vla_requests.wait(lambda m: m.frame_id != first.frame_id, timeout=3)
    ros.arm_commands.wait(lambda m: is_hold(m, Q0), timeout=2)
    ros.modes.wait(lambda m: m.data == "fault", timeout=3)
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert "no chunk within" in values["last_fault"] and values["result"] == "running"
    # Probes follow; an error status to one is answered by the next probe; a valid chunk resumes.
    probe = ros.vla_requests.wait(lambda m: m.frame_id not in (first.frame_id, retry.frame_id), timeout=3)
    ros.vla_status_pub.publish(DiagnosticStatus(level=DiagnosticStatus.ERROR, hardware_id=probe.frame_id,
                                                message="stale observation"))
    probe2 = ros.vla_requests.wait(lambda m: m.frame_id != probe.frame_id, timeout=3, new=True)
    ros.arm_commands.clear()
    ros.chunk_pub.publish(chunk_msg(probe2.frame_id, Q0 + np.r_[np.full(6, 0.01), 0.0]))
    ros.modes.wait(lambda m: m.data == "vla" and ros.modes.count >= 4, timeout=3)
    forwarded = ros.arm_commands.wait(lambda m: len(m.points) == 10, timeout=3)
    assert np.allclose(forwarded.points[0].positions, Q0[:6] + 0.01)
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert int(values["recoveries"]) == 1


def test_a_fault_that_does_not_clear_ends_the_episode_with_its_record(fake_arm_graph):
    ros, arm = fake_arm_graph(fault_timeout_s=1.0)
    ros.task_pub.publish(String(data=TASK))
    ros.plan_requests.wait(timeout=5)
    arm.stall()
    ros.modes.wait(lambda m: m.data == "fault", timeout=2)
    values = final_metrics(ros)
    assert values["result"] == "fault" and "not cleared within" in values["reason"]
    assert int(values["faults"]) == 1 and ros.modes.last().data == "done"


def test_overrun_trajectory_is_stopped_and_the_vla_takes_over(fake_arm_graph):
    ros, arm = fake_arm_graph(duration_scale=1.2)
    ros.task_pub.publish(String(data=TASK))
    request = ros.plan_requests.wait(timeout=5)
    ros.status_pub.publish(planner_ok(request.header.frame_id))
    ros.plan_pub.publish(plan_msg(request.header.frame_id, Q0, Q0 + 0.3, duration=1.0))  # the fake arm never moves
    t_sent = time.monotonic()
    ros.arm_commands.wait(lambda m: len(m.points) == 15, timeout=5)
    ros.modes.wait(lambda m: m.data == "vla", timeout=4)
    elapsed = time.monotonic() - t_sent
    assert 1.2 - 0.1 < elapsed < 1.2 + 0.5, elapsed
    ros.arm_commands.wait(lambda m: is_hold(m, Q0), timeout=1)
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert int(values["planner_fallbacks"]) == 1 and "past 1.2x its duration" in values["last_switch"]


def test_bad_joint_states_are_counted_and_ignored(fake_arm_graph):
    ros, arm = fake_arm_graph()
    bad = ros.publisher(topics.JOINT_STATES, JointState)
    ros.wait_for_subscribers(bad)
    # "Out of order" is relative to the last state the arbiter took. So: the arbiter has the fake arm's states,
    # the fake arm stops, and one publisher sends, in order, a fresh state, a NaN and one 0.5 s older (CI once
    # sent the old one before the arbiter had matched the fake arm: nothing to be out of order with).
    ros.diagnostics.wait(lambda m: _arbiter_value(m, "joint_state_age_ms"), timeout=5)
    arm.stall()
    time.sleep(0.1)
    now = conversions.from_time(ros.now().to_msg())
    nan = Q0.copy()
    nan[2] = np.nan
    bad.publish(conversions.joint_state_msg(ALL, Q0, np.zeros(7), conversions.to_time(now)))
    bad.publish(conversions.joint_state_msg(ALL, nan, np.zeros(7), conversions.to_time(now)))
    bad.publish(conversions.joint_state_msg(ALL, Q0, np.zeros(7), conversions.to_time(now - 0.5)))

    def counted(m):
        # A state of the fake arm still in flight when it stopped is out of order too: at least the one sent.
        return (_arbiter_value(m, "rejected_joint_state") == "1"
                and int(_arbiter_value(m, "rejected_joint_state_out_of_order") or 0) >= 1)

    ros.diagnostics.wait(counted, timeout=5)


def test_estop_holds_within_a_period_refuses_tasks_until_reset(graph):
    graph.start("sim_arm", params={"camera_rate_hz": 0.0, "seed": 4})
    graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 60.0})
    with graph.client("test_estop") as ros:
        js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=500)
        released = ros.subscribe(topics.ESTOP, Bool, qos="events")
        _wire(ros)
        js.wait(timeout=10)
        ros.task_pub.publish(String(data=TASK))
        request = ros.plan_requests.wait(timeout=5)
        q0 = conversions.joint_positions(js.wait(timeout=2, new=True), ALL)
        goal = q0.copy()
        goal[0] += 1.0
        ros.status_pub.publish(planner_ok(request.header.frame_id))
        ros.plan_pub.publish(plan_msg(request.header.frame_id, q0, goal, duration=2.0))
        ros.arm_commands.wait(lambda m: len(m.points) == 15, timeout=5)
        time.sleep(0.8)  # mid-trajectory, joint1 moving at about 0.5 rad/s
        ros.arm_commands.clear()
        t_stop = time.monotonic()
        ros.estop_pub.publish(Bool(data=True))
        hold = ros.arm_commands.wait(lambda m: len(m.points) == 1, timeout=2)
        held_after = ros.arm_commands.items[0][0] - t_stop
        # The arbiter's own account: the e-stop's publication (its source timestamp) to the hold's publication.
        reported = ros.diagnostics.wait(lambda m: _arbiter_value(m, "estop_hold_ms"), timeout=3)
        hold_ms = float(_arbiter_value(reported, "estop_hold_ms"))
        print(f"e-stop -> hold: {hold_ms:.1f} ms in the arbiter, {held_after * 1e3:.1f} ms on the wire round trip")
        assert hold_ms < PERIOD * 1e3, hold_ms
        # The round trip adds a second DDS hop and this test's own executor (a loaded 2-core machine: tens of ms).
        assert held_after < 4 * PERIOD, held_after
        assert np.allclose(hold.points[0].velocities, 0.0)
        ros.modes.wait(lambda m: m.data == "estop", timeout=2)
        values = final_metrics(ros)
        assert values["result"] == "estop"
        time.sleep(1.0)
        later = js.wait(timeout=2, new=True)
        q_later = conversions.joint_positions(later, ALL)
        # At rest (JTC's stopped_velocity_tolerance 0.01) at the held position (the measured one at the stop:
        # back by the tracking lag, as JTC holds), far from the trajectory's goal. sim_arm holds on the e-stop
        # itself, where it measures the arm, and refuses the arbiter's holds (of a joint state a few ms older:
        # at 0.5 rad/s a few mrad apart).
        holds = [m for _, m in ros.arm_commands.items if len(m.points) == 1]
        assert all(np.allclose(m.points[0].velocities, 0.0) for m in holds)
        assert np.all(np.abs(later.velocity[:6]) < 0.01), later.velocity
        assert np.allclose(q_later[:6], holds[-1].points[0].positions, atol=0.02)
        assert q_later[0] < goal[0] - 0.3
        # No requests while e-stopped; a task is refused; `false` does not clear it.
        n_plans, n_chunks = ros.plan_requests.count, ros.vla_requests.count
        ros.estop_pub.publish(Bool(data=False))
        ros.task_pub.publish(String(data=TASK + " again"))
        time.sleep(0.5)
        assert ros.modes.last().data == "estop"
        assert (ros.plan_requests.count, ros.vla_requests.count) == (n_plans, n_chunks)
        # Only the reset clears it, and it releases the drivers' e-stops (false); then an episode runs again.
        released.clear()
        assert ros.call(topics.ESTOP_RESET, Trigger).success
        released.wait(lambda m: not m.data, timeout=2)
        wait_until(lambda: ros.modes.last().data == "idle")
        assert not ros.call(topics.ESTOP_RESET, Trigger).success
        ros.task_pub.publish(String(data=TASK))
        ros.plan_requests.wait(lambda m: m.header.frame_id != request.header.frame_id, timeout=5)
        wait_until(lambda: ros.modes.last().data == "planner")
