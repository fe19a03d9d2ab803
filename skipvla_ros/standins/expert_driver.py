"""Drive the arm with the scripted sim expert (a STAND-IN for a demonstrator or a VLA) through topics only.

What crosses the wire is what a VLA-driven arm sees: the expert reads ``/joint_states`` and the ground
truth ``/sim/objects`` (privileged: the expert is a stand-in, not a policy), and its action chunks go out
as JointTrajectory commands on the arm and gripper controller topics, ``n_action_steps`` of each chunk at
the control rate, like a VLA executing its chunk before the next query. Episodes start with
``/sim/reset``; success is ``/sim/task_success``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, topics
from skipvla_ros.client import RosClient
from skipvla_ros.core import robot_model
from skipvla_ros.standins.expert import ScriptedExpert
from skipvla_ros.standins.ground_truth import objects_from_markers


@dataclass
class EpisodeResult:
    success: bool
    wall_s: float
    chunks: int
    reset_message: str


class ExpertDriver:
    """Runs episodes of the scripted expert against a running ``sim_arm`` (or any driver with its topics)."""

    def __init__(self, ros: RosClient, task: str = "single", colour: str = "red", control_rate_hz: float = 30.0,
                 chunk_size: int = 50, n_action_steps: int = 25, speed: float = 1.0):
        self.ros = ros
        self.task, self.colour, self.speed = task, colour, speed
        self.rate, self.k, self.n = control_rate_hz, chunk_size, n_action_steps
        self.joint_states = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=10)
        self.objects = ros.subscribe(topics.SIM_OBJECTS, MarkerArray, qos="latched", maxlen=2)
        self.success = ros.subscribe(topics.SIM_TASK_SUCCESS, Bool, qos="latched", maxlen=10)
        self.arm_pub = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
        self.grip_pub = ros.publisher(topics.GRIPPER_COMMAND, JointTrajectory)

    def _send(self, actions: np.ndarray) -> None:
        times = (np.arange(len(actions)) + 1) / self.rate
        stamp = self.ros.now().to_msg()
        self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, times, actions[:, :6], stamp=stamp))
        self.grip_pub.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), times, actions[:, 6:],
                                                         stamp=stamp))

    def run_episode(self, timeout_s: float = 60.0, reset: bool = True) -> EpisodeResult:
        message = ""
        if reset:
            self.success.clear()
            self.objects.clear()
            message = self.ros.call(topics.SIM_RESET, Trigger).message
        self.ros.wait_for_subscribers(self.arm_pub)
        self.ros.wait_for_subscribers(self.grip_pub)
        self.joint_states.wait(timeout=10.0, new=True)
        self.objects.wait(timeout=10.0, new=reset)
        expert = ScriptedExpert(self.task, colour=self.colour, control_rate_hz=self.rate, speed=self.speed)
        start = time.monotonic()
        chunks = 0
        success = False
        while time.monotonic() - start < timeout_s:
            last = self.success.last()
            if last is not None and last.data:
                success = True
                break
            q = conversions.joint_positions(self.joint_states.last(), robot_model.ALL_JOINTS)
            actions = expert.chunk(q, objects_from_markers(self.objects.last()), self.k)[: self.n]
            self._send(actions)
            chunks += 1
            time.sleep(len(actions) / self.rate)
        return EpisodeResult(success, time.monotonic() - start, chunks, message)
