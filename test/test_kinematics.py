"""FK/IK of the YAM TCP on the corrected URDF: IK reaches top-down poses over the table within 1 mm."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skipvla_ros.core.kinematics import Kinematics, quat_angle, top_down_quat


@pytest.fixture(scope="module")
def kin():
    k = Kinematics()
    yield k
    k.close()


def test_top_down_quat():
    for yaw in (0.0, 0.7, -2.0):
        r = Rotation.from_quat(top_down_quat(yaw)).as_matrix()
        np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(r[:, 0], [np.cos(yaw), np.sin(yaw), 0], atol=1e-12)


def test_fk_ready_pose_is_top_down(kin):
    pos, quat = kin.fk([0.0, 1.0, 1.0, -np.pi / 2, 0.0, -np.pi / 2])
    assert quat_angle(quat, top_down_quat(0.0)) < 1e-4
    np.testing.assert_allclose(pos, [0.122, 0.0, 0.154], atol=2e-3)


def _reachable_top_down_poses(kin, n, rng):
    """Top-down poses from configurations within the limits: joint 5 at 0 and joint 4 chosen so that
    the approach axis points down (joints 2-4 are parallel: pitch = q2 - q3 - q4 - pi/2)."""
    poses = []
    while len(poses) < n:
        q = rng.uniform(kin.lower, kin.upper)
        q[0] = rng.uniform(-1.3, 1.3)
        q[4] = 0.0
        q[3] = q[1] - q[2] - np.pi / 2
        if not kin.lower[3] <= q[3] <= kin.upper[3]:
            continue
        pos, quat = kin.fk(q)
        if 0.15 < np.hypot(pos[0], pos[1]) < 0.5 and 0.015 < pos[2] < 0.25 and pos[0] > 0:
            assert quat_angle(quat, top_down_quat(0.0)) < np.pi  # any yaw
            poses.append((pos, quat))
    return poses


def test_ik_reaches_top_down_poses_within_1mm(kin):
    rng = np.random.default_rng(7)
    for pos, quat in _reachable_top_down_poses(kin, 40, rng):
        r = Rotation.from_quat(quat).as_matrix()
        assert r[2, 2] < -0.9999   # top-down
        q = kin.ik(pos, quat)
        assert q is not None, pos
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        got_pos, got_quat = kin.fk(q)
        assert np.linalg.norm(got_pos - pos) < 1e-3
        assert quat_angle(got_quat, quat) < 1e-2


def test_ik_top_down_over_the_table(kin):
    """Block-height and hover poses over the layout region, any of the four cube yaws."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, a = rng.uniform(0.2, 0.38), rng.uniform(-1.0, 1.0)
        pos = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(0.02, 0.16)])
        found = kin.ik_top_down(pos, rng.uniform(-np.pi, np.pi))
        assert found is not None, pos
        got_pos, got_quat = kin.fk(found[0])
        assert np.linalg.norm(got_pos - pos) < 1e-3
        assert quat_angle(got_quat, top_down_quat(found[1])) < 1e-2


def test_ik_unreachable_is_none(kin):
    assert kin.ik([1.5, 0.0, 0.1], top_down_quat(0.0), n_seeds=3) is None
