"""The two arm drivers are interchangeable: the scripted-expert episode's command stream, recorded on the wire
while it completes `single` on `sim_arm` (PyBullet stand-in), is replayed unchanged to `yam_driver` in the
I2RT SDK's sim mode (MuJoCo), with its timing; both arms follow the same joint targets.

yam_driver's sim has no objects or cameras, so the episode itself runs on sim_arm and yam_driver runs on
its joint targets (the issue's "run it on joint targets").
"""

from __future__ import annotations

import time

import numpy as np
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.standins.expert_driver import ExpertDriver
from skipvla_ros.standins.yam_sim import HOME_Q

ARM = robot_model.ARM_JOINTS


def arm_track(states: list[tuple[float, JointState]], t0: float) -> tuple[np.ndarray, np.ndarray]:
    times = np.array([t - t0 for t, _ in states])
    q = np.array([conversions.joint_positions(m, ARM) for _, m in states])
    return times, q


def test_expert_command_stream_drives_yam_driver_like_sim_arm(graph):
    # 1. The expert completes `single` on sim_arm; record what crosses the wire.
    graph.start("sim_arm", params={"task": "single", "seed": 20, "camera_rate_hz": 0.0})
    with graph.client("record_stream") as ros:
        arm_cmds = ros.subscribe(topics.ARM_COMMAND, JointTrajectory)
        sim_states = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=100_000)
        driver = ExpertDriver(ros, task="single")
        t0 = time.monotonic()
        result = driver.run_episode(timeout_s=45.0, reset=False)
        commands = [(t - t0, m) for t, m in arm_cmds.stamped]
        states = [(t, m) for t, m in sim_states.stamped if t >= t0]
    assert result.success, result
    graph.stop("sim_arm")
    sim_t, sim_q = arm_track(states, t0)

    # 2. The same commands, at the same times, to yam_driver in SDK sim mode from the same start.
    start = list(HOME_Q) + [robot_model.GRIPPER_MAX_OPENING]
    graph.start("yam_driver", params={"sim": True, "sim_initial_positions": start, "cmd_timeout": 0.0})
    with graph.client("replay_stream") as ros:
        yam_states = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=100_000)
        pub = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
        ros.wait_for_subscribers(pub)
        yam_states.wait(timeout=10)
        t1 = time.monotonic()
        for at, msg in commands:
            time.sleep(max(0.0, t1 + at - time.monotonic()))
            msg.header.stamp = ros.now().to_msg()   # the recorded stamps are of the first run's clock
            pub.publish(msg)
        time.sleep(1.0)
        replay = [(t, m) for t, m in yam_states.stamped if t >= t1]
    yam_t, yam_q = arm_track(replay, t1)

    # 3. Both arms were at the same joint positions at the same times (the expert's motion is smooth: the
    # lag of PyBullet's position control against the SDK's kinematic sim stays small), up to one time offset
    # of at most 0.3 s between the two runs: a loaded machine shifts the replay's timing, or the stand-in's
    # physics falls behind the wall clock for a moment (a clean-clone run here: p95 0.32 rad unaligned).
    compare = np.linspace(0.8, min(sim_t[-1], yam_t[-1]) - 0.8, 200)
    sim_at = np.stack([np.interp(compare, sim_t, sim_q[:, j]) for j in range(6)], axis=1)

    def error_at(shift):
        yam_at = np.stack([np.interp(compare + shift, yam_t, yam_q[:, j]) for j in range(6)], axis=1)
        return np.abs(sim_at - yam_at).max(axis=1)

    shift = min(np.arange(-0.3, 0.301, 0.01), key=lambda d: np.percentile(error_at(d), 95))
    error = error_at(shift)
    # (Measured: 0.1-14 mrad median, the larger on a machine loaded enough to shift the replay's timing.)
    assert np.percentile(error, 50) < 0.03, f"median joint difference {np.percentile(error, 50):.4f} rad"
    assert np.percentile(error, 95) < 0.2, f"p95 joint difference {np.percentile(error, 95):.4f} rad"
    assert np.abs(sim_q[-1] - yam_q[-1]).max() < 0.01   # the same final pose
