"""STAND-IN: the PyBullet YAM world (no rclpy), in place of the real arm, table and cameras.

A table with the YAM arm (the corrected URDF of :mod:`skipvla_ros.core.robot_model`) at the origin of the
``base`` frame (z up, the table top at z = 0), three 4 cm blocks (red, green, blue) and an open box (a
tray with walls). :meth:`YamSim.reset` draws a layout from a seed: every object within the arm's
top-down reach in front of it, blocks apart from each other and from the box so that the open fingers
fit between them.

Tasks, with success predicates from the physics state (:meth:`YamSim.task_success`):

- ``single``: "put the <colour> block in the box";
- ``multi``: "put the red block and the blue block in the box";
- ``stack``: "stack the blocks into a tower" (all three, one on another, anywhere).

Joints are driven by position control with realistic efforts (:meth:`set_arm_target`,
:meth:`set_gripper_target`); :meth:`step` advances physics. Cameras use PyBullet's TinyRenderer: a
workspace RGB-D camera (extrinsics from ``camera_config``) and a wrist colour camera riding on the
gripper, both with ROS optical frames (z forward, x right, y down). :meth:`snapshot` /
:meth:`apply_snapshot` mirror the state into another instance (a render worker) without stepping it.
With ``calibration_board``, a ChArUco board (:class:`skipvla_ros.core.handeye.Board`, the default one) is
held by the gripper at :data:`BOARD_MOUNT`, seen by the cameras only (no collision, no mass): the stand-in
for a calibration session of ``skipvla calibrate-camera``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from skipvla_ros.core import handeye, robot_model, transforms

TASKS = ("single", "multi", "stack")
COLOURS = {"red": (0.85, 0.12, 0.1, 1.0), "green": (0.1, 0.65, 0.2, 1.0), "blue": (0.1, 0.25, 0.85, 1.0)}
MULTI_COLOURS = ("red", "blue")
BLOCK_SIZE = 0.04          # [m] edge of the cubes
BLOCK_MASS = 0.05          # [kg]
BOX_SIZE = (0.16, 0.16, 0.05)   # [m] outer extents of the open box (tray)
BOX_WALL = 0.01            # [m] wall and floor thickness
BOX_MASS = 0.4             # [kg]
BOX_COLOUR = (0.62, 0.45, 0.28, 1.0)
TABLE_COLOUR = (0.72, 0.72, 0.70, 1.0)
TABLE_EXTENTS = (1.2, 1.4, 0.05)   # [m] table top, its top face at z = 0
TABLE_CENTRE_X = 0.3
FRICTION = 1.0
SPINNING_FRICTION = 0.02   # [m] torsional friction of the finger pads and blocks: a grasped block does not pivot
HOME_Q = (0.0, 1.0, 1.0, -np.pi / 2, 0.0, -np.pi / 2)  # arm ready pose: TCP top-down at (0.12, 0, 0.15)
# T_tcp_board of the calibration board (its OpenCV frame: origin at a corner, x, y along its edges, z into
# it): beside the fingers on the TCP's -y side, facing out, centred on the closing axis (x) and on the TCP.
BOARD_MOUNT = np.array([[1.0, 0.0, 0.0, -0.0875],
                        [0.0, 0.0, 1.0, -0.05],
                        [0.0, -1.0, 0.0, 0.07],
                        [0.0, 0.0, 0.0, 1.0]])
# Arm joints [rad] where the default workspace camera sees the whole board, its face towards the camera,
# the TCP at (0.33, -0.05, 0.25): a calibration session's start pose on the stand-in.
BOARD_VIEW_Q = (0.089, 1.326, 1.342, -0.992, 0.493, 0.61)

# Layout region (polar about the base z axis, in front of the arm): within top-down reach up to the
# hover heights the expert uses (checked by test_yam_sim over many seeds).
BLOCK_RADIUS = (0.20, 0.38)
BOX_RADIUS = (0.24, 0.34)
LAYOUT_ANGLE = (-1.0, 1.0)       # [rad]
MIN_BLOCK_DISTANCE = 0.09        # [m] between block centres
MIN_BLOCK_BOX_GAP = 0.06         # [m] from a block centre to the box's outer footprint

DEFAULT_CAMERA = {
    "position": [0.58, -0.25, 0.55],   # [m] in base: in front of the arm, a little to the side, above
    "look_at": [0.20, 0.0, 0.0],
    "up": [0.0, 0.0, 1.0],
    "fov_deg": 55.0,                    # vertical field of view of the workspace camera
    "near": 0.05, "far": 3.0,           # [m] clip planes; depth beyond far is 0 (no return)
    "wrist_fov_deg": 70.0,
    "wrist_offset": [0.0, -0.075, 0.02],  # [m] camera origin in the gripper mount frame (y is down)
    "wrist_tilt_deg": 25.0,               # pitch of the wrist camera towards the fingers
}


@dataclass
class SimObject:
    name: str                      # "red_block", "green_block", "blue_block", "box"
    kind: str                      # "block" | "box"
    colour: tuple                  # rgba in [0, 1]
    position: np.ndarray           # [3] centre of the extents, base frame [m]
    quat_xyzw: np.ndarray          # [4]
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3] full extents [m]


def task_text(task: str, colour: str = "red") -> str:
    """The language instruction of a task."""
    if task == "single":
        return f"put the {colour} block in the box"
    if task == "multi":
        return f"put the {MULTI_COLOURS[0]} block and the {MULTI_COLOURS[1]} block in the box"
    if task == "stack":
        return "stack the blocks into a tower"
    raise ValueError(f"unknown task {task!r}; one of {TASKS}")


def box_gap(xy, box_xy, box_yaw: float) -> float:
    """Distance [m] in the table plane from ``xy`` to the box's outer footprint (-1 inside it)."""
    rot = np.array([[np.cos(box_yaw), np.sin(box_yaw)], [-np.sin(box_yaw), np.cos(box_yaw)]])
    local = np.abs(rot @ (np.asarray(xy) - box_xy)) - np.array(BOX_SIZE[:2]) / 2
    return float(np.linalg.norm(np.maximum(local, 0.0))) if np.any(local > 0) else -1.0


def stacked(positions) -> bool:
    """Block centres [m], bottom to top, form a tower: the lowest on the table, each within half a block (in
    the table plane) of the one below it and one block higher (+-1 cm)."""
    if abs(positions[0][2] - BLOCK_SIZE / 2) > 0.01:
        return False
    return all(np.linalg.norm(upper[:2] - lower[:2]) <= BLOCK_SIZE / 2 and abs(upper[2] - lower[2] - BLOCK_SIZE) <= 0.01
               for lower, upper in zip(positions, positions[1:]))


def _look_at(position, look_at, up) -> np.ndarray:
    """T_base_optical of a camera at ``position`` looking at ``look_at`` (ROS optical: z forward, x right, y down)."""
    position, look_at, up = (np.asarray(v, float) for v in (position, look_at, up))
    z = look_at - position
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera_config: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, :3] = np.column_stack([x, y, z])
    t[:3, 3] = position
    return t


def _pose_matrix(pos, quat) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(quat).as_matrix()
    t[:3, 3] = pos
    return t


class YamSim(robot_model.PyBulletClient):
    """STAND-IN PyBullet world of the YAM arm; see the module docstring."""

    def __init__(self, task: str = "single", seed: int = 0, colour: str = "red", time_step: float = 1.0 / 240.0,
                 gui: bool = False, camera_config: dict | None = None, calibration_board: bool = False):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; one of {TASKS}")
        if colour not in COLOURS:
            raise ValueError(f"unknown colour {colour!r}; one of {tuple(COLOURS)}")
        unknown = set(camera_config or {}) - set(DEFAULT_CAMERA) - {"T_base_camera"}
        if unknown:
            raise ValueError(f"camera_config: unknown keys {sorted(unknown)}")
        self.task, self.colour, self.time_step = task, colour, float(time_step)
        self.camera = {**DEFAULT_CAMERA, **(camera_config or {})}
        if "T_base_camera" in self.camera:
            self._t_base_cam = np.asarray(self.camera["T_base_camera"], float).reshape(4, 4)
        else:
            self._t_base_cam = _look_at(self.camera["position"], self.camera["look_at"], self.camera["up"])
        self._client = p.connect(p.GUI if gui else p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self._client)
        p.setTimeStep(self.time_step, physicsClientId=self._client)
        self._build()
        self._board = self._make_board() if calibration_board else None
        self.seed = int(seed)
        self.time = 0.0
        self._layout(self.seed)

    # ----------------------------------------------------------------- world
    def _build(self) -> None:
        c = self._client
        half = np.array(TABLE_EXTENTS) / 2
        self._table = p.createMultiBody(
            0.0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=c),
            p.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=TABLE_COLOUR, physicsClientId=c),
            basePosition=[TABLE_CENTRE_X, 0.0, -half[2]], physicsClientId=c)
        p.changeDynamics(self._table, -1, lateralFriction=FRICTION, physicsClientId=c)
        self._robot = p.loadURDF(str(robot_model.corrected_urdf()), useFixedBase=True,
                                 flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        joints = {p.getJointInfo(self._robot, j, physicsClientId=c)[1].decode(): j
                  for j in range(p.getNumJoints(self._robot, physicsClientId=c))}
        links = {p.getJointInfo(self._robot, j, physicsClientId=c)[12].decode(): j for j in joints.values()}
        self._arm = [joints[n] for n in robot_model.ARM_JOINTS]
        self._fingers = [joints[n] for n in robot_model.FINGER_JOINTS]
        self._gripper_link = links[robot_model.GRIPPER_LINK]
        self._tcp_link = links[robot_model.TCP_LINK]
        for j in self._fingers:
            p.changeDynamics(self._robot, j, lateralFriction=FRICTION, spinningFriction=SPINNING_FRICTION,
                             physicsClientId=c)
        # The fingers are one mechanism: a gear constraint keeps joint8 = joint7, otherwise two
        # force-saturated fingers squeezing a block let it drift sideways between them.
        gear = p.createConstraint(self._robot, self._fingers[0], self._robot, self._fingers[1], p.JOINT_GEAR,
                                  [0, 1, 0], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        p.changeConstraint(gear, gearRatio=-1, maxForce=10 * robot_model.FINGER_FORCE, erp=0.2, physicsClientId=c)
        self._limits = robot_model.joint_limits()
        half = BLOCK_SIZE / 2
        self._blocks = {}
        for name, rgba in COLOURS.items():
            body = p.createMultiBody(
                BLOCK_MASS, p.createCollisionShape(p.GEOM_BOX, halfExtents=[half] * 3, physicsClientId=c),
                p.createVisualShape(p.GEOM_BOX, halfExtents=[half] * 3, rgbaColor=rgba, physicsClientId=c),
                basePosition=[0, 0, half], physicsClientId=c)
            p.changeDynamics(body, -1, lateralFriction=FRICTION, spinningFriction=SPINNING_FRICTION, physicsClientId=c)
            self._blocks[name] = body
        self._box = self._make_box()

    def _make_board(self) -> int:
        """A textured quad of the default ChArUco board in its OpenCV frame, its face on the -z side."""
        board = handeye.Board()
        w, h = board.size_m
        fd, path = tempfile.mkstemp(suffix=".png")
        os.close(fd)
        try:
            import cv2

            cv2.imwrite(path, board.image())
            texture = p.loadTexture(path, physicsClientId=self._client)
        finally:
            os.unlink(path)
        shape = p.createVisualShape(p.GEOM_MESH, vertices=[[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]],
                                    indices=[0, 2, 1, 0, 3, 2], uvs=[[0, 1], [1, 1], [1, 0], [0, 0]],
                                    normals=[[0, 0, -1]] * 4, physicsClientId=self._client)
        body = p.createMultiBody(0.0, -1, shape, physicsClientId=self._client)
        p.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=self._client)
        return body

    def board_pose(self) -> np.ndarray:
        """T_base_board [4, 4] of the calibration board now (ground truth; only with ``calibration_board``)."""
        return _pose_matrix(*self.tcp_pose()) @ BOARD_MOUNT

    def _make_box(self) -> int:
        c = self._client
        sx, sy, sz = (s / 2 for s in BOX_SIZE)
        w = BOX_WALL / 2
        # floor, then the walls at -x, +x, -y, +y; positions relative to the centre of the extents
        halves = [[sx, sy, w], [w, sy, sz], [w, sy, sz], [sx, w, sz], [sx, w, sz]]
        offsets = [[0, 0, -sz + w], [-sx + w, 0, 0], [sx - w, 0, 0], [0, -sy + w, 0], [0, sy - w, 0]]
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 5, halfExtents=halves, collisionFramePositions=offsets,
                                          physicsClientId=c)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * 5, halfExtents=halves, visualFramePositions=offsets,
                                       rgbaColors=[BOX_COLOUR] * 5, physicsClientId=c)
        body = p.createMultiBody(BOX_MASS, col, vis, basePosition=[0.3, 0, sz], physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=FRICTION, physicsClientId=c)
        return body

    def _draw_layout(self, seed: int):
        """(box (x, y, yaw), {colour: (x, y, yaw)}) drawn from ``seed`` by rejection sampling."""
        rng = np.random.default_rng(seed)

        def polar(radius):
            r, a = rng.uniform(*radius), rng.uniform(*LAYOUT_ANGLE)
            return np.array([r * np.cos(a), r * np.sin(a)])

        for _ in range(1000):
            box_xy, box_yaw = polar(BOX_RADIUS), rng.uniform(-np.pi / 4, np.pi / 4)
            blocks = {}
            for name in COLOURS:
                for _ in range(200):
                    xy = polar(BLOCK_RADIUS)
                    if box_gap(xy, box_xy, box_yaw) < MIN_BLOCK_BOX_GAP:
                        continue
                    if any(np.linalg.norm(xy - b[:2]) < MIN_BLOCK_DISTANCE for b in blocks.values()):
                        continue
                    blocks[name] = np.array([xy[0], xy[1], rng.uniform(-np.pi / 4, np.pi / 4)])
                    break
            if len(blocks) == len(COLOURS):
                return np.array([box_xy[0], box_xy[1], box_yaw]), blocks
        raise RuntimeError(f"no layout found for seed {seed}")

    def _layout(self, seed: int) -> None:
        c = self._client
        box, blocks = self._draw_layout(seed)
        quat = lambda yaw: p.getQuaternionFromEuler([0, 0, float(yaw)])  # noqa: E731
        p.resetBasePositionAndOrientation(self._box, [box[0], box[1], BOX_SIZE[2] / 2 + 1e-4], quat(box[2]),
                                          physicsClientId=c)
        p.resetBaseVelocity(self._box, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for name, (x, y, yaw) in blocks.items():
            p.resetBasePositionAndOrientation(self._blocks[name], [x, y, BLOCK_SIZE / 2 + 1e-4], quat(yaw),
                                              physicsClientId=c)
            p.resetBaseVelocity(self._blocks[name], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._set_joints(np.array(HOME_Q), robot_model.GRIPPER_MAX_OPENING)
        self.set_arm_target(HOME_Q)
        self.set_gripper_target(robot_model.GRIPPER_MAX_OPENING)

    def _set_joints(self, q_arm, opening) -> None:
        for j, q in zip(self._arm, q_arm):
            p.resetJointState(self._robot, j, float(q), 0.0, physicsClientId=self._client)
        for j, q in zip(self._fingers, robot_model.finger_positions(opening)):
            p.resetJointState(self._robot, j, q, 0.0, physicsClientId=self._client)

    def reset(self, seed: int | None = None) -> None:
        """A new layout from ``seed`` (the next seed if None); the arm at :data:`HOME_Q`, gripper open."""
        self.seed = self.seed + 1 if seed is None else int(seed)
        self.time = 0.0
        self._layout(self.seed)

    # ----------------------------------------------------------------- control and state
    def set_arm_target(self, q) -> None:
        """Position targets of the 6 arm joints [rad] (clipped to the limits)."""
        q = np.clip(np.asarray(q, float).reshape(6), self._limits.lower[:6], self._limits.upper[:6])
        p.setJointMotorControlArray(self._robot, self._arm, p.POSITION_CONTROL, targetPositions=q.tolist(),
                                    forces=list(robot_model.ARM_EFFORT), physicsClientId=self._client)

    def set_gripper_target(self, opening_m: float) -> None:
        """Target opening between the fingertips [m] (0 = closed; clipped to the travel). The fingers
        move at the gripper's velocity limit and squeeze with :data:`robot_model.FINGER_FORCE`."""
        for j, q in zip(self._fingers, robot_model.finger_positions(opening_m)):
            p.setJointMotorControl2(self._robot, j, p.POSITION_CONTROL, targetPosition=q,
                                    force=robot_model.FINGER_FORCE,
                                    maxVelocity=float(self._limits.velocity[6]) / 2, physicsClientId=self._client)

    def step(self, n: int = 1) -> None:
        for _ in range(int(n)):
            p.stepSimulation(physicsClientId=self._client)
        self.time += n * self.time_step

    def _joint_states(self):
        return p.getJointStates(self._robot, self._arm + self._fingers, physicsClientId=self._client)

    def joint_positions(self) -> np.ndarray:
        """[7]: the 6 arm joints [rad] and the gripper opening [m]."""
        s = self._joint_states()
        return np.array([x[0] for x in s[:6]] + [robot_model.gripper_opening(s[6][0], s[7][0])])

    def joint_velocities(self) -> np.ndarray:
        """[7]: the 6 arm joint velocities [rad/s] and the opening rate [m/s]."""
        s = self._joint_states()
        return np.array([x[1] for x in s[:6]] + [-(s[6][1] + s[7][1])])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [3] and quaternion xyzw [4] in the base frame (from the physics state)."""
        s = p.getLinkState(self._robot, self._tcp_link, computeForwardKinematics=True, physicsClientId=self._client)
        return np.array(s[4]), np.array(s[5])

    def objects(self) -> list[SimObject]:
        """Ground truth of the blocks and the box (privileged state: evaluation and the scripted expert)."""
        out = []
        for colour, body in self._blocks.items():
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self._client)
            out.append(SimObject(f"{colour}_block", "block", COLOURS[colour], np.array(pos), np.array(quat),
                                 np.full(3, BLOCK_SIZE)))
        pos, quat = p.getBasePositionAndOrientation(self._box, physicsClientId=self._client)
        out.append(SimObject("box", "box", BOX_COLOUR, np.array(pos), np.array(quat), np.array(BOX_SIZE)))
        return out

    def _bodies(self) -> dict[str, int]:
        return {**{f"{c}_block": b for c, b in self._blocks.items()}, "box": self._box}

    def set_object_pose(self, name: str, position, quat_xyzw=(0.0, 0.0, 0.0, 1.0)) -> None:
        """Place an object (``red_block``, ..., ``box``) at rest: for tests and constructed states."""
        body = self._bodies()[name]
        p.resetBasePositionAndOrientation(body, list(map(float, position)), list(map(float, quat_xyzw)),
                                          physicsClientId=self._client)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self._client)

    # ----------------------------------------------------------------- task
    def task_text(self) -> str:
        return task_text(self.task, self.colour)

    def _touching_gripper(self, body: int) -> bool:
        return bool(p.getContactPoints(bodyA=body, bodyB=self._robot, physicsClientId=self._client))

    def block_in_box(self, colour: str) -> bool:
        """The block's centre is inside the box's inner walls, below their top, and the gripper has let go."""
        pos, _ = p.getBasePositionAndOrientation(self._blocks[colour], physicsClientId=self._client)
        box_pos, box_quat = p.getBasePositionAndOrientation(self._box, physicsClientId=self._client)
        local = Rotation.from_quat(box_quat).inv().apply(np.array(pos) - np.array(box_pos))
        inner = np.array(BOX_SIZE[:2]) / 2 - BOX_WALL
        inside = bool(np.all(np.abs(local[:2]) < inner) and local[2] < BOX_SIZE[2] / 2)
        return inside and not self._touching_gripper(self._blocks[colour])

    def tower(self) -> bool:
        """All blocks stacked one on another: each centre within half a block (in xy) above the one
        below it, one block height higher (±1 cm), the lowest on the table, none held by the gripper."""
        bodies = sorted(self._blocks.values(),
                        key=lambda b: p.getBasePositionAndOrientation(b, physicsClientId=self._client)[0][2])
        pos = [np.array(p.getBasePositionAndOrientation(b, physicsClientId=self._client)[0]) for b in bodies]
        return stacked(pos) and not any(self._touching_gripper(b) for b in bodies)

    def task_success(self) -> bool:
        if self.task == "single":
            return self.block_in_box(self.colour)
        if self.task == "multi":
            return all(self.block_in_box(c) for c in MULTI_COLOURS)
        return self.tower()

    # ----------------------------------------------------------------- cameras
    def intrinsics(self, width: int, height: int, wrist: bool = False) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) [px] of the workspace camera (or the wrist camera) at that resolution, from
        its vertical field of view; square pixels, principal point at the image centre."""
        fov = np.radians(self.camera["wrist_fov_deg" if wrist else "fov_deg"])
        f = (height / 2.0) / np.tan(fov / 2.0)
        return f, f, width / 2.0 - 0.5, height / 2.0 - 0.5

    def workspace_extrinsics(self) -> np.ndarray:
        """T_base_camera_optical (4x4) of the workspace camera."""
        return self._t_base_cam.copy()

    def wrist_extrinsics(self) -> np.ndarray:
        """T_base_camera_optical (4x4) of the wrist camera now (it rides on the gripper mount frame,
        whose axes already follow the optical convention: z forward, x right, y down)."""
        s = p.getLinkState(self._robot, self._gripper_link, computeForwardKinematics=True, physicsClientId=self._client)
        t_base_gripper = _pose_matrix(s[4], s[5])
        t_gripper_cam = np.eye(4)
        t_gripper_cam[:3, :3] = Rotation.from_euler("x", -np.radians(self.camera["wrist_tilt_deg"])).as_matrix()
        t_gripper_cam[:3, 3] = self.camera["wrist_offset"]
        return t_base_gripper @ t_gripper_cam

    def _render(self, t_base_optical: np.ndarray, width: int, height: int, fov_deg: float, with_depth: bool):
        if self._board is not None:
            position, quat = transforms.matrix_pose(self.board_pose())
            p.resetBasePositionAndOrientation(self._board, position.tolist(), quat.tolist(),
                                              physicsClientId=self._client)
        near, far = float(self.camera["near"]), float(self.camera["far"])
        t_gl = t_base_optical.copy()
        t_gl[:3, 1:3] *= -1.0           # OpenGL camera: x right, y up, z backwards
        view = np.linalg.inv(t_gl).T.reshape(-1).tolist()   # column-major
        proj = p.computeProjectionMatrixFOV(fov_deg, width / height, near, far, physicsClientId=self._client)
        _, _, rgba, depth, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
            lightDirection=[0.4, -0.3, 1.0], flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self._client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
        if not with_depth:
            return rgb, None
        buf = np.asarray(depth, dtype=np.float32).reshape(height, width)
        metric = (far * near / (far - (far - near) * buf)).astype(np.float32)
        metric[buf >= 1.0 - 1e-6] = 0.0    # nothing within the far plane: no return
        return rgb, metric

    def render_workspace(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 [H, W, 3], depth float32 [H, W] metric depth along the optical axis [m], registered
        to the colour image; 0 where nothing is within the far plane)."""
        return self._render(self._t_base_cam, width, height, float(self.camera["fov_deg"]), True)

    def render_wrist(self, width: int, height: int) -> np.ndarray:
        """rgb uint8 [H, W, 3] of the wrist camera."""
        return self._render(self.wrist_extrinsics(), width, height, float(self.camera["wrist_fov_deg"]), False)[0]

    # ----------------------------------------------------------------- mirroring
    def snapshot(self) -> dict:
        """Joint positions (arm and the two URDF fingers), object poses, time, seed and task: plain lists,
        picklable and JSON-friendly, for :meth:`apply_snapshot` in another instance."""
        s = self._joint_states()
        return {
            "time": self.time, "seed": self.seed, "task": self.task, "colour": self.colour,
            "joints": [x[0] for x in s],
            "objects": {name: [list(v) for v in p.getBasePositionAndOrientation(b, physicsClientId=self._client)]
                        for name, b in self._bodies().items()},
        }

    def apply_snapshot(self, snap: dict) -> None:
        """Put this world into the state of ``snap`` (from :meth:`snapshot`), without stepping physics."""
        c = self._client
        for j, q in zip(self._arm + self._fingers, snap["joints"]):
            p.resetJointState(self._robot, j, float(q), 0.0, physicsClientId=c)
        bodies = self._bodies()
        for name, (pos, quat) in snap["objects"].items():
            p.resetBasePositionAndOrientation(bodies[name], pos, quat, physicsClientId=c)
        self.time, self.seed = float(snap["time"]), int(snap["seed"])
        self.task, self.colour = snap["task"], snap["colour"]
