"""ROS message <-> numpy, in one place. Every node converts through here.

Images: ``Image.data`` is filled from ``bytes`` (59 ms for a numpy array against 1 ms for bytes at
640x480 rgb8, measured here). Durations and stamps in seconds as floats.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import CameraInfo, Image, JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

ENCODINGS = {  # encoding -> (dtype, channels)
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "mono8": (np.uint8, 1),
    "16UC1": (np.uint16, 1),
    "mono16": (np.uint16, 1),
    "32FC1": (np.float32, 1),
}


class ConversionError(ValueError):
    """A message that cannot be converted; ``str()`` is the reason."""


def _sec_nanosec(seconds: float) -> tuple[int, int]:
    total = int(round(seconds * 1e9))
    return total // 1_000_000_000, total % 1_000_000_000


def to_time(seconds: float) -> Time:
    sec, nanosec = _sec_nanosec(seconds)
    return Time(sec=sec, nanosec=nanosec)


def from_time(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def time_ns(stamp) -> int:
    """A builtin_interfaces/Time in integer nanoseconds (exact, unlike :func:`from_time`)."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def to_duration(seconds: float) -> Duration:
    sec, nanosec = _sec_nanosec(seconds)
    return Duration(sec=sec, nanosec=nanosec)


from_duration = from_time


def float32_data(values: np.ndarray) -> array.array:
    """A numpy array as the ``array('f')`` rclpy stores float32[] fields in (fast, no per-element copy)."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out


def image_to_msg(array: np.ndarray, encoding: str, stamp: Time, frame_id: str) -> Image:
    dtype, channels = ENCODINGS[encoding]
    array = np.ascontiguousarray(array, dtype=dtype)
    height, width = array.shape[:2]
    msg = Image(height=height, width=width, encoding=encoding, is_bigendian=0,
                step=width * channels * np.dtype(dtype).itemsize)
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.data = array.tobytes()
    return msg


def check_image(msg: Image, expect_encoding: str | tuple[str, ...] | None = None) -> int:
    """ConversionError on an unexpected or unknown encoding, an empty image or a data size that does not
    match width, height and step (without touching the pixels); returns the bytes of a row."""
    if expect_encoding is not None:
        allowed = (expect_encoding,) if isinstance(expect_encoding, str) else expect_encoding
        if msg.encoding not in allowed:
            raise ConversionError(f"encoding {msg.encoding!r}, expected one of {list(allowed)}")
    if msg.encoding not in ENCODINGS:
        raise ConversionError(f"unsupported encoding {msg.encoding!r}")
    dtype, channels = ENCODINGS[msg.encoding]
    row = msg.width * channels * np.dtype(dtype).itemsize
    if msg.height == 0 or msg.width == 0:
        raise ConversionError("empty image (0 x 0)")
    if msg.step < row or len(msg.data) != msg.step * msg.height:
        raise ConversionError(
            f"{msg.width}x{msg.height} {msg.encoding}: data has {len(msg.data)} bytes, step {msg.step},"
            f" expected {msg.height} rows of at least {row} bytes")
    return row


def msg_to_image(msg: Image, expect_encoding: str | tuple[str, ...] | None = None) -> np.ndarray:
    """Image -> array [H, W] or [H, W, C]; ConversionError on an unknown encoding or a size mismatch."""
    row = check_image(msg, expect_encoding)
    dtype, channels = ENCODINGS[msg.encoding]
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)[:, :row]
    array = buf.copy().view(dtype)
    if msg.is_bigendian != (np.dtype(dtype).byteorder == ">") and np.dtype(dtype).itemsize > 1:
        array = array.byteswap()
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    return array.reshape(shape)


def camera_info_msg(width: int, height: int, fx: float, fy: float, cx: float, cy: float, stamp: Time,
                    frame_id: str) -> CameraInfo:
    msg = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.d = [0.0] * 5
    msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def check_camera_info(msg: CameraInfo) -> None:
    """ConversionError for a camera_info no pixel can be projected with: an empty size, or K not finite
    with positive focal lengths."""
    if msg.width == 0 or msg.height == 0:
        raise ConversionError(f"camera_info of size {msg.width}x{msg.height}")
    k = np.asarray(msg.k, dtype=float)
    if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise ConversionError(f"camera_info K {k.tolist()}: not finite with fx, fy > 0")


def joint_state_msg(names, positions, velocities, stamp: Time) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(x) for x in positions]
    msg.velocity = [float(x) for x in velocities]
    return msg


def joint_state_dict(msg: JointState) -> dict[str, float]:
    if len(msg.position) != len(msg.name):
        raise ConversionError(f"joint state: {len(msg.name)} names but {len(msg.position)} positions")
    if not np.all(np.isfinite(np.asarray(msg.position, dtype=float))):
        raise ConversionError("NaN or Inf in the joint state")
    return dict(zip(msg.name, msg.position))


def joint_positions(msg: JointState, names) -> np.ndarray:
    """Positions of ``names`` in that order; ConversionError naming the missing joints or a bad message."""
    named = joint_state_dict(msg)
    missing = [n for n in names if n not in named]
    if missing:
        raise ConversionError(f"joint state lacks {missing}")
    return np.array([named[n] for n in names], dtype=float)


def trajectory_msg(names, times, positions, velocities=None, stamp: Time | None = None,
                   frame_id: str = "") -> JointTrajectory:
    msg = JointTrajectory()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.joint_names = list(names)
    for k, t in enumerate(times):
        point = JointTrajectoryPoint(positions=[float(x) for x in positions[k]],
                                     time_from_start=to_duration(float(t)))
        if velocities is not None:
            point.velocities = [float(x) for x in velocities[k]]
        msg.points.append(point)
    return msg


def trajectory_arrays(msg: JointTrajectory) -> tuple[np.ndarray, list[list[float]], list[list[float]] | None]:
    """(times [P], positions per point, velocities per point or None). Sizes are checked by the core."""
    times = np.array([from_duration(p.time_from_start) for p in msg.points], dtype=float)
    positions = [list(p.positions) for p in msg.points]
    if positions and any(len(p) != len(msg.joint_names) for p in positions):
        raise ConversionError(f"a point's positions do not match the {len(msg.joint_names)} joint names")
    velocities = None
    if msg.points and all(len(p.velocities) for p in msg.points):
        velocities = [list(p.velocities) for p in msg.points]
        if any(len(v) != len(msg.joint_names) for v in velocities):
            raise ConversionError("a point's velocities do not match the joint names")
    return times, positions, velocities


# VL latents (/skipvla/vla/latent): Float32MultiArray [T, d], row-major. A Float32MultiArray has no
# header, so the request id and the observation stamp travel in the first dimension's label:
# ``layout.dim[0].label = "tokens|<request id>|<stamp ns>"``, ``layout.dim[1].label = "dim"``.
def latent_msg(tokens: np.ndarray, request_id: str = "", stamp_ns: int = 0, layout: str = ""):
    """``layout``: the backend's token layout id, in the second dimension's label (``dim|<layout>``)."""
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    tokens = np.asarray(tokens, dtype=np.float32)
    if tokens.ndim != 2:
        raise ConversionError(f"latent: expected [T, d] tokens, got shape {list(tokens.shape)}")
    t, d = tokens.shape
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=f"tokens|{request_id}|{int(stamp_ns)}", size=t, stride=t * d),
                      MultiArrayDimension(label=f"dim|{layout}" if layout else "dim", size=d, stride=d)]
    msg.data = float32_data(tokens)
    return msg


def latent_arrays(msg) -> tuple[np.ndarray, str, int]:
    """(tokens [T, d], request id, observation stamp in ns) of a latent message."""
    dims = msg.layout.dim
    if len(dims) != 2 or not dims[0].label.startswith("tokens|") or dims[1].label.split("|")[0] != "dim":
        raise ConversionError(f"latent: expected dims tokens|<id>|<stamp ns>, dim; got {[x.label for x in dims]}")
    t, d = dims[0].size, dims[1].size
    if len(msg.data) != t * d:
        raise ConversionError(f"latent: {len(msg.data)} values for [{t}, {d}]")
    request_id, stamp_ns = dims[0].label[len("tokens|"):].rsplit("|", 1)
    tokens = np.array(msg.data, dtype=np.float32).reshape(t, d)
    return tokens, request_id, int(stamp_ns)


def latent_layout(msg) -> str:
    """The token layout id of a latent message ("" where it has none)."""
    dims = msg.layout.dim
    return dims[1].label.partition("|")[2] if len(dims) == 2 else ""


def depth_metres(msg: Image) -> np.ndarray:
    """A depth image (16UC1 / mono16 millimetres or 32FC1 metres) as float32 metres [H, W], NaN where
    there is no return (0, negative or not finite)."""
    array = msg_to_image(msg, ("16UC1", "mono16", "32FC1"))
    depth = array.astype(np.float32) * np.float32(0.001) if array.dtype == np.uint16 else array.astype(np.float32)
    depth[~(depth > 0) | ~np.isfinite(depth)] = np.nan
    return depth


# Object boxes (/skipvla/boxes): a DELETEALL marker, then per box a CUBE in namespace ``box`` (id = track
# id, pose = centroid, identity orientation: axis-aligned in the frame, scale = extents), a
# TEXT_VIEW_FACING label in namespace ``box_label`` and an ARROW in namespace ``box_yaw`` (its orientation:
# the footprint's yaw about z), each with the same id.
BOX_NS, BOX_LABEL_NS, BOX_YAW_NS = "box", "box_label", "box_yaw"
FOOTPRINT_MIN_SIDE = 0.005  # [m] a yaw ARROW's scale below this is no footprint side (markers before them: 4 mm wide)


def box_markers(boxes, ids, stamp: Time, frame_id: str, remembered=()):
    """MarkerArray of ``boxes`` (skipvla_ros.core.detection.Box) with their track ``ids``; those whose id is in
    ``remembered`` (not seen in this frame: hidden, see ``detection.BoxTracker``) fainter, labelled so."""
    from visualization_msgs.msg import Marker, MarkerArray

    out = MarkerArray()
    clear = Marker(action=Marker.DELETEALL)
    clear.header.stamp, clear.header.frame_id = stamp, frame_id
    out.markers.append(clear)
    for box, i in zip(boxes, ids):
        cube = Marker(type=Marker.CUBE, action=Marker.ADD, ns=BOX_NS, id=int(i))
        cube.header.stamp, cube.header.frame_id = stamp, frame_id
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = (float(v) for v in box.center)
        cube.pose.orientation.w = 1.0
        cube.scale.x, cube.scale.y, cube.scale.z = (float(v) for v in box.extents)
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = (0.6, 0.6, 0.6, 0.3) if i in remembered else (0.1, 0.8, 0.9, 0.5)
        ex, ey, ez = (100 * float(v) for v in box.extents)
        label = Marker(type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, ns=BOX_LABEL_NS, id=int(i),
                       text=f"box {i} ({ex:.0f}x{ey:.0f}x{ez:.0f} cm{', hidden: remembered' if i in remembered else ''})")
        label.header.stamp, label.header.frame_id = stamp, frame_id
        label.pose.position.x, label.pose.position.y = float(box.center[0]), float(box.center[1])
        label.pose.position.z = float(box.center[2] + box.extents[2] / 2 + 0.03)
        label.pose.orientation.w = 1.0
        label.scale.z = 0.02
        label.color.r = label.color.g = label.color.b = label.color.a = 1.0
        # The footprint (the CUBE is axis-aligned): a flat ARROW across it along its first side at its yaw,
        # over the top face, as long as that side and as wide as the other (scale x, y); where the sides are
        # unknown a thin one, 2 cm x 4 mm (FOOTPRINT_MIN_SIDE: not a side).
        arrow = Marker(type=Marker.ARROW, action=Marker.ADD, ns=BOX_YAW_NS, id=int(i))
        arrow.header.stamp, arrow.header.frame_id = stamp, frame_id
        sides = (0.02, 0.004) if box.sides is None else (float(box.sides[0]), float(box.sides[1]))
        arrow.pose.position.x = float(box.center[0] - np.cos(box.yaw) * sides[0] / 2)
        arrow.pose.position.y = float(box.center[1] - np.sin(box.yaw) * sides[0] / 2)
        arrow.pose.position.z = float(box.center[2] + box.extents[2] / 2 + 0.005)
        arrow.pose.orientation.z, arrow.pose.orientation.w = float(np.sin(box.yaw / 2)), float(np.cos(box.yaw / 2))
        arrow.scale.x, arrow.scale.y, arrow.scale.z = sides[0], sides[1], 0.004
        arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a = 1.0, 0.6, 0.1, 1.0
        out.markers += [cube, label, arrow]
    return out


def box_yaws_from_markers(msg) -> dict[int, float]:
    """Footprint yaw [rad] per box id of a /skipvla/boxes MarkerArray (its ARROW markers; none: no entry)."""
    return {i: yaw for i, (yaw, _) in box_footprints_from_markers(msg).items()}


def box_footprints_from_markers(msg) -> dict[int, tuple[float, np.ndarray | None]]:
    """(footprint yaw [rad], sides along it and across [m], None where unknown: below FOOTPRINT_MIN_SIDE or
    not finite) per box id of a /skipvla/boxes MarkerArray (its ARROW markers; none: no entry)."""
    from visualization_msgs.msg import Marker

    def sides(m):
        s = np.array([m.scale.x, m.scale.y])
        return s if np.all(np.isfinite(s)) and s.min() >= FOOTPRINT_MIN_SIDE else None

    return {m.id: (float(2 * np.arctan2(m.pose.orientation.z, m.pose.orientation.w)), sides(m))
            for m in msg.markers if m.ns == BOX_YAW_NS and m.type == Marker.ARROW and m.action == Marker.ADD}


def boxes_from_markers(msg) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(id, centroid [3], extents [3]) of each box CUBE of a /skipvla/boxes MarkerArray."""
    from visualization_msgs.msg import Marker

    out = []
    for m in msg.markers:
        if m.ns == BOX_NS and m.type == Marker.CUBE and m.action == Marker.ADD:
            p, s = m.pose.position, m.scale
            out.append((m.id, np.array([p.x, p.y, p.z]), np.array([s.x, s.y, s.z])))
    return out


def key_values(values: dict) -> list[KeyValue]:
    """diagnostic_msgs KeyValues of a dict, in its order (floats to 3 decimals: the keys carry the units)."""
    return [KeyValue(key=k, value=f"{v:.3f}" if isinstance(v, float) else str(v)) for k, v in values.items()]


def diagnostic_array(stamp: Time, *statuses: DiagnosticStatus) -> DiagnosticArray:
    array = DiagnosticArray(status=list(statuses))
    array.header.stamp = stamp
    return array
