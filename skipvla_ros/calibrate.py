"""``skipvla calibrate-camera --params yam.yaml``: the workspace camera's extrinsics (T_base_camera_optical,
what ``box_detector`` reads as ``camera_translation`` / ``camera_quaternion``) from a ChArUco board held by
the gripper: eye-to-hand calibration (:mod:`skipvla_ros.core.handeye`).

Run it with the arm driver and the camera driver up and nothing else commanding the arm (it refuses while
an arbiter is in the graph); on the stand-in, ``sim_arm`` with ``calibration_board: true``. Jog the arm
first so that the camera sees the whole board, its face towards the camera, or give ``--start``. Then:

1. the board must be seen at the start pose;
2. the arm visits ``--poses`` poses around it: the TCP turned by ``--rotation-deg`` about axes spread over
   the sphere and shifted up to ``--translation-m`` (IK within the joint limits, the TCP at least
   ``--min-height-m`` above the table, no joint more than ``--max-joint-step`` from the start), each move
   a Ruckig-timed JointTrajectory at ``--velocity-scale`` of the limits on the arm controller's topic.
   At each, once the arm is still, the next colour image and the joint state make a pair; a pose whose
   IK fails or where the board is not seen is skipped, with the reason;
3. the arm returns to the start pose; ``cv2.calibrateHandEye`` solves; the result, the residuals (the
   board seen against the board carried, per pose) and the two ``box_detector`` lines are printed and, with
   ``--out``, written as a params file to pass after the profile. One JSON line last. The exit status is
   1 when a residual exceeds ``--max-residual-mm`` / ``--max-residual-deg`` (a loose board, wrong
   intrinsics or a moving camera) or too few poses were usable.

The colour image and camera_info topics are the params file's ``camera_bridge.workspace_color_topic`` and
``workspace_color_info_topic`` (the driver's own, at the driver's resolution: calibrate at the highest colour
resolution the camera gives; the optical frame, and so the extrinsics, do not depend on it). Joint limits
come from the params file's ``planner`` section (the limits the planner times its trajectories with).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from skipvla_ros.core import handeye, robot_model, transforms

STILL_RAD = 0.005          # [rad] the arm is still: within this of the target, ...
STILL_RAD_S = 0.02         # ... every joint slower than this [rad/s]


class Session:
    """The arm and the camera, through the topics: moves and captures."""

    def __init__(self, ros, color_topic: str, info_topic: str, limits, motion, velocity_scale: float,
                 settle_s: float = 0.5):
        from sensor_msgs.msg import CameraInfo, Image, JointState
        from trajectory_msgs.msg import JointTrajectory

        from skipvla_ros import topics

        self.ros, self.settle_s = ros, settle_s
        self.vmax = limits.velocity[:6] * velocity_scale
        self.amax, self.jmax = motion.acceleration[:6] * velocity_scale, motion.jerk[:6] * velocity_scale
        self.states = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=20)
        self.images = ros.subscribe(color_topic, Image, qos="sensor", maxlen=2)
        self.infos = ros.subscribe(info_topic, CameraInfo, qos="sensor", maxlen=2)
        self.arm_pub = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
        self.color_topic, self.info_topic = color_topic, info_topic

    def joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions [6], velocities [6]) of the arm now."""
        from skipvla_ros import conversions

        self.states.wait(timeout=5.0)
        msg = self.states.last()
        q = conversions.joint_positions(msg, robot_model.ARM_JOINTS)
        named = dict(zip(msg.name, msg.velocity)) if len(msg.velocity) == len(msg.name) else {}
        return q, np.array([named.get(n, 0.0) for n in robot_model.ARM_JOINTS])

    def move(self, q_goal: np.ndarray, timeout_s: float = 10.0) -> None:
        """A Ruckig-timed move to ``q_goal`` [6]; returns once the arm is still there (TimeoutError if not)."""
        from skipvla_ros import conversions
        from skipvla_ros.core import planning

        q0, _ = self.joints()
        traj = planning.time_parameterize_path(np.array([q0, q_goal]), self.vmax, self.amax, self.jmax, 0.02)
        self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, traj.times, traj.positions,
                                                        traj.velocities, stamp=self.ros.now().to_msg()))
        deadline = time.monotonic() + traj.duration + timeout_s
        time.sleep(traj.duration)
        while True:
            q, v = self.joints()
            if np.max(np.abs(q - q_goal)) < STILL_RAD and np.max(np.abs(v)) < STILL_RAD_S:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"the arm did not come to rest at the target (off by"
                                   f" {np.max(np.abs(q - q_goal)):.3f} rad)")
            time.sleep(0.05)

    def capture(self):
        """(colour image, camera matrix [3, 3], distortion [N], arm joints [6]) once the arm has been still
        for ``settle_s``: the first image stamped after that."""
        from skipvla_ros import conversions

        time.sleep(self.settle_s)
        after = conversions.from_time(self.ros.now().to_msg())
        try:
            msg = self.images.wait(lambda m: conversions.from_time(m.header.stamp) > after, timeout=10.0)
            info = self.infos.wait(timeout=5.0)
        except TimeoutError:
            raise TimeoutError(f"no image on {self.color_topic} (or camera_info on {self.info_topic}) within"
                               f" 10 s") from None
        conversions.check_camera_info(info)
        image = conversions.msg_to_image(msg, ("rgb8", "bgr8", "mono8"))
        if msg.encoding == "bgr8":
            image = np.ascontiguousarray(image[:, :, ::-1])
        q, _ = self.joints()
        return image, np.asarray(info.k, float).reshape(3, 3), np.asarray(info.d, float), q


def run(ros, params_file: str = "yam.yaml", poses: int = 15, rotation_deg: float = 20.0, translation_m: float = 0.04,
        velocity_scale: float = 0.2, min_height_m: float = 0.05, max_joint_step: float = 1.0, start=None,
        board: handeye.Board | None = None, method: str = "park", settle_s: float = 0.5, seed: int = 0,
        log=print) -> dict:
    """One calibration session (the module docstring) through ``ros`` (a :class:`~skipvla_ros.client.RosClient`
    in the arm's domain). Returns the summary that the JSON line carries; raises RuntimeError when it cannot
    go on (an arbiter up, the board not seen at the start, too few usable poses)."""
    from skipvla_ros.core import planning
    from skipvla_ros.core.kinematics import Kinematics
    from skipvla_ros.nodes.camera_bridge import CameraBridgeParams
    from skipvla_ros.runner import node_params

    if not 0.0 < velocity_scale <= 1.0:
        raise ValueError(f"velocity scale {velocity_scale}: a fraction of the joint limits in (0, 1]")
    board = board or handeye.Board()
    bridge = {**vars(CameraBridgeParams()), **node_params(params_file, "camera_bridge")}
    planner = node_params(params_file, "planner")
    arm = robot_model.ArmLimitParams
    limit_params = arm(**{k: planner[k] for k in vars(arm()) if k in planner})
    overrides = limit_params.limit_overrides()
    limits, motion = robot_model.joint_limits(overrides), robot_model.motion_limits(overrides)
    session = Session(ros, bridge["workspace_color_topic"], bridge["workspace_color_info_topic"], limits, motion,
                      velocity_scale, settle_s)
    try:
        session.states.wait(timeout=10.0)
    except TimeoutError:
        raise RuntimeError("no /joint_states within 10 s: is the arm driver up, in this ROS_DOMAIN_ID?") from None
    time.sleep(1.0)      # discovery: the rest of the graph
    if any(name == "arbiter" for name in ros.node.get_node_names()):
        raise RuntimeError("an arbiter is up: it commands the arm too; stop it first")
    ros.wait_for_subscribers(session.arm_pub, timeout=10.0)
    kin = Kinematics()

    if start is not None:
        start = np.asarray(start, float)
        if start.shape != (6,) or np.any(start < limits.lower[:6]) or np.any(start > limits.upper[:6]):
            raise RuntimeError(f"--start {start.tolist()}: 6 joint positions within the limits are needed")
        log(f"moving to the start pose {np.round(start, 3).tolist()}")
        session.move(start)
    image, k_matrix, dist, q_start = session.capture()
    try:
        first = handeye.board_pose(image, k_matrix, dist, board)
    except handeye.BoardNotFound as exc:
        raise RuntimeError(f"the board is not seen at the start pose ({exc}): jog the arm so that the camera"
                           f" sees all of it, then start again") from None
    log(f"start pose: board seen, {first.corners} corners, reprojection {first.reprojection_px:.2f} px")

    def tcp(q) -> np.ndarray:
        return transforms.pose_matrix(*kin.fk(q))

    pairs_tcp, pairs_board, skipped = [tcp(q_start)], [first.t_camera_board], []
    for k, pose in enumerate(handeye.perturbed_poses(tcp(q_start), poses, rotation_deg, translation_m, seed), 1):
        why = None
        q = kin.ik(*transforms.matrix_pose(pose), seeds=[q_start])
        if q is None:
            why = "no IK solution within the joint limits"
        elif np.max(np.abs(q - q_start)) > max_joint_step:
            why = f"IK solution {np.max(np.abs(q - q_start)):.2f} rad from the start in a joint"
        elif pose[2, 3] < min_height_m:
            why = f"TCP {pose[2, 3]:.3f} m above the table, below {min_height_m} m"
        if why is None:
            try:   # a move that fails loses this pose only, not the pairs collected so far
                session.move(q)
            except (TimeoutError, planning.PlanningError) as exc:
                why = f"{type(exc).__name__}: {exc}"
        if why is None:
            image, k_matrix, dist, q_now = session.capture()   # no image: the camera is gone, the session ends
            try:
                view = handeye.board_pose(image, k_matrix, dist, board)
            except handeye.BoardNotFound as exc:
                why = f"board not seen: {exc}"
        if why is not None:
            skipped.append(k)
            log(f"pose {k}/{poses}: skipped, {why}")
            continue
        pairs_tcp.append(tcp(q_now))
        pairs_board.append(view.t_camera_board)
        log(f"pose {k}/{poses}: {view.corners} corners, reprojection {view.reprojection_px:.2f} px")
    log("back to the start pose")
    session.move(q_start)
    try:
        cal = handeye.solve(pairs_tcp, pairs_board, method=method)
    except ValueError as exc:
        raise RuntimeError(f"no calibration from {len(pairs_tcp)} poses: {exc}") from None
    translation, quaternion = cal.translation_quaternion()
    return {"poses": len(pairs_tcp), "skipped": skipped, "method": method,
            "camera_translation": [round(v, 6) for v in translation],
            "camera_quaternion": [round(v, 6) for v in quaternion],
            "residual_mm_median": round(float(np.median(cal.translation_residual_m)) * 1e3, 3),
            "residual_mm_max": round(float(np.max(cal.translation_residual_m)) * 1e3, 3),
            "residual_deg_median": round(float(np.median(cal.rotation_residual_deg)), 4),
            "residual_deg_max": round(float(np.max(cal.rotation_residual_deg)), 4)}


def detector_section(summary: dict) -> str:
    """The result as a ROS params file: box_detector's two calibration parameters."""
    return (f"box_detector:\n  ros__parameters:\n"
            f"    camera_translation: {summary['camera_translation']}\n"
            f"    camera_quaternion: {summary['camera_quaternion']}\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params", default="yam.yaml", help="the profile (a name in config/ or a path): the"
                        " camera driver's topics (camera_bridge section) and the joint limits (planner section)")
    parser.add_argument("--poses", type=int, default=15, help="poses to visit around the start pose")
    parser.add_argument("--rotation-deg", type=float, default=20.0, help="TCP rotation of each pose [deg]")
    parser.add_argument("--translation-m", type=float, default=0.04, help="TCP shift of each pose, at most [m]")
    parser.add_argument("--velocity-scale", type=float, default=0.2,
                        help="fraction of the joint velocity, acceleration and jerk limits for the moves")
    parser.add_argument("--min-height-m", type=float, default=0.05, help="lowest TCP height above the table [m]")
    parser.add_argument("--max-joint-step", type=float, default=1.0,
                        help="skip a pose whose IK moves a joint further than this from the start [rad]")
    parser.add_argument("--start", default=None, help="joint1..joint6 [rad], comma-separated: move there first"
                        " (default: start where the arm is)")
    parser.add_argument("--board", default=None, help="SXxSY,SQUARE_M,MARKER_M,DICTIONARY (default:"
                        " 5x4,0.035,0.026,DICT_4X4_50: 17.5 x 14 cm)")
    parser.add_argument("--board-image", default=None, metavar="PNG",
                        help="only write the board as a PNG of 300 dpi (print it at 100 %%) and exit")
    parser.add_argument("--method", default="park", choices=sorted(handeye.METHODS), help="cv2.calibrateHandEye's")
    parser.add_argument("--settle-s", type=float, default=0.5, help="wait after the arm is still [s]")
    parser.add_argument("--max-residual-mm", type=float, default=5.0, help="exit status 1 above this residual")
    parser.add_argument("--max-residual-deg", type=float, default=1.0, help="exit status 1 above this residual")
    parser.add_argument("--out", default=None, help="write the box_detector section here (a params file)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the caller's, else 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pose shifts")


def write_board_image(board: handeye.Board, path: str, dpi: int = 300) -> None:
    """The board as a PNG that prints at its true size at ``dpi``."""
    from PIL import Image

    Image.fromarray(board.image(round(board.square_m / 0.0254 * dpi))).save(path, dpi=(dpi, dpi))


def run_cli(args) -> int:
    from skipvla_ros import conversions, rosenv
    from skipvla_ros.client import RosClient

    board = handeye.Board.parse(args.board) if args.board else handeye.Board()
    if args.board_image:
        write_board_image(board, args.board_image)
        w, h = board.size_m
        print(f"{args.board_image}: {board.squares_x} x {board.squares_y} squares, {w * 100:.1f} x {h * 100:.1f} cm"
              f" at 300 dpi; check the printed square is {board.square_m * 1000:.1f} mm")
        return 0
    try:
        start = [float(v) for v in args.start.split(",")] if args.start else None
    except ValueError:
        raise ValueError(f"--start {args.start!r}: seven comma-separated joint positions expected") from None
    domain_id = rosenv.caller_domain_id(args.domain_id)
    with RosClient(domain_id, name="skipvla_calibrate") as ros:
        try:
            summary = run(ros, args.params, args.poses, args.rotation_deg, args.translation_m, args.velocity_scale,
                          args.min_height_m, args.max_joint_step, start, board, args.method, args.settle_s,
                          args.seed)
        except (RuntimeError, TimeoutError, conversions.ConversionError) as exc:
            print(f"calibrate-camera: {exc}")
            return 1
    section = detector_section(summary)
    print(f"T_base_camera_optical from {summary['poses']} poses ({len(summary['skipped'])} skipped):"
          f" residuals median {summary['residual_mm_median']:.2f} mm / {summary['residual_deg_median']:.2f} deg,"
          f" max {summary['residual_mm_max']:.2f} mm / {summary['residual_deg_max']:.2f} deg\n{section}", end="")
    if args.out:
        with open(args.out, "w") as f:
            f.write(section)
        print(f"written to {args.out}: pass it after the profile (--params-file twice), or copy the lines")
    ok = (summary["residual_mm_max"] <= args.max_residual_mm and summary["residual_deg_max"] <= args.max_residual_deg)
    if not ok:
        print("calibrate-camera: residuals above the limits: check that the board is flat and fixed to the gripper,"
              " the camera does not move, and its camera_info is the calibrated one")
    print(json.dumps({"calibrate_camera": summary}))
    return 0 if ok else 1
