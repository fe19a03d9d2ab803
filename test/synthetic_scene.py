"""Synthetic depth for the perception tests: axis-aligned boxes on a table, rendered analytically
(ray / box slab intersection with numpy) through a pinhole camera. Ground truth is exact."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from skipvla_ros.core.detection import CameraModel

TABLE = ((0.0, -0.5, -0.03), (0.8, 0.5, 0.0))   # table top at z = 0 (base frame)
FLOOR = ((-3.0, -3.0, -0.80), (3.0, 3.0, -0.75))


def look_at(position, target) -> np.ndarray:
    """T_base_camera_optical for a camera at ``position`` looking at ``target`` (optical: z forward, y down)."""
    position, target = np.asarray(position, float), np.asarray(target, float)
    z = target - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = position
    return T


def camera(width=640, height=480, hfov_deg=69.0) -> CameraModel:
    f = width / 2 / np.tan(np.radians(hfov_deg) / 2)
    return CameraModel(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


CAMERA_POSE = look_at((0.95, 0.0, 0.65), (0.40, 0.0, 0.0))


def open_box(center_xy, outer=(0.14, 0.12, 0.06), wall=0.006):
    """The parts (AABBs) of an open box standing on the table, and its outer AABB."""
    cx, cy = center_xy
    ex, ey, ez = outer
    lo, hi = np.array([cx - ex / 2, cy - ey / 2, 0.0]), np.array([cx + ex / 2, cy + ey / 2, ez])
    parts = [(lo, np.array([hi[0], hi[1], wall])),                              # floor
             (lo, np.array([lo[0] + wall, hi[1], hi[2]])), (np.array([hi[0] - wall, lo[1], 0.0]), hi),
             (lo, np.array([hi[0], lo[1] + wall, hi[2]])), (np.array([lo[0], hi[1] - wall, 0.0]), hi)]
    return parts, (lo, hi)


@dataclass
class SyntheticScene:
    objects: list = field(default_factory=list)   # (lo, hi) outer AABB of each object: ground truth
    parts: list = field(default_factory=list)     # AABBs that are rendered
    table: bool = True

    def add_block(self, center, size):
        c, s = np.asarray(center, float), np.asarray(size, float)
        lo, hi = c - s / 2, c + s / 2
        self.objects.append((lo, hi))
        self.parts.append((lo, hi))
        return self

    def add_open_box(self, center_xy, outer=(0.14, 0.12, 0.06)):
        parts, outer_box = open_box(center_xy, outer)
        self.objects.append(outer_box)
        self.parts += parts
        return self

    def centers(self) -> np.ndarray:
        return np.array([(lo + hi) / 2 for lo, hi in self.objects]).reshape(-1, 3)

    def render(self, cam: CameraModel | None = None, T=CAMERA_POSE) -> tuple[np.ndarray, np.ndarray]:
        """(depth, ids): (H, W) float32 depth along the optical axis [m], inf where a ray hits nothing;
        (H, W) int index of the object each pixel sees, -1 for the table, -2 for the floor or nothing."""
        cam = cam or camera()
        u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
        d = rays @ T[:3, :3].T     # ray directions in the base frame; t along them is the optical depth
        o = T[:3, 3]
        depth = np.full(len(d), np.inf)
        ids = np.full(len(d), -2)
        owner = [self._owner(lo, hi) for lo, hi in self.parts]
        boxes = list(zip(self.parts, owner)) + ([(TABLE, -1)] if self.table else []) + [(FLOOR, -2)]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            for (lo, hi), k in boxes:
                t1, t2 = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
                near = np.nanmax(np.minimum(t1, t2), axis=1)
                far = np.nanmin(np.maximum(t1, t2), axis=1)
                closer = (near <= far) & (near > 0) & (near < depth)
                depth = np.where(closer, near, depth)
                ids = np.where(closer, k, ids)
        shape = (cam.height, cam.width)
        return depth.reshape(shape).astype(np.float32), ids.reshape(shape)

    def _owner(self, lo, hi) -> int:
        for k, (olo, ohi) in enumerate(self.objects):
            if np.all(np.asarray(lo) >= olo - 1e-9) and np.all(np.asarray(hi) <= ohi + 1e-9):
                return k
        raise ValueError("a part outside every object")


def colour(ids: np.ndarray) -> np.ndarray:
    """An rgb8 image for an id map: grey table, dark floor, a colour per object."""
    palette = np.array([[200, 40, 40], [40, 160, 40], [40, 40, 200], [200, 160, 40], [160, 40, 200],
                        [40, 200, 200], [120, 80, 40], [230, 120, 160]], dtype=np.uint8)
    rgb = np.where(ids[..., None] == -1, np.uint8(170), np.uint8(40)).astype(np.uint8).repeat(3, axis=2)
    objects = ids >= 0
    rgb[objects] = palette[ids[objects] % len(palette)]
    return rgb


def standard_scene() -> SyntheticScene:
    """Four blocks of different sizes and an open box."""
    return (SyntheticScene()
            .add_block((0.30, -0.20, 0.02), (0.04, 0.04, 0.04))
            .add_block((0.50, 0.14, 0.025), (0.05, 0.03, 0.05))
            .add_block((0.22, 0.20, 0.015), (0.03, 0.03, 0.03))
            .add_block((0.56, -0.14, 0.02), (0.04, 0.06, 0.04))
            .add_open_box((0.36, 0.0)))


def occluded(scene: SyntheticScene) -> SyntheticScene:
    """``scene`` with a block above the workspace crop (z > 0.35 m) on the rays from CAMERA_POSE to the first
    block of standard_scene: not an object, but nothing behind it is seen (as the arm at a release hides the
    next block from the workspace camera)."""
    occluder = (np.array([0.71, -0.09, 0.43]), np.array([0.77, -0.04, 0.48]))
    scene.parts.append(occluder)
    scene.objects.append(occluder)
    return scene
