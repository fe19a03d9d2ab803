"""skipvla_ros.core.yam_conventions: our joint vector against the I2RT SDK's, checked on its MuJoCo model."""

import numpy as np
import pytest

from skipvla_ros.core import robot_model
from skipvla_ros.core.yam_conventions import SDK_GRIPPER_INDEX, SDK_LIMIT_MARGIN, YamConventions

CONV = YamConventions()
STROKE = robot_model.GRIPPER_MAX_OPENING


def test_arm_joints_pass_through_and_gripper_is_normalised():
    q = np.array([0.1, 1.0, 1.2, -0.5, 0.3, -1.5, STROKE / 4])
    sdk = CONV.command_to_sdk(q)
    assert np.array_equal(sdk[:6], q[:6])
    assert sdk[SDK_GRIPPER_INDEX] == pytest.approx(0.25)
    assert np.allclose(CONV.positions_from_sdk(sdk), q)
    assert CONV.command_to_sdk(np.r_[q[:6], 0.0])[6] == 0.0                 # closed
    assert CONV.command_to_sdk(np.r_[q[:6], STROKE])[6] == pytest.approx(1.0)   # fully open
    assert CONV.command_to_sdk(np.r_[q[:6], 1.0])[6] == 1.0                 # beyond the stroke: clipped
    assert CONV.command_to_sdk(np.r_[q[:6], -0.01])[6] == 0.0
    assert CONV.velocities_from_sdk(np.r_[np.zeros(6), -0.5])[6] == pytest.approx(-0.5 * STROKE)
    assert YamConventions(gripper_stroke=0.096).positions_from_sdk(np.r_[q[:6], 1.0])[6] == pytest.approx(0.096)


def test_inputs_are_not_modified_and_sizes_checked():
    q = np.zeros(7)
    q[6] = STROKE
    CONV.command_to_sdk(q)
    assert q[6] == STROKE
    with pytest.raises(ValueError, match="expected 7"):
        CONV.command_to_sdk(np.zeros(6))
    with pytest.raises(ValueError):
        YamConventions(gripper_stroke=0.0)


@pytest.fixture(scope="module")
def sdk_sim():
    get_robot = pytest.importorskip("i2rt.robots.get_robot")
    robot = get_robot.get_yam_robot(sim=True)
    yield robot
    robot.close()


def test_sdk_joint_limits_contain_ours(sdk_sim):
    import mujoco

    ours = robot_model.joint_limits()
    model = mujoco.MjModel.from_xml_path(sdk_sim.xml_path)
    mjcf = np.array([model.joint(name).range for name in robot_model.ARM_JOINTS])
    assert np.allclose(mjcf[:, 0], ours.lower[:6], atol=1e-5) and np.allclose(mjcf[:, 1], ours.upper[:6], atol=1e-5)
    sdk = np.asarray(sdk_sim.get_robot_info()["joint_limits"])
    assert np.allclose(sdk[:, 0], mjcf[:, 0] - SDK_LIMIT_MARGIN) and np.allclose(sdk[:, 1], mjcf[:, 1] + SDK_LIMIT_MARGIN)
    assert list(sdk_sim.get_robot_info()["gripper_limits"]) == [0.0, 1.0]


def test_sdk_arm_joints_have_our_urdf_kinematics(sdk_sim):
    """Same order, signs and zeros: the SDK's MuJoCo model puts the gripper mount where our URDF does."""
    import mujoco
    import pybullet as p
    from scipy.spatial.transform import Rotation

    model = mujoco.MjModel.from_xml_path(sdk_sim.xml_path)
    data = mujoco.MjData(model)
    mount = model.body(robot_model.GRIPPER_LINK).id
    client = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(robot_model.source_urdf()), useFixedBase=True, physicsClientId=client)
        info = [p.getJointInfo(robot, j, physicsClientId=client) for j in range(p.getNumJoints(robot, physicsClientId=client))]
        joints = [[i[1].decode() for i in info].index(n) for n in robot_model.ARM_JOINTS]
        link = [i[12].decode() for i in info].index(robot_model.GRIPPER_LINK)
        limits = robot_model.joint_limits()
        rng = np.random.default_rng(0)
        for _ in range(50):
            q = rng.uniform(limits.lower[:6], limits.upper[:6])
            sdk = CONV.command_to_sdk(np.r_[q, 0.0])
            data.qpos[:6] = sdk[:6]
            mujoco.mj_kinematics(model, data)
            for j, v in zip(joints, q):
                p.resetJointState(robot, j, float(v), physicsClientId=client)
            state = p.getLinkState(robot, link, computeForwardKinematics=True, physicsClientId=client)
            assert np.linalg.norm(np.array(state[4]) - data.xpos[mount]) < 1e-4
            rot = Rotation.from_quat(state[5]).inv() * Rotation.from_quat(data.xquat[mount][[1, 2, 3, 0]])
            assert rot.magnitude() < 1e-3
    finally:
        p.disconnect(client)


def test_sdk_gripper_command_opens_the_model_fingers_by_our_opening(sdk_sim):
    """SDK gripper 0 = closed, 1 = open: the pad gap of the SDK's MuJoCo fingers matches our metres."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(sdk_sim.xml_path)
    data = mujoco.MjData(model)
    lo, hi = model.joint("joint7").range   # SimRobot maps the SDK's [0, 1] onto this range; joint8 mirrors it

    def pad_gap() -> float:
        mujoco.mj_kinematics(model, data)
        frame = model.body(robot_model.GRIPPER_LINK).id
        rot, origin = data.xmat[frame].reshape(3, 3), data.xpos[frame]
        pads = []
        for body in ("tip_left", "tip_right"):
            geom = next(g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(body).id)
            mesh = model.geom_dataid[geom]
            v = model.mesh_vert[model.mesh_vertadr[mesh]:model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
            local = (v @ data.geom_xmat[geom].reshape(3, 3).T + data.geom_xpos[geom] - origin) @ rot
            pads.append(local[local[:, 2] > 0.125, 0])   # the distal pads, along the closing axis (x)
        left, right = pads
        return float(max(left.min() - right.max(), right.min() - left.max()))

    for opening in (0.0, 0.03, STROKE):
        u = CONV.command_to_sdk(np.r_[np.zeros(6), opening])[6]
        data.qpos[:] = 0.0
        data.qpos[model.joint("joint7").qposadr[0]] = data.qpos[model.joint("joint8").qposadr[0]] = lo + u * (hi - lo)
        assert pad_gap() == pytest.approx(opening, abs=2e-3), f"opening {opening}"
