"""``camera_bridge``: the one node that knows the camera driver's topic names and units.

It takes the workspace colour + depth images (depth 16UC1 millimetres or 32FC1 metres, registered to
the colour image), the wrist colour image and the camera_info of each (the driver topics are
parameters: a RealSense driver names them differently from ``sim_arm``), pairs the three images by
stamp (``skipvla_ros.core.sync``, within ``max_skew_s``), converts depth to 32FC1 metres (NaN: no
return) and republishes one observation set under one stamp (the workspace colour frame's):
``/skipvla/obs/workspace/{rgb,depth,camera_info}`` and ``/skipvla/obs/wrist/rgb``.

Frames that cannot be used are dropped with the reason logged (throttled) and counted per reason on
``/diagnostics``: an encoding that is not allowed, a size that does not match the camera_info, data that
does not match the size, no camera_info yet, depth not registered to colour (other size), a stamp not
after the last of its stream; so is a camera_info that cannot project (the last good one stays).
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core.sync import ApproximateSync, OutOfOrder

COLOUR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")


@dataclass
class CameraBridgeParams:
    workspace_color_topic: str = params.param(topics.WORKSPACE_COLOR, "driver topic: workspace colour image")
    workspace_color_info_topic: str = params.param(topics.WORKSPACE_COLOR_INFO, "driver topic: its camera_info")
    workspace_depth_topic: str = params.param(
        topics.WORKSPACE_DEPTH, "driver topic: workspace depth registered to colour (16UC1 mm or 32FC1 m)")
    workspace_depth_info_topic: str = params.param(topics.WORKSPACE_DEPTH_INFO, "driver topic: its camera_info")
    wrist_color_topic: str = params.param(topics.WRIST_COLOR, "driver topic: wrist colour image")
    wrist_color_info_topic: str = params.param(topics.WRIST_COLOR_INFO, "driver topic: its camera_info")
    use_wrist: bool = params.param(True, "pair the wrist image too (false: workspace only, no wrist output)")
    max_skew_s: float = params.param(0.02, "largest stamp difference within one observation set [s]",
                                     low=0.0, high=1.0)
    queue_size: int = params.param(5, "frames kept per stream while waiting for a match", low=1, high=100)
    clock_jump_s: float = params.param(
        1.0, "a stamp this much older than the last of its stream is a clock reset (start over), not a"
        " late frame [s]", low=0.0, high=3600.0)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


class Rejected(ValueError):
    """A frame that is dropped; ``str()`` is the reason, the first word its counter."""


def _check(msg: Image, info: CameraInfo | None, encodings: tuple[str, ...], what: str) -> None:
    if msg.encoding not in encodings:
        raise Rejected(f"encoding: {what} is {msg.encoding!r}, expected one of {list(encodings)}")
    if msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0:
        raise Rejected(f"unstamped: {what} has no header.stamp: it cannot be paired")
    if info is None:
        raise Rejected(f"no_camera_info: no camera_info for {what} yet")
    if (msg.width, msg.height) != (info.width, info.height):
        raise Rejected(f"size: {what} is {msg.width}x{msg.height}, its camera_info {info.width}x{info.height}")
    try:
        conversions.check_image(msg)
    except conversions.ConversionError as exc:
        raise Rejected(f"data: {what}: {exc}") from None


class CameraBridge(Node):
    def __init__(self):
        super().__init__("camera_bridge")
        self.p = params.declare(self, CameraBridgeParams)
        self.streams = ("workspace_rgb", "workspace_depth") + (("wrist_rgb",) if self.p.use_wrist else ())
        self.sync = ApproximateSync(self.streams, self.p.max_skew_s, self.p.queue_size)
        self.info: dict[str, CameraInfo | None] = {n: None for n in self.streams}
        self.rejected: Counter = Counter()
        self.last_reason = ""
        self.published = 0
        self._reported = 0

        sensor = topics.qos("sensor")
        self.rgb_pub = self.create_publisher(Image, topics.OBS_WORKSPACE_RGB, sensor)
        self.depth_pub = self.create_publisher(Image, topics.OBS_WORKSPACE_DEPTH, sensor)
        self.info_pub = self.create_publisher(CameraInfo, topics.OBS_WORKSPACE_INFO, sensor)
        self.wrist_pub = self.create_publisher(Image, topics.OBS_WRIST_RGB, sensor) if self.p.use_wrist else None
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        images = {"workspace_rgb": self.p.workspace_color_topic, "workspace_depth": self.p.workspace_depth_topic,
                  "wrist_rgb": self.p.wrist_color_topic}
        infos = {"workspace_rgb": self.p.workspace_color_info_topic,
                 "workspace_depth": self.p.workspace_depth_info_topic, "wrist_rgb": self.p.wrist_color_info_topic}
        for name in self.streams:
            self.create_subscription(Image, images[name], lambda m, n=name: self._on_image(n, m), sensor)
            self.create_subscription(CameraInfo, infos[name], lambda m, n=name: self._on_info(n, m), sensor)
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        self.get_logger().info(f"pairing {', '.join(images[n] for n in self.streams)} within"
                               f" {self.p.max_skew_s * 1e3:.0f} ms")

    def _reject(self, reason: str) -> None:
        self.rejected[reason.split(":", 1)[0]] += 1
        self.last_reason = reason
        self.get_logger().warn(f"frame dropped: {reason}", throttle_duration_sec=5.0)

    def _on_info(self, name: str, msg: CameraInfo) -> None:
        try:
            conversions.check_camera_info(msg)
        except conversions.ConversionError as exc:
            self._reject(f"camera_info: {name}: {exc}")
            return
        self.info[name] = msg

    def _on_image(self, name: str, msg: Image) -> None:
        encodings = DEPTH_ENCODINGS if name == "workspace_depth" else COLOUR_ENCODINGS
        stamp = conversions.from_time(msg.header.stamp)
        info = self.info[name]
        try:
            _check(msg, info, encodings, name)
        except Rejected as exc:  # before the clock-jump test: a frame dropped must not reset the pairing
            self._reject(str(exc))
            return
        if self.sync.last_stamp[name] - stamp > self.p.clock_jump_s:
            self.get_logger().warn(f"{name}: stamp went back {self.sync.last_stamp[name] - stamp:.1f} s;"
                                   " taking it as a clock reset")
            self.sync.reset()
        try:
            complete = self.sync.add(name, stamp, (msg, info))   # with the camera_info it was checked against
        except OutOfOrder as exc:
            self._reject(f"out_of_order: {exc}")
            return
        if complete is not None:
            self._publish({n: frame for n, (_, frame) in complete.items()})

    def _publish(self, frames: dict[str, tuple[Image, CameraInfo]]) -> None:
        depth_info = frames["workspace_depth"][1]
        frames = {n: m for n, (m, _) in frames.items()}
        rgb, depth = frames["workspace_rgb"], frames["workspace_depth"]
        if (rgb.width, rgb.height) != (depth.width, depth.height):
            self._reject(f"not_registered: depth {depth.width}x{depth.height} is not registered to colour"
                         f" {rgb.width}x{rgb.height}")
            return
        try:
            depth_m = conversions.depth_metres(depth)
            colour = {n: self._rgb8(frames[n]) for n in frames if n != "workspace_depth"}
        except conversions.ConversionError as exc:
            self._reject(f"conversion: {exc}")
            return
        stamp, frame_id = rgb.header.stamp, rgb.header.frame_id
        self.rgb_pub.publish(self._restamp(colour["workspace_rgb"], stamp))
        self.depth_pub.publish(conversions.image_to_msg(depth_m, "32FC1", stamp, depth.header.frame_id or frame_id))
        depth_info.header.stamp = stamp
        self.info_pub.publish(depth_info)
        if self.wrist_pub is not None:
            self.wrist_pub.publish(self._restamp(colour["wrist_rgb"], stamp))
        self.published += 1

    @staticmethod
    def _rgb8(msg: Image) -> Image:
        if msg.encoding == "rgb8":
            conversions.msg_to_image(msg, "rgb8")  # checks the data size
            return msg
        bgr = conversions.msg_to_image(msg, "bgr8")
        return conversions.image_to_msg(np.ascontiguousarray(bgr[..., ::-1]), "rgb8", msg.header.stamp,
                                        msg.header.frame_id)

    @staticmethod
    def _restamp(msg: Image, stamp) -> Image:
        msg.header.stamp = stamp
        return msg

    def _publish_diagnostics(self) -> None:
        total = sum(self.rejected.values())
        level = DiagnosticStatus.WARN if total > self._reported else DiagnosticStatus.OK  # drops this period
        self._reported = total
        values = {"published_sets": self.published, "rejected_total": total,
                  **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())}, "last_rejection": self.last_reason}
        status = DiagnosticStatus(level=level, name="camera_bridge", hardware_id="cameras",
                                  message=f"{self.published} sets, {total} frames dropped",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)


def main(args=None) -> int:
    return rosnode.run(CameraBridge, "camera_bridge", args)


if __name__ == "__main__":
    sys.exit(main())
