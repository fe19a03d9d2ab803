"""Topic level: the arbiter (Eq. 10) against sim_arm, with this test playing the planner and the VLA so that
each switch is provoked on purpose and observed on the wire."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Header, String
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import Kinematics, top_down_quat
from skipvla_ros.episodes import metrics_values

ARM, ALL = robot_model.ARM_JOINTS, robot_model.ALL_JOINTS


@pytest.fixture
def wired(graph):
    graph.start("sim_arm", params={"camera_rate_hz": 0.0, "seed": 4})
    graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 60.0})
    with graph.client("test_arbiter") as ros:
        ros.js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=50)
        ros.modes = ros.subscribe(topics.MODE, String, qos="latched")
        ros.metrics = ros.subscribe(topics.METRICS, DiagnosticArray, qos="events")
        ros.plan_requests = ros.subscribe(topics.PLANNER_REQUEST, JointState, qos="events")
        ros.vla_requests = ros.subscribe(topics.VLA_REQUEST, Header, qos="events")
        ros.arm_commands = ros.subscribe(topics.ARM_COMMAND, JointTrajectory)
        ros.plan_pub = ros.publisher(topics.PLANNER_TRAJECTORY, JointTrajectory, qos="events")
        ros.status_pub = ros.publisher(topics.PLANNER_STATUS, DiagnosticStatus, qos="events")
        ros.chunk_pub = ros.publisher(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events")
        ros.task_pub = ros.publisher(topics.TASK, String, qos="latched")
        for pub in (ros.plan_pub, ros.status_pub, ros.chunk_pub, ros.task_pub):
            ros.wait_for_subscribers(pub)
        ros.js.wait(timeout=10)
        ros.modes.wait(lambda m: m.data == "idle", timeout=10)
        yield ros


def q_now(ros):
    return conversions.joint_positions(ros.js.wait(timeout=2, new=True), ALL)


def status(request_id, result, message="", level=DiagnosticStatus.OK):
    return DiagnosticStatus(name=request_id, level=level, message=message,
                            values=[KeyValue(key="result", value=result), KeyValue(key="total_ms", value="5.0")])


def play_planner(ros, request, hover):
    """Answer a plan request with a 1.5 s straight-in-joints trajectory to a top-down pose at ``hover``;
    returns the goal joints."""
    q0 = q_now(ros)
    goal = Kinematics().ik(np.asarray(hover, float), top_down_quat(0.0), seeds=[q0[:6]])
    times = np.linspace(0.1, 1.5, 15)
    path = q0[:6] + (goal - q0[:6]) * (times / times[-1])[:, None]
    ros.status_pub.publish(status(request.header.frame_id, "success"))
    ros.plan_pub.publish(conversions.trajectory_msg(ARM, times, path, frame_id=request.header.frame_id))
    forwarded = ros.arm_commands.wait(lambda m: len(m.points) == 15 and np.allclose(m.points[-1].positions, goal),
                                      timeout=5)
    assert forwarded is not None
    return goal


def play_vla(ros, chunk_request, arm, grip_to):
    """Answer a chunk request: 30 actions holding ``arm`` while the gripper moves to ``grip_to``."""
    q = q_now(ros)
    actions = np.repeat(np.r_[arm, q[6]][None, :], 30, axis=0)
    actions[:, 6] = np.linspace(q[6], grip_to, 30)
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(30) + 1) / 30.0, actions,
                                                     frame_id=chunk_request.frame_id))


def test_planner_then_vla_then_planner_on_a_gripper_toggle(wired):
    ros = wired
    ros.task_pub.publish(String(data="put the red block in the box"))
    request = ros.plan_requests.wait(timeout=5)
    assert ros.modes.wait(lambda m: m.data == "planner", timeout=5)
    # Play the planner: a 1.5 s trajectory to a hover pose.
    play_planner(ros, request, [0.3, 0.05, 0.15])
    # Arrival within eps_d switches to the VLA, which is asked for a chunk.
    ros.modes.wait(lambda m: m.data == "vla", timeout=6)
    chunk_request = ros.vla_requests.wait(timeout=5)
    # Play the VLA: a chunk that closes the gripper in place.
    play_vla(ros, chunk_request, q_now(ros)[:6], 0.0)
    # The gripper closing is a toggle: back to the planner, with a new plan request.
    ros.modes.wait(lambda m: m.data == "planner" and ros.modes.count > 3, timeout=6)
    second = ros.plan_requests.wait(lambda m: m.header.frame_id != request.header.frame_id, timeout=5)
    assert second.header.frame_id
    modes = [m.data for m in ros.modes.messages]
    assert modes[-3:] == ["planner", "vla", "planner"], modes
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert int(values["vla_chunk_queries"]) >= 1 and int(values["planner_calls"]) == 2
    assert float(values["time_planner_s"]) > 0 and float(values["time_vla_s"]) > 0


def test_planner_failure_falls_back_to_the_vla(wired):
    ros = wired
    ros.task_pub.publish(String(data="put the red block in the box"))
    request = ros.plan_requests.wait(timeout=5)
    ros.status_pub.publish(status(request.header.frame_id, "ik_failure", "no IK solution for the hover pose",
                                  DiagnosticStatus.ERROR))
    ros.modes.wait(lambda m: m.data == "vla", timeout=5)
    ros.vla_requests.wait(timeout=5)
    values = metrics_values(ros.metrics.wait(timeout=3, new=True))
    assert int(values["planner_fallbacks"]) == 1
    assert "ik_failure" in values["last_switch"]


def test_bad_chunk_is_never_forwarded(wired):
    ros = wired
    ros.task_pub.publish(String(data="put the red block in the box"))
    request = ros.plan_requests.wait(timeout=5)
    ros.status_pub.publish(status(request.header.frame_id, "no_target", "no boxes", DiagnosticStatus.ERROR))
    chunk_request = ros.vla_requests.wait(timeout=5)
    q = q_now(ros)
    ros.arm_commands.clear()
    actions = np.repeat(q[None, :], 10, axis=0)
    actions[5, 0] = np.nan
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(10) + 1) / 30.0, actions,
                                                     frame_id=chunk_request.frame_id))
    hi = robot_model.joint_limits().upper
    over = np.repeat(q[None, :], 10, axis=0)
    over[:, 1] = hi[1] + 0.3
    time.sleep(0.3)
    retry = ros.vla_requests.wait(lambda m: m.frame_id != chunk_request.frame_id, timeout=5)
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(10) + 1) / 30.0, over, frame_id=retry.frame_id))
    time.sleep(1.0)
    for cmd in ros.arm_commands.messages:
        for point in cmd.points:
            assert np.all(np.isfinite(point.positions))
            assert point.positions[1] <= hi[1] + 1e-9


def test_latency_hiding_asks_for_the_chunk_before_the_arrival(graph, wired):
    """latency_hiding with no prior (vla_latency_prior_s 0): once a VLA latency was measured, the first chunk of a
    skill is requested while the planner trajectory has that long to go, and executed on the arrival without a
    further request."""
    ros = wired
    graph.stop("arbiter")
    ros.modes.clear()
    graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 60.0, "latency_hiding": True,
                                   "vla_latency_prior_s": 0.0})
    ros.modes.wait(lambda m: m.data == "idle", timeout=10)
    ros.task_pub.publish(String(data="put the red block in the box"))
    request = ros.plan_requests.wait(timeout=10)
    play_planner(ros, request, [0.3, 0.05, 0.15])
    chunk_request = ros.vla_requests.wait(timeout=8)      # no latency measured yet: asked for on the arrival
    time.sleep(0.6)                                      # a VLA of 0.6 s latency
    play_vla(ros, chunk_request, q_now(ros)[:6], 0.0)    # closes the gripper: back to the planner
    second = ros.plan_requests.wait(lambda m: m.header.frame_id != request.header.frame_id, timeout=8)
    sent = conversions.from_time(ros.now().to_msg())
    goal = play_planner(ros, second, [0.32, -0.08, 0.2])
    early = ros.vla_requests.wait(lambda m: m.frame_id != chunk_request.frame_id, timeout=5)
    assert ros.modes.messages[-1].data == "planner", "the chunk was asked for before the arrival"
    # ... for an observation taken at the arrival (the 1.5 s trajectory's end), not of the arm in transit
    assert conversions.from_time(early.stamp) >= sent + 1.4
    ros.arm_commands.clear()
    seen = ros.modes.count
    play_vla(ros, early, goal, 0.0)
    ros.modes.wait(lambda m: m.data == "vla" and ros.modes.count > seen, timeout=6)
    forwarded = ros.arm_commands.wait(lambda m: len(m.points) == 25, timeout=2)
    assert np.allclose(forwarded.points[0].positions, goal, atol=1e-6)
    assert ros.vla_requests.messages[-1].frame_id == early.frame_id, "executed without a second request"


@pytest.fixture
def fake_driver(graph):
    """The arbiter in VLA mode (after a planner failure) with this test playing the arm driver: joint states at
    ``ros.q`` (the fingers stuck at a block's width), 100 Hz, stamped ``ros.stamp_offset`` [s] from now. Yields
    the client with ``first`` (the first chunk request), ``grips`` (gripper commands), ``vla_requests``,
    ``chunk_pub`` and ``modes``."""
    graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 60.0})
    with graph.client("test_arbiter_grip") as ros:
        ros.q = np.r_[0.0, 1.0, 1.0, -np.pi / 2, 0.0, -np.pi / 2, 0.044]
        ros.stamp_offset = 0.0
        js_pub = ros.publisher(topics.JOINT_STATES, JointState)
        running = True

        def drive():
            while running:
                msg = JointState(name=list(ALL), position=[float(x) for x in ros.q], velocity=[0.0] * 7)
                msg.header.stamp = conversions.to_time(ros.node.get_clock().now().nanoseconds * 1e-9
                                                       + ros.stamp_offset)
                js_pub.publish(msg)
                time.sleep(0.01)

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        try:
            ros.grips = ros.subscribe(topics.GRIPPER_COMMAND, JointTrajectory)
            ros.modes = ros.subscribe(topics.MODE, String, qos="latched")
            ros.metrics = ros.subscribe(topics.METRICS, DiagnosticArray, qos="events")
            plan_requests = ros.subscribe(topics.PLANNER_REQUEST, JointState, qos="events")
            ros.vla_requests = ros.subscribe(topics.VLA_REQUEST, Header, qos="events")
            status_pub = ros.publisher(topics.PLANNER_STATUS, DiagnosticStatus, qos="events")
            ros.chunk_pub = ros.publisher(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events")
            task_pub = ros.publisher(topics.TASK, String, qos="latched")
            for pub in (status_pub, ros.chunk_pub, task_pub):
                ros.wait_for_subscribers(pub)
            task_pub.publish(String(data="put the red block in the box"))
            request = plan_requests.wait(timeout=10)
            status_pub.publish(status(request.header.frame_id, "no_target", "no boxes", DiagnosticStatus.ERROR))
            ros.first = ros.vla_requests.wait(timeout=5)
            yield ros
        finally:
            running = False
            driver.join(timeout=1)


def test_a_hold_keeps_a_squeezing_gripper_closed(fake_driver):
    """A hold (here for a bad chunk) holds the gripper at its set-point when that squeezes (below the
    measured opening: fingers stopped by a block), not at the measured opening, which would let the block
    go."""
    ros = fake_driver
    stuck = ros.q[6]
    squeeze = np.repeat(ros.q[None, :], 10, axis=0)
    squeeze[:, 6] = np.maximum(stuck - 0.006 * np.arange(1, 11), 0.0)   # closing on the block
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(10) + 1) / 30.0, squeeze,
                                                     frame_id=ros.first.frame_id))
    assert ros.grips.wait(lambda m: len(m.points) == 10, timeout=5)
    ros.grips.clear()
    second = ros.vla_requests.wait(lambda m: m.frame_id != ros.first.frame_id, timeout=5)
    bad = squeeze.copy()
    bad[3, 0] = np.nan
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(10) + 1) / 30.0, bad,
                                                     frame_id=second.frame_id))
    hold = ros.grips.wait(lambda m: len(m.points) == 1, timeout=5)
    assert hold is not None
    assert hold.points[0].positions[0] < 0.01, hold.points[0].positions   # the squeeze, not 0.044


def test_a_gripper_step_is_executed_as_a_ramp_from_the_measured_opening(fake_driver):
    """A chunk whose gripper part starts away from the measured opening (the fingers drifted since the
    observation) and steps shut, as a VLA's binary gripper does, is executed, not rejected: the gripper
    command leaves the measured opening at the gripper's speed and reaches the chunk's opening."""
    ros = fake_driver
    actions = np.repeat(ros.q[None, :], 20, axis=0)
    actions[:, 6] = 0.0
    actions[0, 6] = ros.q[6] - 0.010                     # 10 mm from the fingers: beyond one step
    ros.chunk_pub.publish(conversions.trajectory_msg(ALL, (np.arange(20) + 1) / 30.0, actions,
                                                     frame_id=ros.first.frame_id))
    grip = ros.grips.wait(lambda m: len(m.points) == 20, timeout=5)
    openings = np.array([p.positions[0] for p in grip.points])
    max_step = robot_model.joint_limits().velocity[6] / 30.0
    assert np.all(np.abs(np.diff(np.r_[ros.q[6], openings])) <= max_step + 1e-9), openings
    assert openings[0] < ros.q[6] and openings[-1] == pytest.approx(0.0), openings


def test_joint_states_that_arrive_but_were_measured_long_ago_are_stale(fake_driver):
    """The watchdog reads a joint state's header stamp, not its receipt: states coming on time but stamped 2 s
    back (the driver's clock stepped back) are ignored, and the fault says why; the arbiter holds; states
    measured now clear it. (A driver's clock behind from the start: test_arbitration.)"""
    ros = fake_driver
    ros.grips.clear()
    ros.stamp_offset = -2.0
    ros.modes.wait(lambda m: m.data == "fault", timeout=5, new=True)
    values = metrics_values(ros.metrics.wait(lambda m: metrics_values(m)["last_fault"], timeout=3, new=True))
    assert "ignored as out of order" in values["last_fault"], values["last_fault"]
    assert ros.grips.wait(lambda m: len(m.points) == 1, timeout=2)     # the hold
    ros.stamp_offset = 0.0
    assert ros.modes.wait(lambda m: m.data != "fault", timeout=5, new=True).data == "vla"
