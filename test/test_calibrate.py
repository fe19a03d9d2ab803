"""Workspace camera calibration: the eye-to-hand core on exact poses and on the stand-in's images, and
``skipvla calibrate-camera`` moving the stand-in arm through the topics against the stand-in camera's
true extrinsics."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from skipvla_ros import calibrate
from skipvla_ros.core import handeye, transforms
from skipvla_ros.runner import node_params
from skipvla_ros.standins import yam_sim


def _pose(rotvec, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = Rotation.from_rotvec(rotvec).as_matrix(), translation
    return t


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))


def test_solve_recovers_the_camera_and_the_mount_from_exact_poses():
    t_base_camera = _pose([2.2, 0.9, -0.4], [0.6, -0.3, 0.5])
    t_tcp_board = _pose([0.3, -1.2, 0.2], [-0.08, -0.05, 0.07])
    tcp = handeye.perturbed_poses(_pose([3.0, 0.2, 0.1], [0.33, -0.05, 0.25]), 10)
    seen = [np.linalg.inv(t_base_camera) @ a @ t_tcp_board for a in tcp]
    cal = handeye.solve(tcp, seen)
    assert np.allclose(cal.t_base_camera, t_base_camera, atol=1e-6)
    assert np.allclose(cal.t_tcp_board, t_tcp_board, atol=1e-6)
    assert cal.translation_residual_m.max() < 1e-6 and cal.rotation_residual_deg.max() < 1e-4
    translation, quaternion = cal.translation_quaternion()
    assert np.allclose(transforms.pose_matrix(translation, quaternion), t_base_camera, atol=1e-6)


def test_solve_refuses_too_few_poses_and_rotations_that_do_not_differ():
    start = _pose([3.0, 0.2, 0.1], [0.33, -0.05, 0.25])
    with pytest.raises(ValueError, match="at least 3"):
        handeye.solve([start] * 2, [start] * 2)
    shifted = [start @ _pose([0, 0, 0], [0.01 * k, 0, 0]) for k in range(5)]
    with pytest.raises(ValueError, match="rotations differ"):
        handeye.solve(shifted, shifted)
    spread = handeye.rotation_spread_deg(handeye.perturbed_poses(start, 6, rotation_deg=20.0))
    assert 25.0 < spread <= 40.0 + 1e-9      # two poses turned 20 deg about different axes
    assert handeye.off_axis_rotation_deg(handeye.perturbed_poses(start, 3)) > 10.0
    small = handeye.perturbed_poses(start, 3, rotation_deg=10.0)          # small, but about spread axes: taken
    handeye.solve(small, small)


def test_solve_refuses_rotations_about_one_axis_only():
    start = _pose([3.0, 0.2, 0.1], [0.33, -0.05, 0.25])
    turned = [start @ _pose([0, 0, np.radians(15 * k)], [0.02 * k, 0.01 * k, 0]) for k in range(6)]
    assert handeye.rotation_spread_deg(turned) == pytest.approx(75.0)
    assert handeye.off_axis_rotation_deg(turned) < 1e-6
    with pytest.raises(ValueError, match="about one axis"):
        handeye.solve(turned, turned)


def test_board_image_prints_at_its_true_size(tmp_path):
    from PIL import Image

    calibrate.write_board_image(handeye.Board(), str(tmp_path / "board.png"))
    image = Image.open(tmp_path / "board.png")
    assert np.allclose(np.array(image.size) / np.array(image.info["dpi"]) * 0.0254, handeye.Board().size_m, rtol=2e-3)


def test_board_parse():
    assert handeye.Board.parse("6x4, 0.03, 0.022, DICT_5X5_100") == handeye.Board(6, 4, 0.03, 0.022, "DICT_5X5_100")
    for bad in ("6x4,0.03", "6x4,0.03,0.04,DICT_4X4_50", "6x4,0.03,0.02,DICT_NOPE"):
        with pytest.raises(ValueError):
            handeye.Board.parse(bad)


def test_board_pose_in_a_stand_in_image_and_a_clear_error_without_the_board():
    sim = yam_sim.YamSim(calibration_board=True)
    try:
        sim._set_joints(yam_sim.BOARD_VIEW_Q, 0.06)
        rgb, _ = sim.render_workspace(1280, 960)
        fx, fy, cx, cy = sim.intrinsics(1280, 960)
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        view = handeye.board_pose(rgb, k, None, handeye.Board())
        truth = np.linalg.inv(sim.workspace_extrinsics()) @ sim.board_pose()
        assert view.corners == 12 and view.reprojection_px < 1.0
        assert np.linalg.norm(view.t_camera_board[:3, 3] - truth[:3, 3]) < 0.005
        assert _angle_deg(view.t_camera_board, truth) < 1.5
        with pytest.raises(handeye.BoardNotFound, match="0 ChArUco corners"):
            handeye.board_pose(np.full_like(rgb, 200), k, None, handeye.Board())
    finally:
        sim.close()


def test_calibrate_camera_on_the_stand_in_finds_its_extrinsics(graph, monkeypatch):
    """With one move that does not come to rest (a command refused, an obstacle): that pose is skipped, the
    pairs collected before it are kept."""
    moves, move = [], calibrate.Session.move

    def third_move_fails(self, q_goal, timeout_s=10.0):
        moves.append(q_goal)
        if len(moves) == 3:
            raise TimeoutError("the arm did not come to rest at the target (off by 0.300 rad)")
        return move(self, q_goal, timeout_s)

    monkeypatch.setattr(calibrate.Session, "move", third_move_fails)
    graph.start("sim_arm", params={"calibration_board": True, "workspace_width": 1280, "workspace_height": 960,
                                   "wrist_width": 64, "wrist_height": 48, "camera_rate_hz": 2.0})
    truth = node_params("sim.yaml", "sim_arm")
    t_true = transforms.pose_matrix(truth["workspace_camera_translation"], truth["workspace_camera_quaternion"])
    with graph.client() as ros:
        lines = []
        summary = calibrate.run(ros, "sim.yaml", poses=8, velocity_scale=0.5, start=yam_sim.BOARD_VIEW_Q,
                                log=lines.append)
    found = transforms.pose_matrix(summary["camera_translation"], summary["camera_quaternion"])
    assert summary["poses"] >= 7, lines     # the start and 8 poses, one of them failed on purpose
    assert 2 in summary["skipped"] and any("pose 2/8: skipped, TimeoutError" in line for line in lines), lines
    assert np.linalg.norm(found[:3, 3] - t_true[:3, 3]) < 0.005, summary
    assert _angle_deg(found, t_true) < 0.5, summary
    assert summary["residual_mm_max"] < 5.0 and summary["residual_deg_max"] < 1.0, summary
    section = yaml.safe_load(calibrate.detector_section(summary))["box_detector"]["ros__parameters"]
    assert section == {k: summary[k] for k in ("camera_translation", "camera_quaternion")}


def test_calibrate_camera_refuses_while_an_arbiter_is_up(graph):
    import rclpy

    graph.start("sim_arm", params={"camera_rate_hz": 0.0})
    with graph.client() as ros:
        arbiter = rclpy.create_node("arbiter", context=ros.context)
        try:
            with pytest.raises(RuntimeError, match="an arbiter is up"):
                calibrate.run(ros, "sim.yaml", log=lambda _: None)
        finally:
            arbiter.destroy_node()
