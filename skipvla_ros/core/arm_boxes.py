"""Where the arm is: axis-aligned boxes around the YAM's links at a joint state (no rclpy), for the box
detector to drop the arm's and the gripper's points.

PyBullet's collision AABBs of every link of :func:`skipvla_ros.core.robot_model.corrected_urdf`, on a
private DIRECT client, grown by a margin. AABBs of slanted links are loose: a block right under or
between the open fingers is dropped with them (the detector's boxes are meant for the start of a
reach, with the arm away from the objects).
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from skipvla_ros.core import robot_model


class ArmBoxes(robot_model.PyBulletClient):
    """Link AABBs of the YAM at a joint state. Each instance owns a PyBullet DIRECT client (not thread safe)."""

    def __init__(self, urdf: str | None = None):
        self._client = p.connect(p.DIRECT)
        self._robot = p.loadURDF(str(urdf or robot_model.corrected_urdf()), useFixedBase=True,
                                 physicsClientId=self._client)
        names = [p.getJointInfo(self._robot, j, physicsClientId=self._client)[1].decode()
                 for j in range(p.getNumJoints(self._robot, physicsClientId=self._client))]
        self._arm = [names.index(n) for n in robot_model.ARM_JOINTS]
        self._fingers = [names.index(n) for n in robot_model.FINGER_JOINTS]
        self._links = [-1] + list(range(len(names)))

    def at(self, joints: dict[str, float], margin: float = 0.02) -> list[tuple[np.ndarray, np.ndarray]]:
        """(min, max) corners [m] in the base frame of each link's AABB grown by ``margin``, for the
        joint positions by name (``joint1``..``joint6`` [rad], ``gripper`` opening [m]; a missing joint
        is taken at 0, a missing gripper fully open)."""
        for j, name in zip(self._arm, robot_model.ARM_JOINTS):
            p.resetJointState(self._robot, j, float(joints.get(name, 0.0)), physicsClientId=self._client)
        opening = float(joints.get(robot_model.GRIPPER_JOINT, robot_model.GRIPPER_MAX_OPENING))
        for j, q in zip(self._fingers, robot_model.finger_positions(opening)):
            p.resetJointState(self._robot, j, q, physicsClientId=self._client)
        out = []
        for link in self._links:
            lo, hi = p.getAABB(self._robot, link, physicsClientId=self._client)
            lo, hi = np.asarray(lo) - margin, np.asarray(hi) + margin
            if np.all(hi > lo):
                out.append((lo, hi))
        return out
