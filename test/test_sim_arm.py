"""Topic level: the ``sim_arm`` node (PyBullet YAM stand-in) as the rest of the graph sees it."""

from __future__ import annotations

import time

import numpy as np
import pytest
from arm_driver_helpers import (
    ARM, check_estop, connect, diagnostic_values, joint_state_rate, move_arm, move_gripper, q_now, send_bad_commands,
    towards_middle)
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import Kinematics, top_down_quat
from skipvla_ros.standins.ground_truth import objects_from_markers

@pytest.fixture(scope="module")
def sim(module_graph):
    module_graph.start("sim_arm", params={"camera_rate_hz": 5.0, "seed": 3})
    with module_graph.client("test_sim_arm") as ros:
        ros.objects = ros.subscribe(topics.SIM_OBJECTS, MarkerArray, qos="latched", maxlen=5)
        yield connect(ros)


def test_joint_states_at_100_hz_with_all_joints(sim):
    rate, msgs = joint_state_rate(sim, 3.0)
    assert rate >= 90.0, f"joint states at {rate:.1f} Hz"
    assert list(msgs[-1].name) == list(robot_model.ALL_JOINTS)
    assert len(msgs[-1].position) == 7 and len(msgs[-1].velocity) == 7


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
    target = towards_middle(q_now(sim)[:6], [0.3, 0.2, 0.2, 0.2, 0.3, 0.4])
    move_arm(sim, target, duration=2.0, settle=1.5)
    error = np.abs(q_now(sim)[:6] - target)
    assert error.max() < 1e-3, f"joint errors {error}"


def test_bad_commands_are_rejected_and_the_arm_holds(sim):
    held = q_now(sim)
    sent = send_bad_commands(sim, held)
    time.sleep(1.5)
    after = q_now(sim)
    assert np.abs(after - held).max() < 2e-3
    diagnostic_values(sim, "sim_arm", lambda kv: int(kv["rejected_commands"]) >= sent)


def test_the_estop_holds_the_arm_and_refuses_commands_until_released(sim):
    check_estop(sim, "sim_arm")


def test_an_arm_pinned_on_the_table_takes_a_command_from_where_it_is(sim):
    """Pressed on the table, the arm's set-point lies inside it, farther from the joints than one step at the
    velocity limits: a command from the measured joints (as the arbiter and the VLA send them) is checked
    from there and lifts it. Checked from the set-point, each one was rejected and the arm held pinned."""
    kin = Kinematics()
    before = q_now(sim)[:6]
    tcp, _ = kin.fk(before)
    above = kin.ik([tcp[0], tcp[1], 0.03], top_down_quat(0.0), seeds=[before])
    below = kin.ik([tcp[0], tcp[1], -0.10], top_down_quat(0.0), seeds=[above])
    assert above is not None and below is not None
    move_arm(sim, above, duration=1.5, settle=0.5)
    move_arm(sim, below, duration=1.0, settle=1.0)
    pinned = q_now(sim)[:6]
    step = robot_model.joint_limits().velocity[:6] / 30.0
    assert np.any(np.abs(below - pinned) > step), "pressed on the table, the set-point is farther than a step"
    sim.diag.clear()
    rejected = int(diagnostic_values(sim, "sim_arm", lambda kv: True)["rejected_commands"])
    sim.arm.publish(conversions.trajectory_msg(ARM, [1 / 30, 1.5], [pinned, above], stamp=sim.now().to_msg()))
    time.sleep(2.0)
    assert np.abs(q_now(sim)[:6] - above).max() < 2e-3
    sim.diag.clear()
    assert int(diagnostic_values(sim, "sim_arm", lambda kv: True)["rejected_commands"]) == rejected
    move_arm(sim, before, duration=1.5, settle=0.5)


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
