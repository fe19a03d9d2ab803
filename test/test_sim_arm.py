"""Topic level: the ``sim_arm`` node (PyBullet YAM stand-in) as the rest of the graph sees it."""

from __future__ import annotations

import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import Kinematics, top_down_quat
from skipvla_ros.standins.ground_truth import objects_from_markers

ARM = robot_model.ARM_JOINTS


@pytest.fixture(scope="module")
def sim(module_graph):
    module_graph.start("sim_arm", params={"camera_rate_hz": 5.0, "seed": 3})
    with module_graph.client("test_sim_arm") as ros:
        ros.js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=2000)
        ros.objects = ros.subscribe(topics.SIM_OBJECTS, MarkerArray, qos="latched", maxlen=5)
        ros.diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=50)
        ros.arm = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
        ros.grip = ros.publisher(topics.GRIPPER_COMMAND, JointTrajectory)
        ros.wait_for_subscribers(ros.arm)
        ros.wait_for_subscribers(ros.grip)
        ros.js.wait(timeout=10)
        yield ros


def q_now(ros) -> np.ndarray:
    return conversions.joint_positions(ros.js.wait(timeout=2, new=True), robot_model.ALL_JOINTS)


def move_arm(ros, q, duration=2.0, settle=1.0):
    stamp = ros.now().to_msg()
    ros.arm.publish(conversions.trajectory_msg(ARM, [duration], [q], stamp=stamp))
    time.sleep(duration + settle)


def move_gripper(ros, opening, duration=1.0, settle=0.8):
    ros.grip.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), [duration], [[opening]],
                                                stamp=ros.now().to_msg()))
    time.sleep(duration + settle)


def test_joint_states_at_100_hz_with_all_joints(sim):
    sim.js.clear()
    time.sleep(3.0)
    msgs = sim.js.messages
    stamps = np.array([conversions.from_time(m.header.stamp) for m in msgs])
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate >= 90.0, f"joint states at {rate:.1f} Hz"
    assert list(msgs[-1].name) == list(robot_model.ALL_JOINTS)
    assert len(msgs[-1].position) == 7 and len(msgs[-1].velocity) == 7
    assert np.all(np.diff(stamps) > 0)


def test_cameras_publish_realsense_style_images(sim):
    checks = {
        topics.WORKSPACE_COLOR: ("rgb8", 320, 240), topics.WORKSPACE_DEPTH: ("16UC1", 320, 240),
        topics.WRIST_COLOR: ("rgb8", 160, 120)}
    infos = {topics.WORKSPACE_COLOR_INFO: (320, 240), topics.WORKSPACE_DEPTH_INFO: (320, 240),
             topics.WRIST_COLOR_INFO: (160, 120)}
    inboxes = {t: sim.subscribe(t, Image, qos="sensor") for t in checks}
    info_boxes = {t: sim.subscribe(t, CameraInfo, qos="sensor") for t in infos}
    for topic, (encoding, w, h) in checks.items():
        msg = inboxes[topic].wait(timeout=10)
        image = conversions.msg_to_image(msg, encoding)
        assert image.shape[:2] == (h, w) and msg.header.frame_id
    depth = conversions.msg_to_image(inboxes[topics.WORKSPACE_DEPTH].last(), "16UC1")
    table = np.median(depth[depth > 0])
    assert 300 < table < 2000, f"depth in millimetres expected, median {table}"
    for topic, (w, h) in infos.items():
        info = info_boxes[topic].wait(timeout=10)
        assert (info.width, info.height) == (w, h) and info.k[0] > 0 and info.k[8] == 1.0
    rgb = inboxes[topics.WORKSPACE_COLOR].last()
    assert rgb.header.stamp == inboxes[topics.WORKSPACE_DEPTH].wait(
        lambda m: m.header.stamp == rgb.header.stamp, timeout=5).header.stamp


def test_trajectory_reaches_commanded_positions_within_1_mrad(sim):
    limits = robot_model.joint_limits()
    q = q_now(sim)[:6]
    middle = (limits.lower[:6] + limits.upper[:6]) / 2
    target = q + np.array([0.3, 0.2, 0.2, 0.2, 0.3, 0.4]) * np.sign(middle - q)   # towards the middle
    move_arm(sim, target, duration=2.0, settle=1.5)
    error = np.abs(q_now(sim)[:6] - target)
    assert error.max() < 1e-3, f"joint errors {error}"


def test_bad_commands_are_rejected_and_the_arm_holds(sim):
    held = q_now(sim)
    before = time.monotonic()
    lo, hi = robot_model.joint_limits().lower, robot_model.joint_limits().upper
    bad = [
        conversions.trajectory_msg(ARM[:5] + ("elbow",), [1.0], [held[:6]]),
        conversions.trajectory_msg(ARM, [1.0], [[np.nan] * 6]),
        conversions.trajectory_msg(ARM, [1.0], [[np.inf] * 6]),
        conversions.trajectory_msg(ARM, [1.0], [np.r_[hi[0] + 0.5, held[1:6]]]),
        conversions.trajectory_msg(ARM, [0.01], [np.r_[held[0] + 1.0, held[1:6]]]),   # 100 rad/s
        conversions.trajectory_msg(ARM, [1.0, 0.5], [held[:6], held[:6]]),             # time backwards
        conversions.trajectory_msg(ARM, [], []),
    ]
    for msg in bad:
        sim.arm.publish(msg)
    sim.grip.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), [1.0], [[lo[6] - 0.05]]))
    time.sleep(1.5)
    after = q_now(sim)
    assert np.abs(after - held).max() < 2e-3
    diag = sim.diag.wait(lambda m: any(s.name.startswith("sim_arm") and
                                       int(dict((kv.key, kv.value) for kv in s.values)["rejected_commands"]) >= 8
                                       for s in m.status), timeout=5)
    assert diag is not None and time.monotonic() - before < 10


def test_gripper_grasps_a_block(sim):
    kin = Kinematics()
    objects = objects_from_markers(sim.objects.wait(timeout=5, new=True))
    block = next(o for o in objects if o.kind == "block")
    yaw = 0.0
    above = kin.ik(block.position + [0, 0, 0.10], top_down_quat(yaw), seeds=[q_now(sim)[:6]])
    assert above is not None
    move_gripper(sim, robot_model.GRIPPER_MAX_OPENING)
    move_arm(sim, above, duration=2.5)
    at = kin.ik(block.position + [0, 0, 0.0], top_down_quat(yaw), seeds=[above])
    move_arm(sim, at, duration=1.5)
    move_gripper(sim, 0.0, duration=1.0, settle=1.0)
    move_arm(sim, above, duration=1.5)
    lifted = next(o for o in objects_from_markers(sim.objects.wait(timeout=5, new=True)) if o.name == block.name)
    assert lifted.position[2] > block.position[2] + 0.06, "the block did not come up with the gripper"
    assert q_now(sim)[6] > 0.03, "the fingers should rest on the 4 cm block, not closed"


def test_reset_gives_a_new_layout(sim):
    before = objects_from_markers(sim.objects.wait(timeout=5))
    reply = sim.call(topics.SIM_RESET, Trigger)
    assert reply.success and "seed" in reply.message
    after = objects_from_markers(sim.objects.wait(timeout=5, new=True))
    moved = [np.linalg.norm(a.position - b.position) for a, b in zip(before, after) if a.name == b.name]
    assert max(moved) > 0.02
