"""``sim_arm``: the PyBullet YAM STAND-IN for the real arm's driver and its cameras.

It exposes what the real robot's drivers do, under the same names, so that the rest of the graph cannot
tell the difference: ``/joint_states`` (6 arm joints and the gripper opening), ros2_control
JointTrajectoryController-style command topics for the arm and the gripper, a RealSense-style workspace
RGB-D camera (rgb8 colour, 16UC1 millimetre depth registered to colour, a camera_info beside each) and a
wrist colour camera. Ground truth for evaluation only: ``/sim/objects``, ``/sim/task_success``,
``/sim/reset``. Physics runs at ``physics_rate_hz`` against the wall clock in its own thread; cameras are
rendered in a worker process (PyBullet's TinyRenderer holds the GIL for tens of ms a frame) from
snapshots of the physics state, so rendering never stalls the physics or the joint states.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import robot_model, transforms
from skipvla_ros.core import trajectory as traj
from skipvla_ros.standins.ground_truth import objects_to_markers
from skipvla_ros.standins.render_worker import RenderWorker
from skipvla_ros.standins.yam_sim import YamSim


@dataclass
class SimArmParams(robot_model.LimitParams):
    task: str = params.param("single", "task of the scene", choices=("single", "multi", "stack"))
    colour: str = params.param("red", "block colour of the `single` task", choices=("red", "green", "blue"))
    seed: int = params.param(0, "layout seed of the first episode; /sim/reset moves to the next", low=0)
    physics_rate_hz: float = params.param(240.0, "physics steps per second of wall time", low=60.0, high=1000.0)
    joint_state_rate_hz: float = params.param(100.0, "/joint_states publish rate [Hz]", low=1.0, high=500.0)
    camera_rate_hz: float = params.param(
        5.0, "camera publish rate [Hz] (TinyRenderer: about 65 ms per 320x240 frame on one core)",
        low=0.0, high=60.0)
    workspace_width: int = params.param(320, "workspace camera width [px]", low=16, high=1920)
    workspace_height: int = params.param(240, "workspace camera height [px]", low=16, high=1080)
    wrist_width: int = params.param(160, "wrist camera width [px]", low=16, high=1920)
    wrist_height: int = params.param(120, "wrist camera height [px]", low=16, high=1080)
    workspace_camera_translation: list = params.param(
        [0.58, -0.25, 0.55], "workspace camera extrinsics T_base_camera_optical: translation [m]")
    workspace_camera_quaternion: list = params.param(
        [0.828215, 0.446501, -0.160713, -0.298107],
        "workspace camera extrinsics T_base_camera_optical: rotation quaternion x, y, z, w (optical frame:"
        " z forward, x right, y down)")
    workspace_fov_deg: float = params.param(55.0, "workspace camera vertical field of view [deg]", low=10.0,
                                            high=120.0)
    base_frame: str = params.param("base", "frame of the arm base (URDF root link)")
    workspace_frame: str = params.param("workspace_camera_color_optical_frame", "workspace camera optical frame")
    wrist_frame: str = params.param("wrist_camera_color_optical_frame", "wrist camera optical frame")
    velocity_tolerance: float = params.param(
        0.02, "fraction by which a command's implied velocity may exceed the limit", low=0.0, high=1.0)
    start_tolerance: float = params.param(
        0.01, "a point at time 0 may be this far from the current position [rad or m] (as JTC)", low=0.0)
    ground_truth_rate_hz: float = params.param(30.0, "/sim/objects publish rate [Hz] (evaluation and the"
                                               " scripted VLA stand-in, which matches them to its observation)",
                                               low=0.1, high=100.0)
    rtf_warn_below: float = params.param(0.9, "warn when the real-time factor falls below this", low=0.0, high=1.0)
    calibration_board: bool = params.param(
        False, "STAND-IN for a calibration session: the cameras see the default ChArUco board held by the"
        " gripper (yam_sim.BOARD_MOUNT; no collision), for `skipvla calibrate-camera`")


def _status(name: str, level: int, message: str, values: dict) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id="pybullet_yam_standin",
                            values=conversions.key_values(values))


class SimArm(Node):
    def __init__(self):
        super().__init__("sim_arm")
        self.p = params.declare(self, SimArmParams)
        limits = robot_model.joint_limits(self.p.limit_overrides())
        self.arm_limits = limits.subset(robot_model.ARM_JOINTS)
        self.grip_limits = limits.subset((robot_model.GRIPPER_JOINT,))
        camera = {"T_base_camera": transforms.pose_matrix(self.p.workspace_camera_translation,
                                                          self.p.workspace_camera_quaternion),
                  "fov_deg": self.p.workspace_fov_deg}
        self.seed = self.p.seed
        self.sim = YamSim(task=self.p.task, seed=self.seed, colour=self.p.colour,
                          time_step=1.0 / self.p.physics_rate_hz, camera_config=camera)
        self.lock = threading.Lock()
        now = self._now()
        q = self.sim.joint_positions()
        self.arm_traj = traj.hold(now, q[:6])
        self.grip_traj = traj.hold(now, q[6:])
        self.rejected = 0
        self.rejected_kinds: Counter = Counter()   # "<arm|gripper>_<TrajectoryRejected.kind>"
        self.last_rejection = ""
        self.estop = traj.Estop()   # the drivers' own e-stop (yam_driver): hold, refuse commands until it is false
        self.rtf = 1.0
        self.step_ms = 0.0
        self.frames = 0
        self.render_ms = 0.0
        self.success = None

        self.js_pub = self.create_publisher(JointState, topics.JOINT_STATES, topics.qos("state"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        self.objects_pub = self.create_publisher(MarkerArray, topics.SIM_OBJECTS, topics.qos("latched"))
        self.success_pub = self.create_publisher(Bool, topics.SIM_TASK_SUCCESS, topics.qos("latched"))
        sensor = topics.qos("sensor")
        self.ws_rgb_pub = self.create_publisher(Image, topics.WORKSPACE_COLOR, sensor)
        self.ws_rgb_info_pub = self.create_publisher(CameraInfo, topics.WORKSPACE_COLOR_INFO, sensor)
        self.ws_depth_pub = self.create_publisher(Image, topics.WORKSPACE_DEPTH, sensor)
        self.ws_depth_info_pub = self.create_publisher(CameraInfo, topics.WORKSPACE_DEPTH_INFO, sensor)
        self.wr_rgb_pub = self.create_publisher(Image, topics.WRIST_COLOR, sensor)
        self.wr_rgb_info_pub = self.create_publisher(CameraInfo, topics.WRIST_COLOR_INFO, sensor)
        self.create_subscription(JointTrajectory, topics.ARM_COMMAND, self._on_arm_command, topics.qos("state"))
        self.create_subscription(JointTrajectory, topics.GRIPPER_COMMAND, self._on_gripper_command,
                                 topics.qos("state"))
        self.create_subscription(Bool, topics.ESTOP, self._on_estop, topics.qos("events"))
        self.create_service(Trigger, topics.SIM_RESET, self._on_reset)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(1.0 / self.p.ground_truth_rate_hz, self._publish_ground_truth)
        self._publish_ground_truth()

        self.running = True
        self.physics_thread = rosnode.start_thread(self._physics_loop, "physics")
        self.render = None
        if self.p.camera_rate_hz > 0:
            self.render = RenderWorker(task=self.p.task, seed=self.seed, colour=self.p.colour, camera_config=camera,
                                       calibration_board=self.p.calibration_board)
            self.camera_thread = rosnode.start_thread(self._camera_loop, "cameras")
        self.get_logger().info(
            f"PyBullet YAM stand-in up: task {self.p.task!r} ({self.sim.task_text()}), seed {self.seed},"
            f" physics {self.p.physics_rate_hz:.0f} Hz, joint states {self.p.joint_state_rate_hz:.0f} Hz,"
            f" cameras {self.p.camera_rate_hz:.1f} Hz")

    def _now(self) -> float:
        """The trajectories' clock: monotonic (core.trajectory.start_time converts a command's stamp to it)."""
        return time.monotonic()

    # ---- commands (JointTrajectoryController semantics, see core/trajectory.py) ----
    def _command(self, msg: JointTrajectory, limits: traj.JointLimits, which: str) -> None:
        try:   # read outside the lock: the simulation step needs it
            arrays = conversions.trajectory_arrays(msg)
        except conversions.ConversionError as exc:
            arrays = exc
        with self.lock:
            now = self._now()
            ros_now = self.get_clock().now().nanoseconds * 1e-9
            start = traj.start_time(conversions.from_time(msg.header.stamp), ros_now, now)
            # A new command continues from the current set-point (where the controller is commanding now),
            # so that a gripper squeezing a block or an arm lagging its command moves on without a jump.
            active = self.arm_traj if which == "arm" else self.grip_traj
            current = active.sample(now)
            q = self.sim.joint_positions()          # the first segment is checked from here (core/trajectory.build)
            measured = q[6:] if which == "gripper" else q[:6]
            try:
                self.estop.check()
                if isinstance(arrays, Exception):
                    raise arrays
                times, positions, velocities = arrays
                new = traj.build(limits, current, start, msg.joint_names, times, positions, velocities,
                                 velocity_tolerance=self.p.velocity_tolerance,
                                 start_tolerance=self.p.start_tolerance, measured=measured, now=now)
            except (traj.TrajectoryRejected, conversions.ConversionError) as exc:
                self.rejected += 1
                self.rejected_kinds[f"{which}_{getattr(exc, 'kind', 'size')}"] += 1  # ConversionError: point sizes
                self.last_rejection = f"{which}: {exc}"
                new = traj.hold(now, current)
                self.get_logger().error(f"rejected {which} command: {exc}; holding position")
            if which == "arm":
                self.arm_traj = new
            else:
                self.grip_traj = new

    def _on_arm_command(self, msg: JointTrajectory) -> None:
        self._command(msg, self.arm_limits, "arm")

    def _on_gripper_command(self, msg: JointTrajectory) -> None:
        self._command(msg, self.grip_limits, "gripper")

    def _on_estop(self, msg: Bool) -> None:
        with self.lock:
            change = self.estop.set(msg.data)
            if change:
                now = self._now()
                self.arm_traj = traj.hold(now, self.sim.joint_positions()[:6])   # where the arm is, as JTC holds
                self.grip_traj = traj.hold(now, self.grip_traj.sample(now))    # a squeezed block stays held
                self.get_logger().error(traj.Estop.ON)
            elif change is False:
                self.get_logger().info(traj.Estop.OFF)

    # ---- physics against the wall clock ----
    def _physics_loop(self) -> None:
        dt = 1.0 / self.p.physics_rate_hz
        js_period = 1.0 / self.p.joint_state_rate_hz
        batch, max_lag = max(1, round(js_period / dt)), int(0.1 / dt)
        t0 = time.perf_counter()
        steps = 0
        next_js = t0
        window_start, window_steps = t0, 0
        step_time = 0.0
        while self.running and rclpy.ok():
            wall = time.perf_counter()
            due = int((wall - t0) / dt)
            behind = due - steps
            if behind > 0:
                # At most a joint-state period of physics at once, so that a slow step delays /joint_states by
                # one batch, not by the whole lag (a batch of 0.1 s of physics held them back for longer than
                # that on a loaded machine); lag beyond a tenth of a second is dropped and shows in the RTF.
                n = min(behind, batch)
                now = self._now()
                tic = time.perf_counter()
                with self.lock:
                    self.sim.set_arm_target(self.arm_traj.sample(now))
                    self.sim.set_gripper_target(float(self.grip_traj.sample(now)[0]))
                    self.sim.step(n)
                step_time = 0.9 * step_time + 0.1 * (time.perf_counter() - tic) / n
                steps = due if behind - n > max_lag else steps + n
                window_steps += n
            if wall >= next_js:
                self._publish_joint_states()
                next_js += js_period
                if wall - next_js > js_period:
                    next_js = wall + js_period
            if wall - window_start >= 1.0:
                self.rtf = window_steps * dt / (wall - window_start)
                self.step_ms = step_time * 1e3
                window_start, window_steps = wall, 0
            sleep = min(t0 + (steps + 1) * dt, next_js) - time.perf_counter()
            if sleep > 0:
                time.sleep(sleep)

    def _publish_joint_states(self) -> None:
        with self.lock:
            q = self.sim.joint_positions()
            v = self.sim.joint_velocities()
            success = self.sim.task_success()
        stamp = self.get_clock().now().to_msg()
        self.js_pub.publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, q, v, stamp))
        if success != self.success:
            self.success = success
            self.success_pub.publish(Bool(data=bool(success)))
            if success:
                self.get_logger().info(f"task success: {self.sim.task_text()}")

    # ---- cameras, in a worker process ----
    def _camera_loop(self) -> None:
        for _ in rosnode.every(1.0 / self.p.camera_rate_hz, lambda: self.running and rclpy.ok()):
            with self.lock:     # stamped with the snapshot: a frame of the scene before a reset is stamped before it
                snapshot = self.sim.snapshot()
                stamp = self.get_clock().now().to_msg()
            tic = time.perf_counter()
            try:
                frame = self.render.render(snapshot, (self.p.workspace_width, self.p.workspace_height),
                                           (self.p.wrist_width, self.p.wrist_height))
            except (EOFError, OSError, BrokenPipeError) as exc:
                if self.running:
                    self.get_logger().error(f"render worker failed: {exc}; cameras stopped")
                return
            self.render_ms = 0.8 * self.render_ms + 0.2 * (time.perf_counter() - tic) * 1e3
            self._publish_frame(frame, stamp)
            self.frames += 1

    def _publish_frame(self, frame: dict, stamp) -> None:
        ws_w, ws_h = self.p.workspace_width, self.p.workspace_height
        fx, fy, cx, cy = frame["workspace_intrinsics"]
        info = conversions.camera_info_msg(ws_w, ws_h, fx, fy, cx, cy, stamp, self.p.workspace_frame)
        depth_mm = np.clip(np.nan_to_num(frame["workspace_depth"], nan=0.0) * 1000.0, 0, 65535).astype(np.uint16)
        self.ws_rgb_pub.publish(conversions.image_to_msg(frame["workspace_rgb"], "rgb8", stamp, self.p.workspace_frame))
        self.ws_rgb_info_pub.publish(info)
        self.ws_depth_pub.publish(conversions.image_to_msg(depth_mm, "16UC1", stamp, self.p.workspace_frame))
        self.ws_depth_info_pub.publish(info)
        fx, fy, cx, cy = frame["wrist_intrinsics"]
        self.wr_rgb_pub.publish(conversions.image_to_msg(frame["wrist_rgb"], "rgb8", stamp, self.p.wrist_frame))
        self.wr_rgb_info_pub.publish(conversions.camera_info_msg(
            self.p.wrist_width, self.p.wrist_height, fx, fy, cx, cy, stamp, self.p.wrist_frame))

    # ---- ground truth and reset ----
    def _publish_ground_truth(self) -> None:
        with self.lock:
            objects = self.sim.objects()
        self.objects_pub.publish(objects_to_markers(objects, self.get_clock().now().to_msg(), self.p.base_frame))

    def _on_reset(self, _request, response):
        with self.lock:
            self.seed += 1
            self.sim.reset(self.seed)
            now = self._now()
            q = self.sim.joint_positions()
            self.arm_traj = traj.hold(now, q[:6])
            self.grip_traj = traj.hold(now, q[6:])
            self.success = None
        self._publish_ground_truth()
        self.get_logger().info(f"reset: seed {self.seed}, {self.sim.task_text()}")
        response.success = True
        response.message = f"seed {self.seed}: {self.sim.task_text()}"
        return response

    def _publish_diagnostics(self) -> None:
        level = DiagnosticStatus.OK
        message = "running"
        if self.estop.on:
            level, message = DiagnosticStatus.ERROR, "e-stop on: holding, commands refused"
        elif self.rtf < self.p.rtf_warn_below:
            level, message = DiagnosticStatus.WARN, f"physics behind the wall clock: real-time factor {self.rtf:.2f}"
            self.get_logger().warn(message, throttle_duration_sec=10.0)
        values = {"real_time_factor": f"{self.rtf:.3f}", "step_ms": f"{self.step_ms:.3f}",
                  "camera_frames": self.frames, "render_ms": f"{self.render_ms:.1f}",
                  "rejected_commands": self.rejected,
                  **{f"rejected_{k}": v for k, v in sorted(self.rejected_kinds.items())},
                  "last_rejection": self.last_rejection, **self.estop.values(),
                  "seed": self.seed,
                  "task": self.sim.task_text()}
        status = _status("sim_arm: PyBullet YAM stand-in", level, message, values)
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def destroy_node(self):
        self.running = False
        if self.render is not None:
            self.render.close()
        self.physics_thread.join(timeout=1.0)
        super().destroy_node()


def main(args=None) -> int:
    return rosnode.run(SimArm, "sim_arm", args)


if __name__ == "__main__":
    sys.exit(main())
