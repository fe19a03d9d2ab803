"""The PyBullet YAM stand-in: layouts, grasping, task predicates, cameras, snapshots."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import Kinematics
from skipvla_ros.standins import yam_sim
from skipvla_ros.standins.yam_sim import BLOCK_SIZE, BOX_SIZE, YamSim


@pytest.fixture(scope="module")
def sim():
    s = YamSim(task="single", seed=0)
    yield s
    s.close()


@pytest.fixture(scope="module")
def kin():
    k = Kinematics()
    yield k
    k.close()


def _by_name(sim):
    return {o.name: o for o in sim.objects()}


def test_layouts_differ_by_seed_and_are_reachable(sim, kin):
    """Every block can be grasped and hovered over (also with two blocks stacked on it), the box
    hovered over; blocks apart from each other and from the box."""
    layouts = []
    for seed in range(12):
        sim.reset(seed)
        objs = _by_name(sim)
        layouts.append(np.concatenate([o.position for o in objs.values()]))
        blocks = [o for o in objs.values() if o.kind == "block"]
        for i, b in enumerate(blocks):
            assert b.position[2] == pytest.approx(BLOCK_SIZE / 2, abs=2e-3)
            for other in blocks[i + 1:]:
                assert np.linalg.norm(b.position[:2] - other.position[:2]) >= yam_sim.MIN_BLOCK_DISTANCE
            assert np.linalg.norm(b.position[:2] - objs["box"].position[:2]) > BOX_SIZE[0] / 2 + 0.05
            for z in (b.position[2], BLOCK_SIZE + 0.08, 2 * BLOCK_SIZE + 0.08):
                assert kin.ik_top_down([*b.position[:2], z], 0.0) is not None, (seed, b.name, z)
        assert kin.ik_top_down([*objs["box"].position[:2], BOX_SIZE[2] + 0.08], 0.0) is not None
    assert len({tuple(np.round(l, 4)) for l in layouts}) == len(layouts)
    sim.reset(3)
    again = np.concatenate([o.position for o in sim.objects()])
    np.testing.assert_allclose(again, layouts[3], atol=1e-6)
    sim.reset()
    assert sim.seed == 4


def test_reset_puts_arm_home_gripper_open(sim):
    sim.reset(1)
    q = sim.joint_positions()
    np.testing.assert_allclose(q[:6], yam_sim.HOME_Q, atol=1e-9)
    assert q[6] == pytest.approx(robot_model.GRIPPER_MAX_OPENING)
    assert sim.joint_velocities().shape == (7,)


def test_arm_tracks_position_target(sim):
    sim.reset(2)
    target = np.array(yam_sim.HOME_Q) + np.array([0.2, -0.1, 0.1, 0.1, 0.2, -0.3])
    q0 = sim.joint_positions()[:6]
    for i in range(1, 241):
        sim.set_arm_target(q0 + (target - q0) * i / 240)
        sim.step()
    sim.step(120)
    assert np.max(np.abs(sim.joint_positions()[:6] - target)) < 1e-3


def _move(sim, q_goal, seconds):
    q0 = sim.joint_positions()[:6]
    n = int(seconds / sim.time_step)
    for i in range(1, n + 1):
        sim.set_arm_target(q0 + (q_goal - q0) * i / n)
        sim.step()
    sim.step(24)


def test_scripted_grasp_lifts_block(sim, kin):
    sim.reset(5)
    block = _by_name(sim)["red_block"]
    yaw = Rotation.from_quat(block.quat_xyzw).as_euler("xyz")[2]
    seeds = [sim.joint_positions()[:6]]
    hover, yaw = kin.ik_top_down(block.position + [0, 0, 0.1], yaw, seeds=seeds)
    grasp, _ = kin.ik_top_down(block.position + [0, 0, 0.002], yaw, seeds=[hover], symmetry=1)
    _move(sim, hover, 1.5)
    sim.set_gripper_target(0.07)
    sim.step(60)
    _move(sim, grasp, 1.0)
    sim.set_gripper_target(0.0)
    sim.step(100)
    assert 0.035 < sim.joint_positions()[6] < 0.05   # stopped by the block
    _move(sim, hover, 1.0)
    lifted = _by_name(sim)["red_block"]
    assert lifted.position[2] > BLOCK_SIZE / 2 + 0.08
    assert np.linalg.norm(lifted.position - sim.tcp_pose()[0]) < 0.01
    assert not sim.task_success()


def test_success_predicates_on_constructed_states():
    sim = YamSim(task="single", seed=0, colour="green")
    try:
        box = _by_name(sim)["box"]
        assert sim.task_text() == "put the green block in the box" and not sim.task_success()
        sim.set_object_pose("green_block", box.position + [0.02, -0.03, -BOX_SIZE[2] / 2 + 0.01 + BLOCK_SIZE / 2])
        sim.step(30)
        assert sim.task_success()
        sim.task = "multi"
        assert "red block and the blue block" in sim.task_text() and not sim.task_success()
        sim.set_object_pose("red_block", box.position + [-0.035, 0.035, -BOX_SIZE[2] / 2 + 0.01 + BLOCK_SIZE / 2])
        sim.set_object_pose("blue_block", box.position + [0.035, 0.035, -BOX_SIZE[2] / 2 + 0.01 + BLOCK_SIZE / 2])
        sim.step(30)
        assert sim.task_success()
        sim.set_object_pose("blue_block", box.position + [0.0, 0.2, 0.0])   # beside the box
        sim.step(60)
        assert not sim.task_success()
        sim.task = "stack"
        assert not sim.task_success()
        base = np.array([0.3, 0.0, BLOCK_SIZE / 2])
        for i, name in enumerate(("blue_block", "red_block", "green_block")):
            sim.set_object_pose(name, base + [0.003 * i, 0.0, i * BLOCK_SIZE + 1e-4])
        sim.step(60)
        assert sim.task_success()
        sim.set_object_pose("green_block", base + [0.0, 0.1, 0.0])
        sim.step(30)
        assert not sim.task_success()
    finally:
        sim.close()


def test_cameras(sim):
    sim.reset(0)
    rgb, depth = sim.render_workspace(160, 120)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
    assert depth.shape == (120, 160) and depth.dtype == np.float32
    wrist = sim.render_wrist(96, 64)
    assert wrist.shape == (64, 96, 3) and wrist.dtype == np.uint8
    fx, fy, cx, cy = sim.intrinsics(160, 120)
    t = sim.workspace_extrinsics()
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
    # each block projects to a pixel of its colour, at the depth of its visible surface
    for obj in sim.objects():
        if obj.kind != "block":
            continue
        top = np.linalg.inv(t) @ np.append(obj.position + [0, 0, BLOCK_SIZE / 2], 1.0)
        u, v = fx * top[0] / top[2] + cx, fy * top[1] / top[2] + cy
        px = rgb[int(round(v)), int(round(u))].astype(int)
        want = (np.array(obj.colour[:3]) * 255).astype(int)
        assert np.argmax(px) == np.argmax(want), obj.name
        assert abs(depth[int(round(v)), int(round(u))] - top[2]) < 0.03
    # the table's depth matches the geometry where nothing stands on it: a pixel near the bottom edge
    ray = np.linalg.inv(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])) @ np.array([80, 115, 1.0])
    d_world = t[:3, :3] @ ray
    z_along = -t[2, 3] / d_world[2]       # ray parameter where it meets z = 0 (ray has unit z in camera)
    assert abs(depth[115, 80] - z_along) < 0.005


def test_snapshot_round_trip(sim):
    sim.reset(6)
    sim.set_arm_target(np.array(yam_sim.HOME_Q) + 0.2)
    sim.set_gripper_target(0.03)
    sim.step(120)
    snap = sim.snapshot()
    mirror = YamSim(task="stack", seed=99)
    try:
        mirror.apply_snapshot(snap)
        np.testing.assert_allclose(mirror.joint_positions(), sim.joint_positions(), atol=1e-9)
        for a, b in zip(sim.objects(), mirror.objects()):
            assert a.name == b.name
            np.testing.assert_allclose(a.position, b.position, atol=1e-9)
            np.testing.assert_allclose(a.quat_xyzw, b.quat_xyzw, atol=1e-9)
        assert mirror.task == "single" and mirror.seed == 6
        np.testing.assert_array_equal(mirror.render_workspace(64, 48)[0], sim.render_workspace(64, 48)[0])
        np.testing.assert_array_equal(mirror.render_wrist(64, 48), sim.render_wrist(64, 48))
    finally:
        mirror.close()
