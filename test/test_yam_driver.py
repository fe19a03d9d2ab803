"""Topic level: the ``yam_driver`` node (the real arm's driver) on the I2RT SDK in sim mode (its MuJoCo
SimRobot), as the rest of the graph sees it: the same topics and semantics as ``sim_arm``."""

from __future__ import annotations

import time

import numpy as np
import pytest
from arm_driver_helpers import (
    ARM, check_estop, connect, diagnostic_values, joint_state_rate, move_arm, move_gripper, q_now, send_bad_commands,
    towards_middle)
from sensor_msgs.msg import JointState

from skipvla_ros import conversions, rosenv, topics
from skipvla_ros.core import robot_model
from skipvla_ros.runner import Graph

CMD_TIMEOUT = 1.0   # [s]; moves below are shorter, the stopped stream longer
READY = [0.0, 1.0, 1.0, -1.5, 0.0, -1.5, 0.05]
NAME = "yam_driver: I2RT YAM"


@pytest.fixture(scope="module")
def arm(module_graph):
    module_graph.start("yam_driver", params={"sim": True, "cmd_timeout": CMD_TIMEOUT,
                                             "sim_initial_positions": READY, "hold_before_close_s": 0.2})
    with module_graph.client("test_yam_driver") as ros:
        ros.graph = module_graph
        yield connect(ros)


def test_joint_states_at_100_hz_with_all_joints(arm):
    rate, msgs = joint_state_rate(arm, 3.0)
    assert rate >= 90.0, f"joint states at {rate:.1f} Hz"
    assert list(msgs[-1].name) == list(robot_model.ALL_JOINTS)
    assert len(msgs[-1].position) == 7 and len(msgs[-1].velocity) == 7
    assert np.allclose(msgs[-1].position, READY, atol=1e-6)   # sim_initial_positions, gripper in metres


def test_trajectory_is_interpolated_and_reaches_the_commanded_positions_within_1_mrad(arm):
    start = q_now(arm)[:6]
    target = towards_middle(start, [0.3, 0.2, 0.2, 0.2, 0.3, 0.4])
    arm.js.clear()
    sent = conversions.from_time(arm.now().to_msg())
    move_arm(arm, target, duration=0.8, settle=0.3)
    error = np.abs(q_now(arm)[:6] - target)
    assert error.max() < 1e-3, f"joint errors {error}"
    mid = min(arm.js.messages, key=lambda m: abs(conversions.from_time(m.header.stamp) - (sent + 0.4)))
    halfway = (np.array(mid.position[:6]) - start) / (target - start)
    assert np.all(np.abs(halfway - 0.5) < 0.1), f"at half time the arm is {halfway} of the way"


def test_gripper_opens_and_closes(arm):
    move_gripper(arm, robot_model.GRIPPER_MAX_OPENING, duration=0.8, settle=0.3)
    assert q_now(arm)[6] == pytest.approx(robot_model.GRIPPER_MAX_OPENING, abs=1e-4)
    move_gripper(arm, 0.0, duration=0.8, settle=0.3)
    assert q_now(arm)[6] == pytest.approx(0.0, abs=1e-4)


def test_bad_commands_are_rejected_and_the_arm_holds(arm):
    held = q_now(arm)
    before = int(diagnostic_values(arm, NAME, lambda kv: True)["rejected_commands"])
    sent = send_bad_commands(arm, held)
    time.sleep(1.0)
    assert np.abs(q_now(arm) - held).max() < 1e-6
    diagnostic_values(arm, NAME, lambda kv: int(kv["rejected_commands"]) >= before + sent)


def test_the_estop_holds_the_arm_and_refuses_commands_until_released(arm):
    check_estop(arm, NAME)


def test_a_stopped_command_stream_holds_within_cmd_timeout(arm):
    """Stream 50-step chunks at 30 Hz (1.67 s, longer than cmd_timeout) like a VLA, each replacing the last
    after 0.1 s, then stop: the arm holds cmd_timeout after the last command, short of the chunk's end."""
    before = int(diagnostic_values(arm, NAME, lambda kv: True)["cmd_timeouts"])
    start = q_now(arm)[:6]
    step = towards_middle(start, [0.5 / 30, 0, 0, 0, 0, 0]) - start   # joint1 at 0.5 rad/s
    times = np.arange(1, 51) / 30.0
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        chunk = q_now(arm)[:6] + np.outer(np.arange(1, 51), step)
        arm.arm.publish(conversions.trajectory_msg(ARM, times, chunk, stamp=arm.now().to_msg()))
        last_sent, last_chunk_end = time.monotonic(), chunk[-1]
        time.sleep(0.1)
    time.sleep(last_sent + CMD_TIMEOUT + 0.1 - time.monotonic())
    held = q_now(arm)[:6]
    time.sleep(0.5)
    assert np.abs(q_now(arm)[:6] - held).max() < 1e-9, "the arm must hold after cmd_timeout"
    assert np.abs(held - start).max() > 0.3, "the stream should have moved the arm"
    assert np.abs(last_chunk_end - held).max() > 0.2, "the arm must stop short of the last chunk's end"
    diagnostic_values(arm, NAME, lambda kv: int(kv["cmd_timeouts"]) >= before + 1)


def test_diagnostics_report_the_control_loop(arm):
    kv = diagnostic_values(arm, NAME, lambda kv: True)
    # The loop runs and says how fast (a loaded CI machine slows it; `skipvla bench driver` holds the target).
    assert float(kv["loop_rate_hz"]) >= 20.0 and float(kv["jitter_ms_p99"]) >= 0.0
    assert kv["sdk_errors"] == "0" and kv["mode"].startswith("sim")


def test_shutdown_holds_then_closes_the_sdk(arm):
    """Last in this module: it stops the driver."""
    log = arm.graph.nodes["yam_driver"].log_path
    assert arm.graph.stop("yam_driver") == 0
    text = log.read_text()
    assert "I2RT SDK closed" in text and "Traceback" not in text, text[-2000:]



def test_the_robot_profile_starts_the_driver(tmp_path):
    """config/yam.yaml as the node reads it (parameter types included), with only sim switched on."""
    with Graph("yam.yaml", domain_id=rosenv.free_domain_id(), log_dir=tmp_path,
               overrides={"yam_driver": {"sim": True}}) as graph:
        graph.start("yam_driver")
        with graph.client("test_yam_profile") as ros:
            state = ros.subscribe(topics.JOINT_STATES, JointState).wait(timeout=10)
        assert list(state.name) == list(robot_model.ALL_JOINTS)
        assert graph.stop("yam_driver") == 0


def test_a_step_of_ros_time_does_not_move_a_running_trajectory(tmp_path):
    """The driver on ROS time from /clock (use_sim_time), stepped 5 s ahead mid-trajectory, as NTP steps the
    system clock: the trajectory runs on (it jumped to its end when the driver sampled it on ROS time)."""
    import threading

    from rosgraph_msgs.msg import Clock

    with Graph("sim.yaml", domain_id=rosenv.free_domain_id(), log_dir=tmp_path) as graph:
        with graph.client("test_clock_step") as ros:
            clock = ros.publisher("/clock", Clock)
            offset, alive = [1000.0], [True]
            t0 = time.monotonic()

            def tick():
                while alive[0]:
                    clock.publish(Clock(clock=conversions.to_time(offset[0] + time.monotonic() - t0)))
                    time.sleep(0.005)

            ticker = threading.Thread(target=tick, daemon=True)
            ticker.start()
            try:
                graph.start("yam_driver", params={"sim": True, "cmd_timeout": 0.0, "sim_initial_positions": READY,
                                                  "use_sim_time": True})
                connect(ros)
                start = q_now(ros)[:6]
                target = towards_middle(start, [0.6, 0, 0, 0, 0, 0])
                ros.arm.publish(conversions.trajectory_msg(ARM, [3.0], [target]))   # stamp zero: on receipt
                time.sleep(1.0)
                offset[0] += 5.0
                time.sleep(0.3)
                progress = (q_now(ros)[0] - start[0]) / (target[0] - start[0])
                assert 0.3 < progress < 0.65, progress      # 1.3 s of 3 on its own clock, not at its end
                time.sleep(2.5)
                assert q_now(ros)[0] == pytest.approx(target[0], abs=1e-3)
            finally:
                alive[0] = False
                ticker.join(1.0)


def test_the_driver_uses_only_what_the_real_arms_sdk_class_implements():
    """The tests run the SDK's SimRobot; the real arm is a MotorChainRobot, which has no get_joint_state (the
    base Robot's stub returns None: the driver read it, and on the real arm it could not start)."""
    import ast
    import inspect

    from i2rt.robots.motor_chain_robot import MotorChainRobot
    from i2rt.robots.robot import Robot

    from skipvla_ros.nodes import yam_driver

    tree = ast.parse(inspect.getsource(yam_driver))
    called = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)
              and isinstance(node.value, ast.Attribute) and node.value.attr == "robot"}
    assert {"command_joint_pos", "get_observations", "close"} <= called
    for name in called:
        assert getattr(MotorChainRobot, name, None) is not getattr(Robot, name, None), \
            f"MotorChainRobot.{name} is the base class's stub (or missing)"
