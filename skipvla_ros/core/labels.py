"""Self-supervised target labels from demonstrations (paper Sec. Training the Hybrid Architecture), no rclpy.

A reach-and-place segment ends at a gripper event: the binary gripper state (the opening read with
hysteresis, :class:`skipvla_ros.core.indicator.GripperState`, and closed while the fingers squeeze an
object short of the opening commanded, :class:`skipvla_ros.core.indicator.Squeeze`: as the indicator of
Eq. 10 reads it) toggles, closing = grasp, opening = release. At the event the target is the box nearest the
end-effector,

    i* = argmin_i || p_ee_event - c_i ||,

and it is the label of every frame of the segment before it (from the previous event, or the start of
the episode, up to the event frame). Boxes are per frame (the detector sees each frame anew), so the
rule is applied to each frame's own boxes; a frame whose nearest box does not contain p_ee_event
(grown by ``margin``) has no label: its target was not detected there (occluded by the arm, merged with
another object). Frames after the last event belong to no segment.

The auxiliary training target of a box (:func:`box_colours`): the mean colour of the pixels of the
workspace image inside the box's projection whose depth puts them inside the box (the object under
the box, not the table or the arm in front of it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from skipvla_ros.core.detection import CameraModel, project
from skipvla_ros.core.indicator import CLOSE_BELOW, OPEN_ABOVE, FingerRest, GripperState, Squeeze

GRASP, RELEASE = "grasp", "release"


@dataclass(frozen=True)
class Event:
    frame: int      # first frame (within the episode) with the new gripper state
    kind: str       # GRASP (closed) or RELEASE (opened)
    squeeze: bool = False   # a grasp read from the squeeze, the opening not below close_below


@dataclass
class Segment:
    start: int                  # first frame
    end: int                    # the event frame (exclusive)
    event: Event
    ee: np.ndarray              # (3,) end-effector position at the event [m], base frame
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, int))   # the frames labelled
    targets: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # box index per frame, or -1


@dataclass(frozen=True)
class GripperReading:
    """How the gripper state is read: the hysteresis [m], and the squeeze (``squeeze_m`` [m], 0: the opening
    alone; the arbiter's ``gripper_squeeze_m``) from the opening commanded, at ``fps`` frames per second."""
    close_below: float = CLOSE_BELOW
    open_above: float = OPEN_ABOVE
    squeeze_m: float = 0.0
    fps: float = 30.0


def gripper_events(opening: Sequence[float], reading: GripperReading = GripperReading(),
                   setpoint: Sequence[float] | None = None) -> list[Event]:
    """The gripper events of one episode's opening readings [m] (the first reading sets the state);
    ``setpoint``: the opening commanded at each frame [m] (a demonstration's action), for the squeeze."""
    state = GripperState(reading.close_below, reading.open_above)
    opening = np.asarray(opening, dtype=float)
    if opening.ndim != 1 or not np.all(np.isfinite(opening)):
        raise ValueError("gripper opening must be a finite 1-D sequence")
    if setpoint is not None:
        setpoint = np.asarray(setpoint, dtype=float)
        if setpoint.shape != opening.shape or not np.all(np.isfinite(setpoint)):
            raise ValueError("gripper set-point must be finite, one per opening")
    squeeze, fingers = Squeeze(reading.squeeze_m), FingerRest()
    events, previous = [], None
    for i, value in enumerate(opening):
        now = i / reading.fps
        fingers.update(float(value), now)
        squeezing = squeeze.update(float(value), None if setpoint is None else float(setpoint[i]), now, fingers)
        closed = state.update(float(value), squeezing)
        if previous is not None and closed != previous:
            events.append(Event(i, GRASP if closed else RELEASE, bool(closed and value >= reading.close_below)))
        previous = closed
    return events


def nearest_box(point: np.ndarray, boxes: np.ndarray, margin: float) -> int:
    """Index of the box (rows (centre, extents) [M, 6]) whose centroid is nearest ``point``, or -1 when
    there is none or ``point`` lies outside that box grown by ``margin`` on each side."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 6)
    if len(boxes) == 0:
        return -1
    i = int(np.argmin(np.linalg.norm(boxes[:, :3] - point, axis=1)))
    inside = np.all(np.abs(point - boxes[i, :3]) <= boxes[i, 3:] / 2 + margin)
    return i if inside else -1


def label_episode(opening: Sequence[float], ee_at: Callable[[int], np.ndarray],
                  boxes_at: Callable[[int], np.ndarray | None], reading: GripperReading = GripperReading(),
                  margin: float = 0.03, stride: int = 1, setpoint: Sequence[float] | None = None) -> list[Segment]:
    """Segments of one episode, each with its labelled frames (every ``stride``-th from its start) and
    their targets.

    ``opening``: the gripper opening per frame [m] (``setpoint``: the opening commanded, as for
    :func:`gripper_events`); ``ee_at(frame)``: end-effector position [3] (FK of the joint state);
    ``boxes_at(frame)``: the frame's boxes [M, 6] (centre, extents), or None where there are none to be had
    (the target is then -1). It is asked for the labelled frames only, in order.
    """
    if stride < 1:
        raise ValueError("stride must be >= 1")
    segments, start = [], 0
    for event in gripper_events(opening, reading, setpoint):
        ee = np.asarray(ee_at(event.frame), dtype=float).reshape(3)
        frames = np.arange(start, event.frame, stride)
        targets = np.full(len(frames), -1, dtype=int)
        for k, frame in enumerate(frames):
            boxes = boxes_at(int(frame))
            if boxes is not None:
                targets[k] = nearest_box(ee, boxes, margin)
        segments.append(Segment(start, event.frame, event, ee, frames, targets))
        start = event.frame
    return segments


def box_colours(rgb: np.ndarray, depth: np.ndarray, boxes: np.ndarray, camera: CameraModel, T_base_camera: np.ndarray,
                margin: float = 0.01, floor: float = 0.005) -> np.ndarray:
    """Mean colour in [0, 1] [M, 3] of each box (rows (centre, extents) [M, 6]) in the workspace image:
    over the pixels inside the box's projected corners whose depth back-projects inside the box grown
    by ``margin`` sideways and on top, and more than ``floor`` above its bottom (not the surface it
    stands on); NaN for a box with no such pixel (off the image, hidden)."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 6)
    rgb = np.asarray(rgb)
    h, w = depth.shape
    out = np.full((len(boxes), 3), np.nan)
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    for i, box in enumerate(boxes):
        u, v, zc = project(box[:3] + corners * box[3:], camera, T_base_camera)
        if np.any(zc <= 1e-3):
            continue
        u0, u1 = max(0, int(np.floor(u.min()))), min(w, int(np.ceil(u.max())) + 1)
        v0, v1 = max(0, int(np.floor(v.min()))), min(h, int(np.ceil(v.max())) + 1)
        if u0 >= u1 or v0 >= v1:
            continue
        z = depth[v0:v1, u0:u1].astype(float)
        vv, uu = np.mgrid[v0:v1, u0:u1]
        cam = np.stack([(uu - camera.cx) / camera.fx * z, (vv - camera.cy) / camera.fy * z, z], axis=-1)
        base = cam @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]
        rel = base - box[:3]
        half = box[3:] / 2
        inside = ((z > 0) & np.all(np.abs(rel[..., :2]) <= half[:2] + margin, axis=-1)
                  & (rel[..., 2] >= floor - half[2]) & (rel[..., 2] <= half[2] + margin))
        if np.any(inside):
            out[i] = rgb[v0:v1, u0:u1][inside].mean(axis=0) / 255.0
    return out
