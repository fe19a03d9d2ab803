"""Forward and inverse kinematics of the YAM arm's TCP, on a private PyBullet DIRECT client (no rclpy).

Poses are of the ``tcp`` link of :func:`skipvla_ros.core.robot_model.corrected_urdf` in the ``base``
frame: position [m] and quaternion (x, y, z, w). The TCP frame is the gripper mount frame moved to the
middle of the finger pads: +z is the approach axis, +x the closing axis. A top-down grasp points +z
down (:func:`top_down_quat`).

IK runs PyBullet's damped least squares from several seeds (the given ones, then the home pose, then
random configurations within the joint limits drawn from a fixed seed), refines each solution by
restarting from it, and returns the first configuration within the limits whose FK is within the
position and orientation tolerances.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from skipvla_ros.core import robot_model


def top_down_quat(yaw: float = 0.0) -> np.ndarray:
    """TCP orientation (x, y, z, w) pointing straight down (+z = -z of the base), with the closing axis
    (+x of the TCP) at angle ``yaw`` [rad] about the base z axis from the base x axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z])).as_quat()


def quat_angle(q1, q2) -> float:
    """Angle [rad] between two orientations given as quaternions (x, y, z, w)."""
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return 2.0 * float(np.arccos(min(1.0, d)))


class Kinematics(robot_model.PyBulletClient):
    """FK/IK of the YAM TCP. Each instance owns a PyBullet DIRECT client (not thread safe)."""

    HOME = np.zeros(6)

    def __init__(self, urdf: str | None = None, seed: int = 0, limits=None):
        """``limits``: a JointLimits over ALL_JOINTS whose arm positions bound IK and its seeds (default the
        model's, :func:`robot_model.joint_limits`)."""
        self._client = p.connect(p.DIRECT)
        self._robot = p.loadURDF(str(urdf or robot_model.corrected_urdf()), useFixedBase=True,
                                 physicsClientId=self._client)
        names = [p.getJointInfo(self._robot, j, physicsClientId=self._client)[1].decode()
                 for j in range(p.getNumJoints(self._robot, physicsClientId=self._client))]
        links = [p.getJointInfo(self._robot, j, physicsClientId=self._client)[12].decode()
                 for j in range(len(names))]
        self._arm = [names.index(n) for n in robot_model.ARM_JOINTS]
        self._tcp = links.index(robot_model.TCP_LINK)
        # PyBullet's IK solves over every movable joint: the arm, then the two fingers.
        self._movable = [j for j in range(len(names))
                         if p.getJointInfo(self._robot, j, physicsClientId=self._client)[2] != p.JOINT_FIXED]
        limits = limits or robot_model.joint_limits()
        self.lower = limits.lower[:6].copy()
        self.upper = limits.upper[:6].copy()
        self.velocity = limits.velocity[:6].copy()
        self._rng = np.random.default_rng(seed)

    def _set(self, q_arm) -> None:
        p.resetJointStatesMultiDof(self._robot, self._arm, [[float(q)] for q in q_arm], physicsClientId=self._client)

    def fk(self, q_arm) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [3] and quaternion xyzw [4] in the base frame for the 6 arm joint positions."""
        self._set(q_arm)
        state = p.getLinkState(self._robot, self._tcp, computeForwardKinematics=True, physicsClientId=self._client)
        return np.array(state[4]), np.array(state[5])

    def _solve(self, pos, quat, seed, iterations: int, pos_tol: float, rot_tol: float) -> np.ndarray:
        """PyBullet IK restarted from its own result until the FK is within the tolerances (or
        ``iterations`` restarts)."""
        q = np.asarray(seed, float)
        for _ in range(iterations):
            self._set(q)
            sol = p.calculateInverseKinematics(self._robot, self._tcp, list(pos), list(quat),
                                               maxNumIterations=100, residualThreshold=1e-6,
                                               physicsClientId=self._client)
            q = np.array(sol[:6])
            got_pos, got_quat = self.fk(q)
            if np.linalg.norm(got_pos - pos) <= pos_tol and quat_angle(got_quat, quat) <= rot_tol:
                break
        return q

    def ik(self, pos, quat, seeds=None, n_seeds: int = 8, pos_tol: float = 5e-4,
           rot_tol: float = 5e-3) -> np.ndarray | None:
        """Arm joint positions [6] within the limits whose TCP pose is within ``pos_tol`` [m] and
        ``rot_tol`` [rad] of (``pos``, ``quat`` xyzw), or None. ``seeds``: configurations [6] tried
        first (e.g. the current joints, for a nearby solution); then the home pose and random ones, up
        to ``n_seeds`` in all (at least the given seeds)."""
        pos = np.asarray(pos, float)
        quat = np.asarray(quat, float) / np.linalg.norm(quat)
        tried = [np.asarray(s, float) for s in (seeds if seeds is not None else [])]
        candidates = tried + [self.HOME + 0.0]
        while len(candidates) < n_seeds:
            candidates.append(self._rng.uniform(self.lower, self.upper))
        for seed in candidates[: max(n_seeds, len(tried))]:
            q = self._solve(pos, quat, np.clip(seed, self.lower, self.upper), 20, pos_tol / 4, rot_tol / 4)
            q = _wrap_into(q, self.lower, self.upper)
            if q is None:
                continue
            got_pos, got_quat = self.fk(q)
            if np.linalg.norm(got_pos - pos) <= pos_tol and quat_angle(got_quat, quat) <= rot_tol:
                return q
        return None

    def seconds_between(self, q_from, q_to, speed=None) -> float:
        """Seconds the arm takes from ``q_from`` to ``q_to`` (arm joints [6]; longer arrays are cut), its
        slowest joint at ``speed`` [6] (default: the velocity limits): how soon a goal is reached, which
        the TCP's yaw alone does not tell."""
        speed = self.velocity if speed is None else np.asarray(speed, float)
        return float(np.max(np.abs(np.asarray(q_to, float)[:6] - np.asarray(q_from, float)[:6]) / speed))

    def ik_top_down(self, pos, yaw: float, seeds=None, symmetry: int = 4, speed=None,
                    **kwargs) -> tuple[np.ndarray, float] | None:
        """IK of a top-down TCP pose at ``pos`` whose closing axis may be at ``yaw`` plus any multiple of
        2 pi / ``symmetry`` (4 for a cube, 2 for any grasp between two parallel faces). With ``seeds``, of
        the yaws' solutions the one the arm reaches from the first seed soonest, its slowest joint at
        ``speed`` [6] (default: the velocity limits): the yaw nearest the seed's TCP yaw is not enough, with
        the wrist's +-120 deg its solution can lie a wrist turn away (seen: the stand-in expert's carry to the
        tower turned the TCP 230 deg, the block slipped 1 cm in the grasp and tipped off at the release).
        Without seeds, the first solution, ``yaw`` and the yaws nearest it first. Returns (q_arm, yaw) or
        None; ``kwargs`` go to :meth:`ik`."""
        step = 2 * np.pi / symmetry
        candidates = [yaw + m * step for m in range(symmetry)]
        seeded = seeds is not None and len(seeds) > 0
        if not seeded:
            candidates.sort(key=lambda y: abs(np.angle(np.exp(1j * (y - yaw)))))
        best = None
        for candidate in candidates:
            q = self.ik(pos, top_down_quat(candidate), seeds=seeds, **kwargs)
            if q is None:
                continue
            found = (q, float(np.angle(np.exp(1j * candidate))))
            if not seeded:
                return found
            seconds = self.seconds_between(seeds[0], q, speed)
            if best is None or seconds < best[0]:
                best = (seconds, found)
        return None if best is None else best[1]


def _wrap_into(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
    """Shift each revolute angle by multiples of 2 pi into [lower, upper]; None if one cannot be."""
    out = q.copy()
    for i in range(len(q)):
        if out[i] < lower[i] - 1e-9 or out[i] > upper[i] + 1e-9:
            k = np.ceil((lower[i] - out[i]) / (2 * np.pi))
            shifted = out[i] + 2 * np.pi * k
            if shifted > upper[i] + 1e-9:
                return None
            out[i] = shifted
    return np.clip(out, lower, upper)
