"""``box_detector``: the object boxes B = {b_i} of the target pose predictor, from the synchronised
workspace depth (``skipvla_ros.core.detection``: masks -> points -> DBSCAN -> boxes).

Subscribes to ``/skipvla/obs/workspace/{depth,camera_info}`` (and ``rgb`` for the ``fastsam`` mask
source), ``/joint_states`` (the arm's links are cut out of the points at the joint state of the frame's stamp) and
``/skipvla/task`` (a new task is a new episode: box ids start over). Publishes a MarkerArray on
``/skipvla/boxes`` (frame ``base``: a CUBE per box in namespace ``box`` with its track id, a text label
beside it; see ``conversions.box_markers``; transient local, so a late subscriber gets the last set)
every ``1 / rate_hz`` s from the newest frame, and on a ``/skipvla/boxes/request`` (std_msgs/Header) the boxes
of a frame taken at or after the request's ``stamp`` (zero: any), stamped with their frame's time: the latest
at once where they are, else those of the first frame at or after it, detected as soon as it arrives (not at the
next tick). A planner asks with the time of the switch it plans for: the boxes of a frame before it show the
scene before it (the last layout at an episode's start, seen picked as the target).

A box that a frame does not detect is still published, with its last pose and labelled "hidden: remembered",
while that frame does not see past its top face (``remember_hidden``, ``core.detection.hidden``): at a release
the arm hides the next block from the workspace camera just when the planner picks the next target. It is
forgotten once a frame sees the table (or whatever lies beyond) where its top face was, when a box seen overlaps
it, or at once when it lies inside the arm's link boxes (grasped). Each box remembered and each forgotten is
logged. A box seen lower than before keeps its last top the same way while the frame does not see past that
(the arm in front of a tower's upper block: the tower came out a block lower, and the planner's carry swept the
block held into it).

Bad input (a frame the detector cannot use, a missing or unusable camera_info, a joint state without the
arm's joints or with NaN) is logged with the reason and counted on ``/diagnostics``; the last good boxes stay.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header, String
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import detection, robot_model, transforms

_D = detection.DetectorConfig()  # the geometry's defaults


@dataclass
class BoxDetectorParams:
    mask_source: str = params.param("fastsam", "where object masks come from: fastsam (weights file) or"
                                    " geometric (no weights: table plane + clustering)",
                                    choices=tuple(detection.MASK_SOURCES))
    fastsam_weights: str = params.param("~/.cache/skipvla_ros/weights/FastSAM-s.pt",
                                        "FastSAM weights file (nothing is downloaded)")
    fallback_to_geometric: bool = params.param(
        False, "with the FastSAM weights missing, use the geometric source instead of exiting")
    fastsam_imgsz: int = params.param(640, "FastSAM inference size [px]", low=32, high=2048)
    fastsam_conf: float = params.param(0.4, "FastSAM mask confidence threshold", low=0.0, high=1.0)
    fastsam_iou: float = params.param(0.9, "FastSAM NMS IoU threshold", low=0.0, high=1.0)
    fastsam_device: str = params.param("cpu", "torch device of FastSAM (cpu, cuda, cuda:0)")
    camera_translation: list = params.param(
        [0.58, -0.25, 0.55], "T_base_camera_optical translation [m] (calibration of the workspace camera)")
    camera_quaternion: list = params.param(
        [0.828215, 0.446501, -0.160713, -0.298107], "T_base_camera_optical rotation, quaternion x y z w")
    base_frame: str = params.param("base", "frame of the boxes (the arm's base link)")
    rate_hz: float = params.param(2.0, "boxes publish rate [Hz] (each from the newest frame)", low=0.1, high=30.0)
    stride: int = params.param(_D.stride, "pixel stride before back-projection (2 for 640x480, 1 for 320x240)",
                               low=1, high=16)
    workspace_min: list = params.param(list(_D.workspace_min), "workspace crop, base frame, min corner [m]")
    workspace_max: list = params.param(list(_D.workspace_max), "workspace crop, base frame, max corner [m]")
    voxel_size: float = params.param(_D.voxel_size, "voxel grid before DBSCAN [m]", low=0.001, high=0.05)
    dbscan_eps: float = params.param(_D.dbscan_eps, "DBSCAN neighbourhood radius [m]", low=0.002, high=0.1)
    dbscan_min_points: int = params.param(_D.dbscan_min_points, "DBSCAN core point neighbours", low=1, high=100)
    min_cluster_points: int = params.param(_D.min_cluster_points, "smallest cluster that is an object [voxels]",
                                           low=1, high=10000)
    min_height: float = params.param(_D.min_height, "points lower than this above the table are table [m]",
                                     low=0.0, high=0.05)
    plane_distance: float = params.param(_D.plane_distance, "RANSAC table plane inlier threshold [m]",
                                         low=0.0005, high=0.05)
    max_extent: float = params.param(_D.max_extent, "largest box side; bigger clusters are dropped [m]",
                                     low=0.01, high=2.0)
    remove_arm: bool = params.param(True, "drop the points inside the arm's link boxes at the frame's joints")
    arm_margin: float = params.param(0.02, "growth of each link box [m]", low=0.0, high=0.2)
    joint_state_timeout_s: float = params.param(
        0.5, "with no joint state this close to a frame's stamp, the frame is not used while remove_arm is on [s]",
        low=0.0, high=10.0)
    track_distance: float = params.param(0.05, "a box keeps its id if it moved less than this [m]",
                                         low=0.001, high=1.0)
    remember_hidden: bool = params.param(True, "keep publishing a box that a frame does not detect while that frame"
                                         " does not see past its top face (hidden behind the arm), with its last"
                                         " pose, and a box's top (seen more than 1 cm lower) while the frame"
                                         " does not see past it; a box (or top) in the arm's link boxes"
                                         " (grasped) is not kept")
    hidden_tolerance: float = params.param(0.01, "a frame sees past a remembered box (or a kept top) where its"
                                           " depth lies more than this beyond that top face [m]", low=0.001,
                                           high=0.2)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


class BoxDetector(Node):
    def __init__(self):
        super().__init__("box_detector")
        self.p = params.declare(self, BoxDetectorParams)
        config = detection.DetectorConfig(
            stride=self.p.stride, workspace_min=tuple(self.p.workspace_min), workspace_max=tuple(self.p.workspace_max),
            voxel_size=self.p.voxel_size, dbscan_eps=self.p.dbscan_eps, dbscan_min_points=self.p.dbscan_min_points,
            min_cluster_points=self.p.min_cluster_points, min_height=self.p.min_height,
            plane_distance=self.p.plane_distance, max_extent=self.p.max_extent)
        self.T = transforms.pose_matrix(self.p.camera_translation, self.p.camera_quaternion)
        self.detector = detection.Detector(self._make_source(), config)
        self.arm = None
        if self.p.remove_arm:
            from skipvla_ros.core.arm_boxes import ArmBoxes
            self.arm = ArmBoxes()
        self.tracker = detection.BoxTracker(self.p.track_distance)

        self.lock = threading.Lock()
        self.info: CameraInfo | None = None
        self.depth: Image | None = None
        self.rgb: deque[Image] = deque(maxlen=4)
        # (stamp [s], joints) of the last 2 s at 100 Hz: the arm is cut out where it was at the frame's stamp
        self.joints: deque[tuple[float, dict[str, float]]] = deque(maxlen=200)
        self.markers: MarkerArray | None = None
        self.markers_ns = -1                  # the stamp [ns] of the frame they are of
        self.pending_ns: int | None = None    # the newest request's stamp not answered yet (a newer frame wanted)
        self.wake = threading.Event()         # a pass of the detection thread at once
        self.generation = 0                   # counts the tasks (episodes)
        self.done_stamp = None
        self.errors: Counter = Counter()
        self.last_error = ""
        self.frames = 0
        self.detect_ms: deque[float] = deque(maxlen=20)  # the last frames' times [ms] (median reported)
        self.n_boxes = self.n_remembered = 0
        self._reported = 0

        sensor = topics.qos("sensor")
        self.pub = self.create_publisher(MarkerArray, topics.BOXES, topics.qos("latched"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        self.create_subscription(Image, topics.OBS_WORKSPACE_DEPTH, self._on_depth, sensor)
        self.create_subscription(CameraInfo, topics.OBS_WORKSPACE_INFO, self._on_info, sensor)
        if self.detector.source.needs_rgb:
            self.create_subscription(Image, topics.OBS_WORKSPACE_RGB, self._on_rgb, sensor)
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_joints, topics.qos("state"))
        self.create_subscription(Header, topics.BOXES_REQUEST, self._on_request, topics.qos("events"))
        self.create_subscription(String, topics.TASK, self._on_task, topics.qos("latched"))
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        # Detection in its own thread, at the rate and on a request: requests and episode resets are taken while
        # one runs.
        self.running = True
        self.worker = rosnode.start_thread(self._detection_loop, "detection")
        self.get_logger().info(f"mask source {self.detector.source.name}, boxes at {self.p.rate_hz:.1f} Hz on"
                               f" {topics.BOXES}, arm removal {'on' if self.arm else 'off'}")

    def _make_source(self) -> detection.MaskSource:
        if self.p.mask_source == "geometric":
            return detection.make_mask_source("geometric")
        try:
            source = detection.make_mask_source(
                "fastsam", weights=self.p.fastsam_weights, imgsz=self.p.fastsam_imgsz, conf=self.p.fastsam_conf,
                iou=self.p.fastsam_iou, device=self.p.fastsam_device)
        except FileNotFoundError as exc:
            if not self.p.fallback_to_geometric:
                raise
            self.get_logger().warn(f"{exc}; falling back to the geometric mask source (fallback_to_geometric)")
            return detection.make_mask_source("geometric")
        tic = time.perf_counter()
        source.warm_up(640, 480)
        self.get_logger().info(f"FastSAM {self.p.fastsam_weights} loaded and warmed up in"
                               f" {time.perf_counter() - tic:.1f} s")
        return source

    # ---- inputs ----
    def _on_info(self, msg: CameraInfo) -> None:
        try:
            conversions.check_camera_info(msg)
        except conversions.ConversionError as exc:
            self._error(f"camera_info: {exc}")
            return
        self.info = msg

    def _on_depth(self, msg: Image) -> None:
        self.depth = msg
        self._wake_if_ready()

    def _on_rgb(self, msg: Image) -> None:
        self.rgb.append(msg)
        self._wake_if_ready()

    def _wake_if_ready(self) -> None:
        """A pass of the detection thread at once for a pending request, once the newest depth frame is at or
        after its stamp, with the rgb image of that stamp where the mask source needs one (without it the
        frame would be lost: no_rgb)."""
        pending, depth = self.pending_ns, self.depth
        if pending is None or depth is None or conversions.time_ns(depth.header.stamp) < pending:
            return
        if self.detector.source.needs_rgb and not any(m.header.stamp == depth.header.stamp for m in list(self.rgb)):
            return
        self.wake.set()

    def _on_joints(self, msg: JointState) -> None:
        try:
            named = conversions.joint_state_dict(msg)
            conversions.joint_positions(msg, robot_model.ARM_JOINTS)   # the link boxes need every arm joint
            self.joints.append((conversions.from_time(msg.header.stamp), named))
        except conversions.ConversionError as exc:
            self._error(f"joint_state: {exc}")

    def _on_task(self, msg: String) -> None:
        with self.lock:
            self.tracker.reset()
            # A request is answered from a detection after this (no box, id or memory of the last layout), of
            # the newest frame again if need be; a detection running now is dropped (see _detect).
            self.markers_ns, self.done_stamp, self.generation = -1, None, self.generation + 1
        self.get_logger().info(f"new task {msg.data!r}: box ids start over")

    def _on_request(self, msg: Header) -> None:
        wanted = conversions.time_ns(msg.stamp)
        with self.lock:
            markers = self.markers if self.markers is not None and self.markers_ns >= wanted else None
            if markers is None:       # answered by the detection thread, from the first frame at or after it
                self.pending_ns = max(self.pending_ns or 0, wanted)
        if markers is not None:
            self.pub.publish(markers)
        else:
            self._wake_if_ready()

    def _error(self, reason: str) -> None:
        with self.lock:   # from the executor and the detection thread
            self.errors[reason.split(":", 1)[0]] += 1
            self.last_error = reason
        self.get_logger().warn(f"frame not used: {reason}", throttle_duration_sec=5.0)

    # ---- detection, at the rate and on a request (worker thread) ----
    def _detection_loop(self) -> None:
        for _ in rosnode.every(1.0 / self.p.rate_hz, lambda: self.running, self.wake):
            self._tick()

    def _tick(self) -> None:
        depth = self.depth
        if depth is not None and depth.header.stamp != self.done_stamp:
            self.done_stamp = depth.header.stamp
            self._detect(depth)
        with self.lock:
            markers = self.markers
        if markers is not None:
            self.pub.publish(markers)

    def _frame(self, depth_msg: Image):
        info = self.info
        if info is None:
            raise detection.DetectionError("no_camera_info: no camera_info received yet")
        camera = detection.CameraModel.from_k(info.k, info.width, info.height)
        try:
            depth = conversions.depth_metres(depth_msg)
            rgb = None
            if self.detector.source.needs_rgb:
                match = [m for m in list(self.rgb) if m.header.stamp == depth_msg.header.stamp]
                if not match:
                    raise detection.DetectionError("no_rgb: no rgb frame with the depth frame's stamp")
                rgb = conversions.msg_to_image(match[-1], "rgb8")
        except conversions.ConversionError as exc:
            raise detection.DetectionError(f"conversion: {exc}") from exc
        exclude = []
        if self.arm is not None:
            # The joint state of the frame's time, not the newest: an arm moving at 2 rad/s is 0.2 rad away
            # from where the camera saw it a processing delay later, and its links would become boxes.
            stamp = conversions.from_time(depth_msg.header.stamp)
            near = min(list(self.joints), key=lambda j: abs(j[0] - stamp), default=None)
            if near is None or abs(near[0] - stamp) > self.p.joint_state_timeout_s:
                raise detection.DetectionError(f"no_joint_state: no /joint_states within"
                                               f" {self.p.joint_state_timeout_s} s of the frame to cut the arm out")
            exclude = self.arm.at(near[1], self.p.arm_margin)
        return depth, camera, rgb, exclude

    def _detect(self, depth_msg: Image) -> None:
        tic = time.perf_counter()
        generation = self.generation
        try:
            depth, camera, rgb, exclude = self._frame(depth_msg)
            boxes = self.detector.detect(depth, camera, self.T, rgb=rgb, exclude_boxes=exclude)
            still_there = None
            if self.p.remember_hidden:
                def still_there(box):
                    return detection.hidden(box, depth, camera, self.T, exclude, self.p.hidden_tolerance)
            with self.lock:
                if generation != self.generation:   # a task came meanwhile: the frame is detected again, its boxes
                    return                          # tracked anew (not matched to the last layout's)
                before, raised_before = set(self.tracker.remembered), set(self.tracker.raised)
                ids, boxes = self.tracker.update(boxes, still_there)
                kept, raised = dict(self.tracker.remembered), dict(self.tracker.raised)
                self.markers = conversions.box_markers(boxes + list(kept.values()), ids + list(kept),
                                                       depth_msg.header.stamp, self.p.base_frame, remembered=set(kept))
                self.markers_ns = conversions.time_ns(depth_msg.header.stamp)
                if self.pending_ns is not None and self.markers_ns >= self.pending_ns:
                    self.pending_ns = None          # published by this pass
        except detection.DetectionError as exc:
            reason = str(exc)
            self._error(reason if ":" in reason.split(" ", 1)[0] else f"detection: {reason}")
            return
        except Exception as exc:  # a detector bug must not take the node down: count it, keep the last boxes
            self._error(f"internal: {type(exc).__name__}: {exc}")
            self.get_logger().error(f"detection failed: {exc!r}")
            return
        for i in sorted(set(kept) - before):
            self.get_logger().info(f"box {i} not detected, hidden (its top face not seen past): remembered at"
                                   f" [{', '.join(f'{v:.3f}' for v in kept[i].center)}]")
        for i in sorted(set(raised) - raised_before):
            self.get_logger().info(f"box {i} seen lower: its top kept at {raised[i]:.3f} m (hidden: the frame does"
                                   " not see past it)")
        for i in sorted(raised_before - set(raised)):
            self.get_logger().info(f"box {i}: its top no longer kept (seen, seen past, or in the arm)")
        for i in sorted(before - set(kept)):
            self.get_logger().info(f"box {i} " + ("seen again" if i in ids else "forgotten: its place seen, a box seen"
                                                  " over it, or inside the arm (grasped)"))
        self.frames += 1
        self.n_boxes, self.n_remembered = len(boxes), len(kept)
        self.detect_ms.append((time.perf_counter() - tic) * 1e3)

    def _publish_diagnostics(self) -> None:
        total = sum(self.errors.values())
        level = DiagnosticStatus.WARN if total > self._reported else DiagnosticStatus.OK
        self._reported = total
        ms = float(np.median(self.detect_ms)) if self.detect_ms else float("nan")
        values = {"frames": self.frames, "boxes": self.n_boxes, "boxes_remembered": self.n_remembered,
                  "detect_ms_p50": f"{ms:.1f}",
                  "mask_source": self.detector.source.name, "rejected_total": total,
                  **{f"rejected_{k}": v for k, v in sorted(self.errors.items())}, "last_rejection": self.last_error}
        status = DiagnosticStatus(level=level, name="box_detector", hardware_id="perception",
                                  message=f"{self.n_boxes} boxes (+{self.n_remembered} hidden, remembered),"
                                          f" {ms:.0f} ms per frame, {total} frames not used",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def destroy_node(self):
        self.running = False
        self.worker.join(timeout=5.0)
        if self.arm is not None:
            self.arm.close()
        super().destroy_node()


def main(args=None) -> int:
    return rosnode.run(BoxDetector, "box_detector", args)


if __name__ == "__main__":
    sys.exit(main())
