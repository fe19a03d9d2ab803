"""Rigid transforms as 4x4 matrices (no rclpy): the calibration-style (translation, quaternion) pairs that
parameters carry, to and from matrices."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def pose_matrix(translation, quaternion_xyzw) -> np.ndarray:
    """4x4 transform from a translation [m] and a unit quaternion (x, y, z, w, as in ROS).

    Raises ValueError for a quaternion that is not unit length within 1e-3 (a typo in a calibration)."""
    q = np.asarray(quaternion_xyzw, dtype=float).reshape(-1)
    t = np.asarray(translation, dtype=float).reshape(-1)
    if q.size != 4 or t.size != 3 or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ValueError(f"pose needs a finite translation [3] and quaternion [4], got {t.tolist()}, {q.tolist()}")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"quaternion {q.tolist()} is not unit length (|q| = {norm:.4f})")
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    out[:3, 3] = t
    return out


def matrix_pose(matrix) -> tuple[np.ndarray, np.ndarray]:
    """(translation [3], quaternion x, y, z, w [4]) of a 4x4 transform."""
    m = np.asarray(matrix, dtype=float).reshape(4, 4)
    return m[:3, 3].copy(), Rotation.from_matrix(m[:3, :3]).as_quat()
