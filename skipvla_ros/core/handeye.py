"""Workspace camera extrinsics from a ChArUco board on the gripper: eye-to-hand calibration (no rclpy).

The camera is fixed and a ChArUco board is fixed to the gripper; how the board is mounted need not be
known. At each of several arm poses, the TCP pose in the base frame (forward kinematics of the joint state)
and the board's pose in the colour image (its ChArUco corners, ``cv2.solvePnP`` with the camera_info
intrinsics) make a pair. OpenCV's ``calibrateHandEye``, given the inverted TCP poses (its eye-to-hand use),
solves for T_base_camera_optical, and the board's pose on the TCP follows. The residuals say how well the
pairs agree: at each pose, the board as the camera sees it against the board as the TCP carries it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from skipvla_ros.core import transforms

METHODS = {"park": cv2.CALIB_HAND_EYE_PARK, "tsai": cv2.CALIB_HAND_EYE_TSAI, "horaud": cv2.CALIB_HAND_EYE_HORAUD,
           "andreff": cv2.CALIB_HAND_EYE_ANDREFF, "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


class BoardNotFound(ValueError):
    """The board is not seen well enough in an image to give its pose; the message says why."""


@dataclass(frozen=True)
class Board:
    """A ChArUco board: ``squares_x`` by ``squares_y`` chessboard squares of ``square_m`` [m], ArUco markers
    of ``marker_m`` [m] from ``dictionary`` (a ``cv2.aruco.DICT_*`` name) in the white ones. Print it with
    :meth:`image` at its true size."""
    squares_x: int = 5
    squares_y: int = 4
    square_m: float = 0.035
    marker_m: float = 0.026
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2:
            raise ValueError("a ChArUco board has at least 2 x 2 squares")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError("marker_m must be > 0 and smaller than square_m")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (a cv2.aruco.DICT_* name)")

    @classmethod
    def parse(cls, text: str) -> "Board":
        """From ``SXxSY,SQUARE_M,MARKER_M,DICTIONARY``, e.g. ``5x4,0.035,0.026,DICT_4X4_50`` (the default)."""
        try:
            squares, square, marker, dictionary = (s.strip() for s in text.split(","))
            sx, sy = (int(v) for v in squares.lower().split("x"))
            return cls(sx, sy, float(square), float(marker), dictionary)
        except ValueError as exc:
            raise ValueError(f"board {text!r}: expected SXxSY,SQUARE_M,MARKER_M,DICTIONARY ({exc})") from None

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @cached_property
    def cv(self) -> "cv2.aruco.CharucoBoard":
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    @cached_property
    def detector(self) -> "cv2.aruco.CharucoDetector":
        return cv2.aruco.CharucoDetector(self.cv)

    def image(self, px_per_square: int = 100) -> np.ndarray:
        """The board as a grayscale image [H, W] uint8, no margin (``squares_y`` rows of squares)."""
        return self.cv.generateImage((self.squares_x * px_per_square, self.squares_y * px_per_square), marginSize=0)


@dataclass
class BoardView:
    t_camera_board: np.ndarray      # [4, 4] the board frame in the camera's optical frame
    corners: int                    # ChArUco corners used
    reprojection_px: float          # RMS reprojection error of those corners


def board_pose(image: np.ndarray, camera_matrix: np.ndarray, dist_coeffs: np.ndarray | None, board: Board,
               min_corners: int = 6) -> BoardView:
    """The board's pose in a colour (RGB) or grayscale image; BoardNotFound with the reason when fewer than
    ``min_corners`` corners are seen, or they lie on one line of the board (no pose from them)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = board.detector.detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n < min_corners:
        raise BoardNotFound(f"{n} ChArUco corners seen, at least {min_corners} needed")
    rows, cols = np.divmod(ids.ravel(), board.squares_x - 1)
    if len(set(rows.tolist())) < 2 or len(set(cols.tolist())) < 2:
        raise BoardNotFound(f"the {n} corners seen lie on one line of the board")
    obj, img = board.cv.matchImagePoints(corners, ids)
    dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.asarray(camera_matrix, float), dist)
    if not ok:
        raise BoardNotFound("solvePnP found no pose for the corners seen")
    projected, _ = cv2.projectPoints(obj, rvec, tvec, np.asarray(camera_matrix, float), dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return BoardView(t, n, rms)


@dataclass
class Calibration:
    t_base_camera: np.ndarray               # [4, 4] T_base_camera_optical
    t_tcp_board: np.ndarray                 # [4, 4] the board on the TCP
    translation_residual_m: np.ndarray      # [N] per pose: board seen against board carried
    rotation_residual_deg: np.ndarray       # [N]

    def translation_quaternion(self) -> tuple[list[float], list[float]]:
        """T_base_camera_optical as (translation [m], quaternion x y z w), as box_detector reads them."""
        t, q = transforms.matrix_pose(self.t_base_camera)
        return t.tolist(), (q if q[3] >= 0 else -q).tolist()


def rotation_spread_deg(poses) -> float:
    """The largest rotation [deg] between any two of ``poses`` [N, 4, 4]."""
    rots = Rotation.from_matrix(np.asarray([t[:3, :3] for t in poses]))
    return max((float(np.degrees((rots[i].inv() * rots[j]).magnitude())) for i in range(len(rots))
                for j in range(i + 1, len(rots))), default=0.0)


def off_axis_rotation_deg(poses) -> float:
    """How far [deg] the rotations of ``poses`` [N, 4, 4] from the first turn about any axis but their main
    one: 0 when all turn about one axis, the case where hand-eye calibration has no unique answer."""
    rots = Rotation.from_matrix(np.asarray([t[:3, :3] for t in poses]))
    rotvecs = np.degrees((rots[0].inv() * rots[1:]).as_rotvec()).reshape(-1, 3)
    if not np.any(rotvecs):
        return 0.0
    main = np.linalg.svd(rotvecs)[2][0]
    return float(np.linalg.norm(rotvecs - np.outer(rotvecs @ main, main), axis=1).max())


def solve(t_base_tcp, t_camera_board, method: str = "park", min_rotation_deg: float = 10.0) -> Calibration:
    """T_base_camera_optical from N >= 3 pairs of TCP poses in the base frame and board poses in the camera
    frame [4, 4] each, taken at the same instants. The TCP rotations must differ by ``min_rotation_deg``
    at least, about more than one axis (:func:`off_axis_rotation_deg`, :func:`perturbed_poses`), or the problem
    has no unique answer."""
    t_base_tcp = [np.asarray(t, float) for t in t_base_tcp]
    t_camera_board = [np.asarray(t, float) for t in t_camera_board]
    if len(t_base_tcp) != len(t_camera_board):
        raise ValueError("as many TCP poses as board poses are needed")
    if len(t_base_tcp) < 3:
        raise ValueError(f"{len(t_base_tcp)} poses: at least 3 are needed")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: one of {sorted(METHODS)}")
    spread = rotation_spread_deg(t_base_tcp)
    if spread < min_rotation_deg:
        raise ValueError(f"the TCP rotations differ by {spread:.1f} deg at most, {min_rotation_deg:.0f} needed")
    off_axis = off_axis_rotation_deg(t_base_tcp)     # about the rotation's own size, the spread about twice it
    if off_axis < min_rotation_deg / 2:
        raise ValueError(f"the TCP rotations turn about one axis: {off_axis:.1f} deg about any other at most,"
                         f" {min_rotation_deg / 2:.0f} needed")
    t_tcp_base = [np.linalg.inv(t) for t in t_base_tcp]
    r, t = cv2.calibrateHandEye([x[:3, :3] for x in t_tcp_base], [x[:3, 3] for x in t_tcp_base],
                                [x[:3, :3] for x in t_camera_board], [x[:3, 3] for x in t_camera_board],
                                method=METHODS[method])
    t_base_camera = np.eye(4)
    t_base_camera[:3, :3], t_base_camera[:3, 3] = r, np.ravel(t)
    seen = [t_base_camera @ b for b in t_camera_board]                      # the board in base, per pose
    on_tcp = [np.linalg.inv(a) @ s for a, s in zip(t_base_tcp, seen)]
    t_tcp_board = np.eye(4)
    t_tcp_board[:3, :3] = Rotation.from_matrix(np.asarray([x[:3, :3] for x in on_tcp])).mean().as_matrix()
    t_tcp_board[:3, 3] = np.mean([x[:3, 3] for x in on_tcp], axis=0)
    carried = [a @ t_tcp_board for a in t_base_tcp]
    dt = np.array([np.linalg.norm(c[:3, 3] - s[:3, 3]) for c, s in zip(carried, seen)])
    dr = np.array([np.degrees(Rotation.from_matrix(c[:3, :3].T @ s[:3, :3]).magnitude())
                   for c, s in zip(carried, seen)])
    return Calibration(t_base_camera, t_tcp_board, dt, dr)


def perturbed_poses(t_base_tcp: np.ndarray, n: int, rotation_deg: float = 20.0, translation_m: float = 0.04,
                    seed: int = 0) -> list[np.ndarray]:
    """``n`` TCP poses [4, 4] around ``t_base_tcp``: each turned by ``rotation_deg`` about an axis of the TCP
    frame, the axes spread evenly over the sphere (so the rotations span all three), and shifted by up to
    ``translation_m`` along each base axis."""
    rng = np.random.default_rng(seed)
    t_base_tcp = np.asarray(t_base_tcp, float)
    poses = []
    for k in range(n):
        z = 1.0 - 2.0 * (k + 0.5) / n                       # a Fibonacci sphere of axes
        phi = k * np.pi * (3.0 - np.sqrt(5.0))
        axis = np.array([np.sqrt(1.0 - z * z) * np.cos(phi), np.sqrt(1.0 - z * z) * np.sin(phi), z])
        pose = np.eye(4)
        pose[:3, :3] = t_base_tcp[:3, :3] @ Rotation.from_rotvec(np.radians(rotation_deg) * axis).as_matrix()
        pose[:3, 3] = t_base_tcp[:3, 3] + rng.uniform(-translation_m, translation_m, 3)
        poses.append(pose)
    return poses
