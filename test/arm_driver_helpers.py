"""Shared by the topic tests of the arm drivers (``sim_arm``, ``yam_driver``): both expose the same topics
with the same command semantics, so the same helpers drive and check them."""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model

ARM = robot_model.ARM_JOINTS
GRIPPER = (robot_model.GRIPPER_JOINT,)


def connect(ros):
    """Subscribe ``ros.js`` (/joint_states) and ``ros.diag`` (/diagnostics), add the publishers ``ros.arm``
    and ``ros.grip``, and wait until the driver hears them and its joint states arrive."""
    ros.js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=2000)
    ros.diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=50)
    ros.arm = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
    ros.grip = ros.publisher(topics.GRIPPER_COMMAND, JointTrajectory)
    ros.wait_for_subscribers(ros.arm)
    ros.wait_for_subscribers(ros.grip)
    ros.js.wait(timeout=10)
    return ros


def q_now(ros) -> np.ndarray:
    """The next joint state's positions over ALL_JOINTS."""
    return conversions.joint_positions(ros.js.wait(timeout=2, new=True), robot_model.ALL_JOINTS)


def move_arm(ros, q, duration=2.0, settle=1.0):
    stamp = ros.now().to_msg()
    ros.arm.publish(conversions.trajectory_msg(ARM, [duration], [q], stamp=stamp))
    time.sleep(duration + settle)


def move_gripper(ros, opening, duration=1.0, settle=0.8):
    ros.grip.publish(conversions.trajectory_msg(GRIPPER, [duration], [[opening]], stamp=ros.now().to_msg()))
    time.sleep(duration + settle)


def towards_middle(q_arm, step) -> np.ndarray:
    """``q_arm`` moved by ``step`` per joint towards the middle of each joint's range (stays in limits)."""
    limits = robot_model.joint_limits()
    middle = (limits.lower[:6] + limits.upper[:6]) / 2
    return q_arm + np.abs(np.asarray(step, float)) * np.where(middle >= q_arm, 1.0, -1.0)


def joint_state_rate(ros, seconds=3.0) -> tuple[float, list]:
    """(rate [Hz] from the median spacing of the header stamps over ``seconds``, the messages). The median: the
    rate the driver runs at, not what a loaded 2-core machine delivers (CI once saw 72 Hz by count, a node
    just started beside the test; `skipvla bench driver` measures the loop and its jitter)."""
    ros.js.clear()
    time.sleep(seconds)
    msgs = ros.js.messages
    stamps = np.array([conversions.from_time(m.header.stamp) for m in msgs])
    assert np.all(np.diff(stamps) > 0), "joint state stamps must increase"
    return 1.0 / float(np.median(np.diff(stamps))), msgs


def send_bad_commands(ros, held) -> int:
    """Publish one of each kind of command a driver must reject (from the held positions); their count."""
    lo, hi = robot_model.joint_limits().lower, robot_model.joint_limits().upper
    bad = [
        conversions.trajectory_msg(ARM[:5] + ("elbow",), [1.0], [held[:6]]),        # unknown joint
        conversions.trajectory_msg(ARM, [1.0], [[np.nan] * 6]),
        conversions.trajectory_msg(ARM, [1.0], [[np.inf] * 6]),
        conversions.trajectory_msg(ARM, [1.0], [np.r_[hi[0] + 0.5, held[1:6]]]),  # outside the limits
        conversions.trajectory_msg(ARM, [0.01], [np.r_[held[0] + 1.0, held[1:6]]]),  # 100 rad/s
        conversions.trajectory_msg(ARM, [1.0, 0.5], [held[:6], held[:6]]),          # time runs backwards
        conversions.trajectory_msg(ARM, [], []),                                    # no points
    ]
    for msg in bad:
        ros.arm.publish(msg)
    ros.grip.publish(conversions.trajectory_msg(GRIPPER, [1.0], [[lo[6] - 0.05]]))
    return len(bad) + 1


def diagnostic_values(ros, name_prefix: str, predicate, timeout=5.0) -> dict[str, str]:
    """The key/values of the first /diagnostics status named ``name_prefix``... for which ``predicate``
    holds; TimeoutError if none comes."""
    def values(msg):
        for status in msg.status:
            if status.name.startswith(name_prefix):
                kv = {k.key: k.value for k in status.values}
                if predicate(kv):
                    return kv
        return None

    return values(ros.diag.wait(lambda m: values(m) is not None, timeout=timeout))


def check_estop(ros, name_prefix: str) -> None:
    """The driver's own e-stop: ``true`` mid-move stops the arm short of its goal and holds it there, commands
    are refused (counted on /diagnostics) while it lasts, and ``false`` lets them through again."""
    estop = ros.publisher(topics.ESTOP, Bool, qos="events")
    ros.wait_for_subscribers(estop)
    start = q_now(ros)[:6]
    goal = towards_middle(start, [0.8, 0.0, 0.0, 0.0, 0.0, 0.0])
    try:
        ros.arm.publish(conversions.trajectory_msg(ARM, [2.0], [goal], stamp=ros.now().to_msg()))
        time.sleep(0.8)
        estop.publish(Bool(data=True))
        time.sleep(0.5)
        held = q_now(ros)
        ros.arm.publish(conversions.trajectory_msg(ARM, [1.0], [goal], stamp=ros.now().to_msg()))
        time.sleep(1.5)
        after = q_now(ros)
        assert abs(held[0] - start[0]) > 0.1 and abs(goal[0] - held[0]) > 0.2, (start, held, goal)
        assert np.abs(after - held).max() < 2e-3, (held, after)
        diagnostic_values(ros, name_prefix, lambda kv: kv["estop"] == "on" and int(kv.get("rejected_arm_estop", 0)) >= 1)
    finally:
        estop.publish(Bool(data=False))
    time.sleep(0.3)
    move_arm(ros, goal, duration=1.0, settle=0.5)
    assert abs(q_now(ros)[0] - goal[0]) < 2e-3
    diagnostic_values(ros, name_prefix, lambda kv: kv["estop"] == "off")
    move_arm(ros, start, duration=0.9, settle=0.5)   # back where it was, for the module's next test (within
    assert np.abs(q_now(ros)[:6] - start).max() < 2e-3   # yam_driver's cmd_timeout of its tests, 1 s)
