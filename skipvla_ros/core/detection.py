"""Object boxes from one depth frame: the boxes B = {b_i}, b_i = (c_i, e_i) of the paper's target pose
predictor (Sec. Method, Fig. 3: masks, then DBSCAN, then boxes). No rclpy here.

The pipeline, one function per stage, in order:

1. ``sample_pixels``: crop the depth image to the rectangle the workspace projects to and take every
   ``stride``-th pixel, before anything is back-projected (back-projecting the full frame first was the
   250 ms naive version).
2. ``back_project``: pixels + depth -> points in the camera's optical frame (z forward, x right, y down)
   with the pinhole intrinsics, then into the robot base frame with ``T_base_camera_optical``.
3. Workspace crop and arm removal (axis-aligned boxes around the arm's links, or a pixel mask).
4. ``fit_table``: the table plane by RANSAC (Open3D ``segment_plane``) on a coarse voxel grid; points
   within ``min_height`` of it are the table.
5. A mask source (``MASK_SOURCES``, chosen by name) turns the remaining points into segments:
   ``geometric`` takes them all as one segment and keeps every DBSCAN cluster as an object;
   ``fastsam`` takes one segment per FastSAM mask and keeps its main DBSCAN cluster.
6. ``cluster_boxes``: voxel-downsample, Open3D DBSCAN on the voxels, then an axis-aligned box around the
   points in each cluster's bounds but those of another cluster (a neighbour inside them), with the yaw
   of the cluster's footprint (``cv2.minAreaRect`` of its points' xy): where a top-down grasp lines up
   with the object's faces (the planner's hover yaw).

Box z: the top is the highest point; an object standing on the table (its lowest point within
``support_tolerance`` of the plane) has its bottom on the plane, since the camera never sees the
faces below ``min_height`` nor the underside. The centroid z is then (top + table) / 2 and the z extent
top - table, the same for a block and for the open box (its rim is the top). An object not standing on
the table (held, stacked on another that merged with it is not separated) keeps its lowest seen point
as the bottom. xy centre and extents are those of the seen points of the cluster: for a camera above
the table the whole top face (the rim of the open box) is seen, so xy is the object's footprint.

Limits: objects that touch are one cluster for ``geometric`` (one box around both); ``fastsam`` keeps
them apart where its masks do. Points outside the workspace bounds are dropped, so an object partly
off the table is boxed by its part inside.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np


class DetectionError(ValueError):
    """An input the detector cannot use (wrong shape, no valid depth, no table); ``str()`` is the reason."""


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics of the (undistorted, registered) depth image, pixel centres at integer (u, v)."""
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_k(cls, k: Sequence[float], width: int, height: int) -> "CameraModel":
        """From a row-major 3x3 K (``sensor_msgs/CameraInfo.k``)."""
        k = np.asarray(k, dtype=float).reshape(-1)
        if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
            raise DetectionError(f"camera K must be 9 finite numbers with fx, fy > 0, got {k.tolist()}")
        if width <= 0 or height <= 0:
            raise DetectionError(f"camera size {width}x{height} is empty")
        return cls(int(width), int(height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the base frame."""
    center: np.ndarray    # (3,) [m]
    extents: np.ndarray   # (3,) full side lengths [m]
    n_points: int         # points of the cluster it was fitted to
    on_table: bool        # bottom set to the table plane (see the module docstring)
    yaw: float = 0.0      # [rad] of the footprint's sides about base z, in [-pi/4, pi/4) (a rectangle's
    #                       sides repeat every pi/2); the box itself stays axis-aligned
    sides: np.ndarray | None = None   # (2,) [m] the footprint's sides along yaw and yaw + pi/2 (None: unknown;
    #                                   the extents' x, y are its axis-aligned bounds, equal-ish when turned)

    def contains(self, p: np.ndarray) -> bool:
        return bool(np.all(np.abs(np.asarray(p) - self.center) <= self.extents / 2))


@dataclass
class DetectorConfig:
    """Settings of the geometry (the box_detector node's parameters of the same names)."""
    stride: int = 2                     # take every stride-th pixel in u and v
    min_depth: float = 0.1              # [m] valid depth range
    max_depth: float = 3.0
    workspace_min: tuple[float, float, float] = (0.0, -0.5, -0.05)  # [m] base frame crop
    workspace_max: tuple[float, float, float] = (0.65, 0.5, 0.35)
    voxel_size: float = 0.004           # [m] voxel grid before DBSCAN
    table_voxel_size: float = 0.01      # [m] coarser grid for the RANSAC table fit
    plane_distance: float = 0.004       # [m] RANSAC inlier threshold
    plane_iterations: int = 200
    table_window: float = 0.03          # [m] RANSAC among points this close to the most common height
    max_table_tilt_deg: float = 15.0    # the plane found must be this close to horizontal
    min_table_fraction: float = 0.2     # ... and hold this share of the workspace points
    min_height: float = 0.006           # [m] points lower than this above the table are table
    dbscan_eps: float = 0.012           # [m]
    dbscan_min_points: int = 6
    min_cluster_points: int = 20        # voxels; smaller clusters are noise
    min_object_height: float = 0.012    # [m] top above the table
    min_extent: float = 0.01            # [m] smallest xy side
    max_extent: float = 0.45            # [m] largest side (bigger is the arm or a table remnant)
    support_tolerance: float = 0.02     # [m] lowest point this close to the table: standing on it
    overlap_suppression: float = 0.5    # drop a box with this share of its volume inside a bigger one
    seed: int = 0                       # RANSAC seed, for repeatable boxes

    def __post_init__(self):
        if self.stride < 1 or self.voxel_size <= 0 or self.dbscan_eps <= 0 or self.dbscan_min_points < 1:
            raise ValueError("detector config: stride >= 1, voxel_size > 0, dbscan_eps > 0, dbscan_min_points >= 1")
        if np.any(np.asarray(self.workspace_min) >= np.asarray(self.workspace_max)):
            raise ValueError(f"detector config: workspace_min {self.workspace_min} must be below workspace_max")


@dataclass
class Scene:
    """What a mask source sees: the candidate object points (above the table, arm removed)."""
    points: np.ndarray          # (N, 3) base frame [m]
    pixels: np.ndarray          # (N, 2) int (v, u) of each point in the image
    rgb: np.ndarray | None      # (H, W, 3) uint8, registered to the depth image
    table: np.ndarray           # (4,) plane a x + b y + c z + d = 0, c > 0, unit normal


class MaskSource(Protocol):
    name: str
    needs_rgb: bool
    one_object_per_segment: bool  # True: keep each segment's main cluster; False: every cluster is an object

    def segments(self, scene: Scene) -> list[np.ndarray]:
        """Index arrays into ``scene.points``, one per candidate segment."""


class GeometricSource:
    """No weights: everything above the table is one segment, split into objects by DBSCAN."""
    name = "geometric"
    needs_rgb = False
    one_object_per_segment = False

    def segments(self, scene: Scene) -> list[np.ndarray]:
        return [np.arange(len(scene.points))]


def _ultralytics_offline() -> None:
    """Before ultralytics is imported: no online checks, no settings sync (nothing may download)."""
    os.environ.setdefault("YOLO_OFFLINE", "1")


class FastSamSource:
    """ultralytics FastSAM masks from a local weights file (e.g. FastSAM-s.pt); nothing is downloaded."""
    name = "fastsam"
    needs_rgb = True
    one_object_per_segment = True

    def __init__(self, weights: str | os.PathLike, imgsz: int = 640, conf: float = 0.4, iou: float = 0.9,
                 max_det: int = 64, device: str = "cpu"):
        path = Path(weights).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"FastSAM weights {str(path)!r} not found; put FastSAM-s.pt there (nothing is downloaded)"
                " or use the geometric mask source")
        _ultralytics_offline()
        from ultralytics import FastSAM

        # An absolute path of an existing file: ultralytics loads it and never looks for it online.
        self.model = FastSAM(str(path.resolve()))
        self.kwargs = dict(imgsz=imgsz, conf=conf, iou=iou, max_det=max_det, device=device, retina_masks=True,
                           verbose=False)

    def masks(self, rgb: np.ndarray) -> np.ndarray:
        """(M, H, W) bool masks of an rgb8 image (at the image's size)."""
        results = self.model.predict(np.ascontiguousarray(rgb[..., ::-1]), **self.kwargs)  # BGR, as cv2
        if not results or results[0].masks is None:
            return np.zeros((0,) + rgb.shape[:2], dtype=bool)
        masks = results[0].masks.data.cpu().numpy() > 0.5
        if masks.shape[1:] != rgb.shape[:2]:
            raise DetectionError(f"FastSAM masks have shape {masks.shape[1:]}, the image {rgb.shape[:2]}")
        return masks

    def warm_up(self, width: int, height: int) -> None:
        """The first prediction builds the predictor (seconds): do it before the first frame counts."""
        self.masks(np.zeros((height, width, 3), dtype=np.uint8))

    def segments(self, scene: Scene) -> list[np.ndarray]:
        masks = self.masks(scene.rgb)
        inside = masks[:, scene.pixels[:, 0], scene.pixels[:, 1]]  # (M, N)
        return [np.flatnonzero(row) for row in inside]


MASK_SOURCES = {"geometric": GeometricSource, "fastsam": FastSamSource}


def make_mask_source(name: str, **kwargs) -> MaskSource:
    """The mask source registered under ``name`` (``geometric`` takes no arguments, ``fastsam`` a weights path)."""
    if name not in MASK_SOURCES:
        raise ValueError(f"unknown mask source {name!r}; one of {sorted(MASK_SOURCES)}")
    return MASK_SOURCES[name](**kwargs)


def _check_transform(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DetectionError("T_base_camera_optical must be a finite 4x4 homogeneous transform")
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
        raise DetectionError("T_base_camera_optical: the rotation part is not orthonormal")
    return T


def project(points: np.ndarray, camera: CameraModel, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates u, v and depth z along the optical axis of points [N, 3] in the base frame (u, v
    meaningless where z <= 0)."""
    pc = (np.asarray(points, dtype=float) - T_base_cam[:3, 3]) @ T_base_cam[:3, :3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return camera.fx * pc[:, 0] / z + camera.cx, camera.fy * pc[:, 1] / z + camera.cy, z


def sample_pixels(camera: CameraModel, T_base_cam: np.ndarray, config: DetectorConfig) -> tuple[slice, slice]:
    """Row and column slices (crop + stride) covering the image rectangle the workspace box projects to."""
    lo, hi = np.asarray(config.workspace_min), np.asarray(config.workspace_max)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    u, v, z = project(corners, camera, T_base_cam)
    s = config.stride
    if np.any(z <= config.min_depth):  # the workspace reaches behind the camera: no crop
        return slice(0, camera.height, s), slice(0, camera.width, s)
    u0, u1 = int(np.clip(np.floor(u.min()), 0, camera.width)), int(np.clip(np.ceil(u.max()) + 1, 0, camera.width))
    v0, v1 = int(np.clip(np.floor(v.min()), 0, camera.height)), int(np.clip(np.ceil(v.max()) + 1, 0, camera.height))
    return slice(v0, v1, s), slice(u0, u1, s)


@dataclass(frozen=True)
class PixelGrid:
    """The sampled pixels of a camera and crop, with their viewing rays in the base frame (scaled so
    that depth along the optical axis times the ray is the point's offset from the camera centre)."""
    rows: slice
    cols: slice
    pixels: np.ndarray   # (K, 2) int (v, u), row-major over the crop
    rays: np.ndarray     # (K, 3) float32, base frame

    @classmethod
    def make(cls, camera: CameraModel, T_base_cam: np.ndarray, config: DetectorConfig) -> "PixelGrid":
        rows, cols = sample_pixels(camera, T_base_cam, config)
        v, u = np.meshgrid(np.arange(camera.height)[rows], np.arange(camera.width)[cols], indexing="ij")
        rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1)
        rays = rays.reshape(-1, 3) @ T_base_cam[:3, :3].T
        return cls(rows, cols, np.stack([v.ravel(), u.ravel()], 1), rays.astype(np.float32))


def back_project(depth: np.ndarray, grid: PixelGrid, T_base_cam: np.ndarray,
                 config: DetectorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in the base frame and their pixels (N, 2) (v, u), valid depth only."""
    z = depth[grid.rows, grid.cols].reshape(-1)
    with np.errstate(invalid="ignore"):
        valid = np.flatnonzero(np.isfinite(z) & (z > config.min_depth) & (z < config.max_depth))
    points = z[valid, None].astype(np.float32) * grid.rays[valid] + T_base_cam[:3, 3].astype(np.float32)
    return points, grid.pixels[valid]


def _cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def fit_table(points: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """The table plane (a, b, c, d), unit normal pointing up; DetectionError if there is none."""
    import open3d as o3d

    coarse = np.asarray(_cloud(points).voxel_down_sample(config.table_voxel_size).points)
    if len(coarse) < 10:
        raise DetectionError(f"no table: {len(points)} points in the workspace")
    # RANSAC among the points near the most common height only (the table is the largest horizontal
    # surface), then a least-squares refit to its inliers (RANSAC's plane is off by up to the threshold).
    counts, edges = np.histogram(coarse[:, 2], bins=max(1, int(np.ptp(coarse[:, 2]) / 0.005)))
    level = (edges[np.argmax(counts)] + edges[np.argmax(counts) + 1]) / 2
    near = coarse[np.abs(coarse[:, 2] - level) <= config.table_window]
    if len(near) < 3:
        raise DetectionError(f"no table: {len(near)} points near the most common height {level:.3f} m")
    o3d.utility.random.seed(config.seed)
    plane, _ = _cloud(near).segment_plane(config.plane_distance, 3, config.plane_iterations)
    plane = np.asarray(plane, dtype=float)
    plane /= np.linalg.norm(plane[:3])
    inliers = coarse[np.abs(coarse @ plane[:3] + plane[3]) <= config.plane_distance]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    if normal[2] < 0:
        normal = -normal
    plane = np.r_[normal, -normal @ centre]
    tilt = np.degrees(np.arccos(np.clip(plane[2], -1.0, 1.0)))
    share = len(inliers) / len(coarse)
    if tilt > config.max_table_tilt_deg or share < config.min_table_fraction:
        raise DetectionError(f"no table: the largest plane is tilted {tilt:.0f} deg and holds {share:.0%}"
                             f" of the workspace (need <= {config.max_table_tilt_deg:.0f} deg and"
                             f" >= {config.min_table_fraction:.0%})")
    return plane


def _table_z(plane: np.ndarray, x: float, y: float) -> float:
    a, b, c, d = plane
    return float(-(a * x + b * y + d) / c)


def _box(points: np.ndarray, plane: np.ndarray, config: DetectorConfig) -> Box | None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    cx, cy = (lo[:2] + hi[:2]) / 2
    table_z = _table_z(plane, cx, cy)
    top = hi[2]
    on_table = lo[2] - table_z <= config.support_tolerance
    bottom = table_z if on_table else lo[2]
    extents = np.array([hi[0] - lo[0], hi[1] - lo[1], top - bottom])
    if (top - table_z < config.min_object_height or extents[2] < config.min_object_height
            or min(extents[:2]) < config.min_extent
            or max(extents) > config.max_extent):
        return None
    yaw = footprint_yaw(points)
    return Box(np.array([cx, cy, (top + bottom) / 2]), extents, len(points), bool(on_table), yaw,
               footprint_sides(points, yaw))


def footprint_yaw(points: np.ndarray) -> float:
    """Yaw [rad] in [-pi/4, pi/4) of the sides of the minimum-area rectangle around ``points``' xy: the
    object's faces for a box-like object (its side faces project onto the footprint's edges)."""
    import cv2

    (_, _), (_, _), angle = cv2.minAreaRect(np.ascontiguousarray(points[:, :2], dtype=np.float32))
    return float((np.radians(angle) + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def voxel_centroids(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """The centroids of the occupied cells of a ``size`` grid [V, 3], and each point's cell [N]. The grid
    is Open3D ``voxel_down_sample``'s (its origin half a cell below the points' minimum), so are the centroids."""
    origin = points.min(axis=0) - size / 2
    cells, voxel_of, counts = np.unique(np.floor((points - origin) / size).astype(np.int64), axis=0,
                                        return_inverse=True, return_counts=True)
    voxel_of = voxel_of.ravel()
    sums = np.stack([np.bincount(voxel_of, points[:, d], len(cells)) for d in range(3)], axis=1)
    return sums / counts[:, None], voxel_of


def footprint_sides(points: np.ndarray, yaw: float) -> np.ndarray:
    """The sides [m] of ``points``' xy footprint along ``yaw`` and ``yaw`` + pi/2."""
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.asarray(points, dtype=float)[:, :2]
    local = np.stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]], axis=1)
    return np.ptp(local, axis=0)


def cluster_boxes(points: np.ndarray, plane: np.ndarray, config: DetectorConfig, main_only: bool) -> list[Box]:
    """Voxel-downsample, DBSCAN, a box per cluster (only the largest where ``main_only``)."""
    if len(points) < config.dbscan_min_points:
        return []
    voxels, voxel_of = voxel_centroids(points, config.voxel_size)
    if len(voxels) < config.min_cluster_points:
        return []
    labels = np.asarray(_cloud(voxels).cluster_dbscan(config.dbscan_eps, config.dbscan_min_points))
    counts = np.bincount(labels[labels >= 0]) if np.any(labels >= 0) else np.zeros(0, dtype=int)
    real = np.append(counts >= config.min_cluster_points, False)       # index -1: DBSCAN's noise
    point_cluster = np.where(real[labels], labels, -1)[voxel_of]        # each point's real cluster, or -1
    keep = [int(np.argmax(counts))] if main_only and counts.size else range(counts.size)
    boxes = []
    for k in keep:
        if counts[k] < config.min_cluster_points:
            continue
        # Voxel centroids sit up to one voxel inside the object's faces: fit the box to the raw points of the
        # cluster's (one voxel wider) bounds, so that extents are not shrunk by the grid, and the sparse
        # voxels at its edges that DBSCAN left as noise or a fragment count; those of another cluster do
        # not (a neighbour within the bounds: a block in the open box).
        cluster = voxels[labels == k]
        lo, hi = cluster.min(axis=0) - config.voxel_size, cluster.max(axis=0) + config.voxel_size
        inside = np.all((points >= lo) & (points <= hi), axis=1) & ((point_cluster == k) | (point_cluster < 0))
        box = _box(points[inside], plane, config)
        if box is not None:
            boxes.append(box)
    return boxes


def _overlap_volume(a: Box, b: Box) -> float:
    lo = np.maximum(a.center - a.extents / 2, b.center - b.extents / 2)
    hi = np.minimum(a.center + a.extents / 2, b.center + b.extents / 2)
    return float(np.prod(np.clip(hi - lo, 0.0, None)))


def suppress_overlaps(boxes: list[Box], share: float) -> list[Box]:
    """Largest first; drop a box with more than ``share`` of its volume inside one already kept
    (several masks of one object: the whole, a face, the table mask's leftover)."""
    kept: list[Box] = []
    for box in sorted(boxes, key=lambda b: -b.n_points):
        volume = float(np.prod(box.extents))
        if all(_overlap_volume(box, k) <= share * volume for k in kept):
            kept.append(box)
    return kept


def _outside_boxes(points: np.ndarray, boxes: Sequence[tuple[Sequence[float], Sequence[float]]]) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    for lo, hi in boxes:
        keep &= ~np.all((points >= np.asarray(lo)) & (points <= np.asarray(hi)), axis=1)
    return keep


@dataclass
class Detector:
    """Depth frame -> boxes. ``source`` is a mask source from ``make_mask_source``."""
    source: MaskSource = field(default_factory=GeometricSource)
    config: DetectorConfig = field(default_factory=DetectorConfig)
    _grid: tuple | None = field(default=None, init=False, repr=False)

    def detect(self, depth: np.ndarray, camera: CameraModel, T_base_camera_optical: np.ndarray,
               rgb: np.ndarray | None = None,
               exclude_boxes: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
               exclude_mask: np.ndarray | None = None) -> list[Box]:
        """Boxes of the objects on the table, sorted by x then y.

        ``depth``: (H, W) float metres along the optical axis, 0 or NaN where unknown. ``exclude_boxes``:
        (min, max) corners in the base frame of regions to drop (the arm's links); ``exclude_mask``:
        (H, W) bool, True for pixels to drop. An empty list for an empty table; DetectionError for
        inputs that cannot be used, with the reason.
        """
        cfg = self.config
        T = _check_transform(T_base_camera_optical)
        depth = np.asarray(depth)
        if depth.ndim != 2 or depth.size == 0:
            raise DetectionError(f"depth must be a non-empty (H, W) image, got shape {depth.shape}")
        if depth.dtype.kind != "f":
            raise DetectionError(f"depth must be float metres, got {depth.dtype} (convert 16UC1 millimetres first)")
        if depth.shape != (camera.height, camera.width):
            raise DetectionError(f"depth is {depth.shape[1]}x{depth.shape[0]}, camera_info {camera.width}x{camera.height}")
        if self.source.needs_rgb:
            if rgb is None or np.asarray(rgb).shape != depth.shape + (3,) or np.asarray(rgb).dtype != np.uint8:
                got = None if rgb is None else (np.asarray(rgb).shape, np.asarray(rgb).dtype)
                raise DetectionError(f"mask source {self.source.name} needs an rgb8 image registered to the"
                                     f" depth ({depth.shape + (3,)} uint8), got {got}")
        if exclude_mask is not None and np.asarray(exclude_mask).shape != depth.shape:
            raise DetectionError(f"exclude_mask has shape {np.asarray(exclude_mask).shape}, depth {depth.shape}")

        key = (camera, T.tobytes())
        if self._grid is None or self._grid[0] != key:  # the rays of a camera and crop, computed once
            self._grid = (key, PixelGrid.make(camera, T, cfg))
        points, pixels = back_project(depth, self._grid[1], T, cfg)
        if len(points) == 0:
            raise DetectionError(f"no valid depth in the workspace's image region (0, NaN or outside"
                                 f" [{cfg.min_depth}, {cfg.max_depth}] m)")
        keep = np.all((points >= cfg.workspace_min) & (points <= cfg.workspace_max), axis=1)
        if exclude_mask is not None:
            keep &= ~np.asarray(exclude_mask, dtype=bool)[pixels[:, 0], pixels[:, 1]]
        points, pixels = points[keep], pixels[keep]
        plane = fit_table(points, cfg)  # the arm is still in: small against the table, and above it
        above = np.flatnonzero(points @ plane[:3] + plane[3] > cfg.min_height)
        above = above[_outside_boxes(points[above], exclude_boxes)]
        scene = Scene(points[above], pixels[above], rgb, plane)
        boxes = []
        for idx in self.source.segments(scene):
            boxes += cluster_boxes(scene.points[idx], plane, cfg, main_only=self.source.one_object_per_segment)
        if self.source.one_object_per_segment:
            boxes = suppress_overlaps(boxes, cfg.overlap_suppression)
        return sorted(boxes, key=lambda b: (float(b.center[0]), float(b.center[1])))


def hidden(box: Box, depth: np.ndarray, camera: CameraModel, T_base_cam: np.ndarray,
           exclude_boxes: Sequence[tuple[Sequence[float], Sequence[float]]] = (), tolerance: float = 0.01,
           grid: int = 3, inset: float = 0.6) -> bool:
    """Whether a box that a depth frame did not detect may still be where it was: its centre lies outside
    ``exclude_boxes`` (the arm's links: a box inside them is being grasped, held or pushed), and the frame does
    not see past most of its top face. The face is sampled at ``grid`` x ``grid`` points over the middle
    ``inset`` of its sides; a sample is seen past where the depth at its pixel lies more than ``tolerance``
    beyond it along the optical axis (the table where a block stood). Nearer (the arm in front of it) or at it
    (too few of its points seen to make a box) is not seen past, nor is a sample outside the image or without
    depth. A hollow object whose inside is seen (the open box) counts as seen past: it is forgotten as before.
    """
    center, extents = np.asarray(box.center, dtype=float), np.asarray(box.extents, dtype=float)
    if not _outside_boxes(center[None], exclude_boxes)[0]:
        return False
    offsets = (np.arange(grid) + 0.5) / grid - 0.5
    dx, dy = np.meshgrid(offsets * inset * extents[0], offsets * inset * extents[1])
    top = np.stack([center[0] + dx.ravel(), center[1] + dy.ravel(), np.full(dx.size, center[2] + extents[2] / 2)], 1)
    u, v, z = project(top, camera, _check_transform(T_base_cam))
    with np.errstate(invalid="ignore"):
        u, v = np.round(u), np.round(v)
    inside = (z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    measured = np.full(len(top), np.nan)
    measured[inside] = np.asarray(depth, dtype=float)[v[inside].astype(int), u[inside].astype(int)]
    with np.errstate(invalid="ignore"):
        known = np.isfinite(measured) & (measured > 0)
        past = known & (measured > z + tolerance)
    return not (known.any() and past.sum() > known.sum() / 2)


def _overlap(a: Box, b: Box, margin: float = 0.01) -> bool:
    """Whether two boxes intersect by more than ``margin`` along every axis."""
    return bool(np.all(np.abs(np.asarray(a.center) - b.center) < (np.asarray(a.extents) + b.extents) / 2 - margin))


HELD_REACH = 0.03   # [m] over a box's top, where the fingers of a grasp of it are (BoxTracker, hidden tops)


class BoxTracker:
    """Stable ids within an episode: each frame's boxes take the id of the nearest known box (greedy,
    closest pairs first, within ``max_distance``); the others get new ids. Ids of boxes not seen (under
    the arm) are kept, with their last position, until ``reset``.

    Memory of hidden boxes: a box not detected in a frame stays in :attr:`remembered` (id -> its last box)
    while ``still_there(box)``, given to :meth:`update` (:func:`hidden` on that frame), holds and no box seen
    overlaps it; without ``still_there`` nothing is remembered. The workspace camera does not see a block
    behind the arm at a release, where the planner picks the next target.

    Hidden tops, the same way: a box seen lower than its last box by more than ``top_tolerance`` keeps the last
    top while the part between (the last box's footprint from this top to that) is ``still_there`` and no
    other box seen overlaps it, nor the space ``HELD_REACH`` over it (the fingers around a part lifted between
    two frames). The arm in front of a tower's upper block hid its top face from the workspace camera, the
    tower's box came out a block lower, and the planner's carry to it swept the block held into the one on
    top (seen on `stack`: the tower knocked over). A part taken away is seen past, or in the arm (grasped):
    the box is lowered. :attr:`raised` holds the ids of the last frame's boxes with a kept top."""

    def __init__(self, max_distance: float = 0.05, top_tolerance: float = 0.01):
        self.max_distance = max_distance
        self.top_tolerance = top_tolerance
        self.reset()

    def reset(self) -> None:
        self.tracks: dict[int, np.ndarray] = {}
        self.remembered: dict[int, Box] = {}
        self.raised: dict[int, float] = {}      # id -> the top [m] kept of each box of the last frame (hidden tops)
        self._last: dict[int, Box] = {}
        self._next = 0

    def update(self, boxes: Sequence[Box], still_there=None) -> tuple[list[int], list[Box]]:
        """The id of each box and the boxes, in order, those with a hidden top raised to it; :attr:`remembered`
        and :attr:`raised` are updated (see the class)."""
        ids = [-1] * len(boxes)
        known = list(self.tracks)
        if known and boxes:
            d = np.linalg.norm(np.array([b.center for b in boxes])[:, None] - np.array([self.tracks[k] for k in known])[None],
                               axis=2)
            for flat in np.argsort(d, axis=None):
                i, j = np.unravel_index(flat, d.shape)
                if d[i, j] > self.max_distance:
                    break
                if ids[i] < 0 and known[j] is not None:
                    ids[i], known[j] = known[j], None
        boxes, self.raised = list(boxes), {}
        for i, box in enumerate(boxes):
            if ids[i] < 0:
                ids[i], self._next = self._next, self._next + 1
            elif still_there is not None and ids[i] in self._last:
                boxes[i] = self._hidden_top(box, self._last[ids[i]], boxes, still_there)
                if boxes[i] is not box:
                    self.raised[ids[i]] = float(boxes[i].center[2] + boxes[i].extents[2] / 2)
            self.tracks[ids[i]] = np.asarray(box.center, dtype=float)
        seen_ids = set(ids)
        unseen = {k: b for k, b in self._last.items() if k not in seen_ids}
        self.remembered = {k: b for k, b in unseen.items() if still_there is not None and still_there(b)
                           and not any(_overlap(b, seen) for seen in boxes)}
        self._last = {**self.remembered, **dict(zip(ids, boxes))}
        return ids, boxes

    def _hidden_top(self, box: Box, last: Box, boxes: Sequence[Box], still_there) -> Box:
        """``box`` up to ``last``'s top where that is hidden (see the class), else ``box``."""
        top, last_top = (float(b.center[2] + b.extents[2] / 2) for b in (box, last))
        if last_top - top <= self.top_tolerance:
            return box
        part = Box(np.array([*last.center[:2], (top + last_top) / 2]), np.array([*last.extents[:2], last_top - top]),
                   0, False)
        over = Box(np.array([*last.center[:2], last_top + HELD_REACH / 2]), np.array([*last.extents[:2], HELD_REACH]),
                   0, False)
        if not (still_there(part) and still_there(over)) or any(_overlap(part, b) for b in boxes if b is not box):
            return box
        bottom = min(float(box.center[2] - box.extents[2] / 2), float(last.center[2] - last.extents[2] / 2))
        return replace(box, center=np.array([*box.center[:2], (bottom + last_top) / 2]),
                       extents=np.array([*box.extents[:2], last_top - bottom]))
