"""The YAM robot model: corrected URDF (collisions, inertials, tcp, caching) and joint limits."""

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from skipvla_ros.core import robot_model as rm
from skipvla_ros.core.trajectory import JointLimits


@pytest.fixture(scope="module")
def urdf():
    return rm.corrected_urdf()


def test_corrected_urdf_is_cached(urdf):
    mtime = urdf.stat().st_mtime_ns
    rm.corrected_urdf.cache_clear()
    again = rm.corrected_urdf()
    assert again == urdf and again.stat().st_mtime_ns == mtime
    assert urdf.is_relative_to(rm.cache_root())


def test_corrected_urdf_content(urdf):
    root = ET.parse(urdf).getroot()
    source = ET.parse(rm.source_urdf()).getroot()
    src_links = {l.get("name"): l for l in source.findall("link")}
    for link in root.findall("link"):
        name = link.get("name")
        if name == rm.TCP_LINK:
            continue
        assert len(link.findall("collision")) == len(link.findall("visual")) >= 1, name
        for mesh in link.iter("mesh"):
            path = Path(mesh.get("filename"))
            assert path.is_absolute() and path.is_file(), path
        origin = link.find("inertial/origin")
        assert [float(v) for v in origin.get("rpy").split()] == [0.0, 0.0, 0.0]
        # R I R^T keeps the principal moments
        def tensor(el):
            a = {k: float(el.find("inertial/inertia").get(k)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
            return np.array([[a["ixx"], a["ixy"], a["ixz"]], [a["ixy"], a["iyy"], a["iyz"]],
                             [a["ixz"], a["iyz"], a["izz"]]])
        np.testing.assert_allclose(np.linalg.eigvalsh(tensor(link)), np.linalg.eigvalsh(tensor(src_links[name])),
                                   rtol=1e-6, atol=1e-12)
    assert root.find("joint[@name='tcp_joint']/parent").get("link") == rm.GRIPPER_LINK


def test_finger_gap_stays_open(urdf):
    """Rays from the TCP along the closing axis hit the finger pads about half the opening away."""
    c = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(urdf), useFixedBase=True, physicsClientId=c)
        names = [p.getJointInfo(robot, j, physicsClientId=c)[1].decode()
                 for j in range(p.getNumJoints(robot, physicsClientId=c))]
        for opening in (0.04, 0.07):
            for joint, q in zip(rm.FINGER_JOINTS, rm.finger_positions(opening)):
                p.resetJointState(robot, names.index(joint), q, physicsClientId=c)
            state = p.getLinkState(robot, names.index("tcp_joint"), computeForwardKinematics=True, physicsClientId=c)
            pos, rot = np.array(state[4]), np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            for sign in (1, -1):
                hit = p.rayTest(pos.tolist(), (pos + sign * 0.1 * rot[:, 0]).tolist(), physicsClientId=c)[0]
                assert hit[0] == robot
                distance = abs(np.dot(np.array(hit[3]) - pos, rot[:, 0]))
                assert opening / 2 - 0.005 < distance < opening / 2 + 0.002
    finally:
        p.disconnect(c)


def test_joint_limits():
    limits = rm.joint_limits()
    assert isinstance(limits, JointLimits) and limits.names == rm.ALL_JOINTS
    assert rm.GRIPPER_MAX_OPENING == pytest.approx(2 * 0.04695)
    assert limits.lower[6] == 0.0 and limits.upper[6] == pytest.approx(rm.GRIPPER_MAX_OPENING)
    assert limits.lower[0] == pytest.approx(-2.61799) and limits.upper[1] == pytest.approx(3.66519)
    assert np.allclose(limits.velocity[:6], np.pi) and limits.velocity[6] == pytest.approx(0.2)
    narrowed = rm.joint_limits({"arm": {"velocity": 2.0}, "joint6": {"velocity": 3.0, "lower": -1.0, "upper": 9.0},
                                "gripper": {"velocity": 0.1}})
    assert np.allclose(narrowed.velocity, [2, 2, 2, 2, 2, 3, 0.1])
    assert narrowed.lower[5] == -1.0 and narrowed.upper[5] == pytest.approx(2.0944)   # only narrows
    # The joint's entry wins over its group's whatever their order (a params file's order is the user's)
    joint_first = rm.joint_limits({"joint1": {"velocity": 1.0}, "arm": {"velocity": 2.0}})
    assert np.allclose(joint_first.velocity[:6], [1, 2, 2, 2, 2, 2])
    with pytest.raises(ValueError):
        rm.joint_limits({"joint9": {"velocity": 1.0}})
    with pytest.raises(ValueError):
        rm.joint_limits({"arm": {"speed": 1.0}})
    motion = rm.motion_limits({"joint1": {"acceleration": 3.0}})
    assert motion.names == rm.ALL_JOINTS and motion.acceleration[0] == 3.0 and np.all(motion.jerk > 0)


def test_gripper_opening_conversion():
    for opening in (0.0, 0.03, rm.GRIPPER_MAX_OPENING):
        q7, q8 = rm.finger_positions(opening)
        assert -rm.FINGER_TRAVEL - 1e-12 <= q7 <= 0.0
        assert rm.gripper_opening(q7, q8) == pytest.approx(opening)
    assert rm.finger_positions(1.0) == rm.finger_positions(rm.GRIPPER_MAX_OPENING)
