"""The I2RT YAM SDK's conventions against the package's, in one place (no rclpy, no SDK import).

What the SDK (``dreamscale-i2rt``, ``i2rt.robots.get_robot.get_yam_robot``) takes and returns, read from
its source (``i2rt/robots/motor_chain_robot.py``, ``sim_robot.py``, ``utils.py``) and checked against its
MuJoCo model in ``test/test_yam_conventions.py``:

- One vector of 7 for commands (``command_joint_pos``) and states (``get_observations()``' ``joint_pos`` then
  ``gripper_pos``, and their velocities; ``SimRobot`` alone has ``get_joint_state``):
  ``joint1``..``joint6`` at indices 0..5, the gripper at index 6 (``MotorChainRobot`` names them
  ``joint1``..``joint6``, ``gripper``). That is :data:`~skipvla_ros.core.robot_model.ALL_JOINTS`.
- Arm joints: radians, with the same zero, sign and axes as the URDF the package uses (the SDK's MJCF
  and the URDF give the same gripper mount pose within 10 um at any configuration), so they pass
  through unchanged.
- Gripper: normalised, 0 = closed, 1 = fully open (``JointMapper`` maps it linearly onto the calibrated
  motor range [closed, open] of the linear gripper; ``SimRobot`` onto the MuJoCo finger range), its
  velocity in normalised units per second. Ours: the opening between the fingertips in metres, 0 =
  closed. The opening at 1 is :attr:`YamConventions.gripper_stroke` (default the URDF's full opening,
  :data:`~skipvla_ros.core.robot_model.GRIPPER_MAX_OPENING`, 93.9 mm; the SDK's MuJoCo model opens its
  pads 94 mm, its force limiter assumes a 96 mm stroke).
- Limits: ``get_yam_robot`` clips arm commands to the MJCF joint ranges widened by
  :data:`SDK_LIMIT_MARGIN` on each side, and the gripper to [0, 1]. The MJCF ranges equal the URDF's,
  so the package's limits (which reject, not clip) are the stricter ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from skipvla_ros.core import robot_model

SDK_JOINT_ORDER = robot_model.ALL_JOINTS   # index in the SDK's vectors -> our joint name
SDK_GRIPPER_INDEX = 6
SDK_LIMIT_MARGIN = 0.15                    # [rad] get_yam_robot's "safety buffer" around the MJCF ranges


@dataclass(frozen=True)
class YamConventions:
    """Conversions between our joint vector over :data:`ALL_JOINTS` (rad, gripper opening in m) and the
    SDK's (rad, gripper normalised 0 = closed .. 1 = open)."""

    gripper_stroke: float = robot_model.GRIPPER_MAX_OPENING   # [m] fingertip opening at SDK gripper = 1

    def __post_init__(self):
        if not self.gripper_stroke > 0:
            raise ValueError(f"gripper_stroke must be > 0, got {self.gripper_stroke}")

    @staticmethod
    def _vector(q, what: str) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.size != len(SDK_JOINT_ORDER):
            raise ValueError(f"{what}: {q.size} values, expected {len(SDK_JOINT_ORDER)} ({list(SDK_JOINT_ORDER)})")
        return q.copy()

    def command_to_sdk(self, q) -> np.ndarray:
        """Our positions [7] -> the SDK's ``command_joint_pos`` vector. The gripper is clipped to [0, 1]
        (an opening beyond the stroke is fully open)."""
        out = self._vector(q, "command")
        out[SDK_GRIPPER_INDEX] = np.clip(out[SDK_GRIPPER_INDEX] / self.gripper_stroke, 0.0, 1.0)
        return out

    def positions_from_sdk(self, pos) -> np.ndarray:
        """The SDK's joint positions [7] -> ours (gripper opening in m)."""
        out = self._vector(pos, "positions")
        out[SDK_GRIPPER_INDEX] *= self.gripper_stroke
        return out

    def velocities_from_sdk(self, vel) -> np.ndarray:
        """The SDK's joint velocities [7] -> ours (gripper opening rate in m/s)."""
        out = self._vector(vel, "velocities")
        out[SDK_GRIPPER_INDEX] *= self.gripper_stroke
        return out
