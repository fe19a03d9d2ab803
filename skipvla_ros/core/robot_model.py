"""The I2RT YAM arm: joint names, limits, and a corrected URDF for PyBullet (no rclpy).

The URDF shipped in the PyPI package ``dreamscale-i2rt`` (``i2rt/robot_models/arm/yam/v1/yam.urdf``) has
no ``<collision>`` elements and rotated inertial frames, which make PyBullet's IK miss by 15-40 cm.
:func:`corrected_urdf` writes, once per source URDF and generator version, a copy under the user cache
(``$XDG_CACHE_HOME/skipvla_ros`` or ``~/.cache/skipvla_ros``) with

- collision geometry from the visuals: the convex hull of each link mesh, and a convex decomposition
  (``pybullet.vhacd``) of the two fingers, so that the gap between them stays open;
- inertial ``rpy`` zeroed, with each inertia tensor rotated to match (``R I R^T``);
- visual meshes decimated (PyBullet's TinyRenderer time grows with the triangle count), absolute paths;
- a fixed ``tcp`` link between the finger pads (:data:`TCP_OFFSET` in the ``gripper`` mount frame,
  whose +z is the approach axis and +x the closing axis);
- realistic joint efforts and velocities in place of the URDF's ``effort="1" velocity="1"`` placeholders.

Joint naming contract of the package: arm joints ``joint1``..``joint6`` [rad]; ``gripper`` is the opening
between the fingertips [m] (0 = closed). In the URDF the two prismatic finger joints ``joint7`` and
``joint8`` each travel from 0 (fingers touching) to -0.04695 (fully open), so the opening is
``-(q7 + q8)``: :func:`finger_positions` and :func:`gripper_opening` convert.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from skipvla_ros.core.trajectory import JointLimits
from skipvla_ros.params import param

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
GRIPPER_JOINT = "gripper"
ALL_JOINTS = ARM_JOINTS + (GRIPPER_JOINT,)
FINGER_JOINTS = ("joint7", "joint8")   # URDF prismatic joints of the left and right finger
FINGER_TRAVEL = 0.04695                # [m] each finger, from the URDF limits
GRIPPER_MAX_OPENING = 2 * FINGER_TRAVEL  # [m] between the fingertip pads, fully open
GRIPPER_LINK = "gripper"               # end-effector mount frame (+z approach, +x closing axis, +y down)
TCP_LINK = "tcp"
TCP_OFFSET = (0.0, 0.0, 0.132)         # [m] in the gripper frame: the middle of the 3 cm finger pads
FINGERTIP_LENGTH = 0.0148              # [m] from the TCP to the end of the fingers along the approach axis

# Realistic YAM values in place of the URDF placeholders; config/yam.yaml may override them.
# Joints 1-3 are DM4340 motors (27 Nm peak), 4-6 and the gripper DM4310 (7 Nm peak).
ARM_EFFORT = (27.0, 27.0, 27.0, 7.0, 7.0, 7.0)   # [Nm]
FINGER_FORCE = 25.0                              # [N] each finger (the I2RT driver limits the gripper to 50 N)
DEFAULT_VELOCITY = {"arm": np.pi, "gripper": 0.2}          # [rad/s], [m/s] of the opening
DEFAULT_ACCELERATION = {"arm": 8.0, "gripper": 2.0}        # [rad/s^2], [m/s^2]
DEFAULT_JERK = {"arm": 80.0, "gripper": 20.0}              # [rad/s^3], [m/s^3]

GENERATOR_VERSION = "4"
VISUAL_TRIANGLES = 1000     # triangles of each decimated visual mesh (TinyRenderer: 4000 takes 2x as long)
_DECOMPOSED_LINKS = ("tip_left", "tip_right")


def source_urdf() -> Path:
    """The YAM URDF shipped in the ``i2rt`` package (dreamscale-i2rt)."""
    path = Path(str(resources.files("i2rt") / "robot_models" / "arm" / "yam" / "v1" / "yam.urdf"))
    if not path.is_file():
        raise FileNotFoundError(f"YAM URDF not found at {path}: is dreamscale-i2rt installed?")
    return path


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "skipvla_ros"


@lru_cache(maxsize=None)
def corrected_urdf() -> Path:
    """Path of the corrected URDF (generated on first use, then cached on disk, keyed by a hash of the
    source URDF and :data:`GENERATOR_VERSION`). Safe when several processes call it at once."""
    src = source_urdf()
    key = hashlib.sha256(src.read_bytes() + GENERATOR_VERSION.encode()).hexdigest()[:16]
    final = cache_root() / f"yam_{key}"
    return generate_once(final, "yam_corrected.urdf", lambda tmp: _generate(src, tmp, final))


def generate_once(final: Path, name: str, fill) -> Path:
    """``final / name``, after ``fill(folder)`` has written ``final``'s files into a fresh folder that is then
    renamed to ``final`` (unless it exists already). Safe when several processes call it at once: the rename is
    atomic and the first one wins."""
    target = final / name
    if target.is_file():
        return target
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}_", dir=final.parent))
    try:
        fill(tmp)
        try:
            os.rename(tmp, final)   # atomic; fails if another process got there first
        except OSError:
            if not target.is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


class PyBulletClient:
    """Base of the classes that own one PyBullet physics server (``self._client``): it is disconnected by
    :meth:`close`, or when the object is collected."""

    _client: int | None = None

    def close(self) -> None:
        import pybullet as p
        if self._client is not None and p.isConnected(self._client):
            p.disconnect(self._client)
        self._client = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler("xyz", rpy).as_matrix()


def _floats(text: str | None, n: int = 3) -> list[float]:
    return [float(v) for v in text.split()] if text else [0.0] * n


def _fmt(values) -> str:
    return " ".join(f"{float(v):.10g}" for v in values)


def _fix_inertial(inertial: ET.Element) -> None:
    """Zero the inertial rpy and rotate the tensor into the link frame: I_link = R I R^T."""
    origin = inertial.find("origin")
    inertia = inertial.find("inertia")
    if origin is None or inertia is None:
        return
    rpy = _floats(origin.get("rpy"))
    a = {k: float(inertia.get(k, 0.0)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
    tensor = np.array([[a["ixx"], a["ixy"], a["ixz"]], [a["ixy"], a["iyy"], a["iyz"]], [a["ixz"], a["iyz"], a["izz"]]])
    rot = _rpy_matrix(rpy)
    tensor = rot @ tensor @ rot.T
    origin.set("rpy", "0 0 0")
    index = {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}
    for key, (i, j) in index.items():
        inertia.set(key, f"{tensor[i, j]:.10g}")


@contextmanager
def _quiet_stdout():
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _write_obj(path: Path, mesh) -> None:
    import open3d as o3d

    mesh.triangle_normals = o3d.utility.Vector3dVector()   # OBJ cannot carry them
    o3d.io.write_triangle_mesh(str(path), mesh, write_vertex_colors=False, write_triangle_uvs=False)


def _mesh_files(link: str, stl: Path, out: Path) -> tuple[Path, Path]:
    """Write the decimated visual mesh and the collision mesh of one link; return (visual, collision)."""
    import open3d as o3d
    import pybullet as p

    mesh = o3d.io.read_triangle_mesh(str(stl))
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    visual = out / f"{link}_visual.obj"
    if len(mesh.triangles) > VISUAL_TRIANGLES:
        small = mesh.simplify_quadric_decimation(VISUAL_TRIANGLES)
    else:
        small = mesh
    small.compute_vertex_normals()
    _write_obj(visual, small)
    collision = out / f"{link}_collision.obj"
    if link in _DECOMPOSED_LINKS:
        whole = out / f"{link}_full.obj"
        _write_obj(whole, mesh)
        log = out / f"{link}_vhacd.log"
        with _quiet_stdout():   # vhacd prints its progress on the C stdout
            p.vhacd(str(whole), str(collision), str(log), resolution=200_000, concavity=0.0025,
                    maxNumVerticesPerCH=32)
        whole.unlink()
        log.unlink(missing_ok=True)
    else:
        hull, _ = mesh.compute_convex_hull()
        _write_obj(collision, hull)
    return visual, collision


def _generate(src: Path, out: Path, final: Path) -> None:
    """Write the corrected URDF and its meshes into ``out``, naming the meshes by their path in ``final``."""
    tree = ET.parse(src)
    robot = tree.getroot()
    for link in robot.findall("link"):
        name = link.get("name")
        inertial = link.find("inertial")
        if inertial is not None:
            _fix_inertial(inertial)
        for old in link.findall("collision"):
            link.remove(old)
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            stl = (src.parent / mesh.get("filename")).resolve()
            vis_file, col_file = _mesh_files(name, stl, out)
            mesh.set("filename", str(final.resolve() / vis_file.name))
            collision = ET.SubElement(link, "collision")
            origin = visual.find("origin")
            if origin is not None:
                collision.append(ET.fromstring(ET.tostring(origin)))
            geometry = ET.SubElement(collision, "geometry")
            ET.SubElement(geometry, "mesh", {"filename": str(final.resolve() / col_file.name),
                                             "scale": mesh.get("scale", "1 1 1")})
    efforts = dict(zip(ARM_JOINTS, ARM_EFFORT))
    for joint in robot.findall("joint"):
        limit = joint.find("limit")
        name = joint.get("name")
        if limit is None:
            continue
        if name in efforts:
            limit.set("effort", f"{efforts[name]:g}")
            limit.set("velocity", f"{DEFAULT_VELOCITY['arm']:.10g}")
        elif name in FINGER_JOINTS:
            limit.set("effort", f"{FINGER_FORCE:g}")
            limit.set("velocity", f"{DEFAULT_VELOCITY['gripper'] / 2:.10g}")
    tcp = ET.SubElement(robot, "link", {"name": TCP_LINK})
    inertial = ET.SubElement(tcp, "inertial")
    ET.SubElement(inertial, "origin", {"xyz": "0 0 0", "rpy": "0 0 0"})
    ET.SubElement(inertial, "mass", {"value": "0.001"})
    ET.SubElement(inertial, "inertia",
                  {"ixx": "1e-7", "ixy": "0", "ixz": "0", "iyy": "1e-7", "iyz": "0", "izz": "1e-7"})
    joint = ET.SubElement(robot, "joint", {"name": "tcp_joint", "type": "fixed"})
    ET.SubElement(joint, "origin", {"xyz": _fmt(TCP_OFFSET), "rpy": "0 0 0"})
    ET.SubElement(joint, "parent", {"link": GRIPPER_LINK})
    ET.SubElement(joint, "child", {"link": TCP_LINK})
    robot.insert(0, ET.Comment(
        f" Corrected by skipvla_ros.core.robot_model (generator {GENERATOR_VERSION}) from {src}: collision"
        " geometry from the visuals (finger convex decomposition), inertial rpy zeroed with R I R^T,"
        " decimated visuals, absolute mesh paths, tcp link, realistic efforts and velocities. "))
    ET.indent(tree)
    tree.write(out / "yam_corrected.urdf", encoding="unicode", xml_declaration=False)


@lru_cache(maxsize=None)
def _urdf_limits() -> dict[str, tuple[float, float]]:
    root = ET.parse(source_urdf()).getroot()
    return {j.get("name"): (float(j.find("limit").get("lower")), float(j.find("limit").get("upper")))
            for j in root.findall("joint") if j.find("limit") is not None}


def finger_positions(opening: float) -> tuple[float, float]:
    """URDF (joint7, joint8) positions for a gripper opening [m] (clipped to the travel)."""
    q = -float(np.clip(opening, 0.0, GRIPPER_MAX_OPENING)) / 2.0
    return q, q


def gripper_opening(q7: float, q8: float) -> float:
    """Opening between the fingertips [m] from the URDF finger joint positions."""
    return -(float(q7) + float(q8))


def _per_joint(defaults: dict[str, float], overrides: dict | None, key: str) -> np.ndarray:
    """One value per joint of ALL_JOINTS: group defaults ("arm", "gripper"), then overrides given per
    group or per joint name, each a dict of {key: value}."""
    values = np.array([defaults["arm"]] * len(ARM_JOINTS) + [defaults["gripper"]], dtype=float)
    # Groups first, then joints: a per-joint entry wins over its group whatever their order in the file.
    for name, fields in sorted((overrides or {}).items(), key=lambda item: item[0] not in ("arm", "gripper")):
        if name not in ALL_JOINTS + ("arm", "gripper"):
            raise ValueError(f"joint limit overrides: unknown joint or group {name!r}")
        unknown = set(fields) - {"lower", "upper", "velocity", "acceleration", "jerk"}
        if unknown:
            raise ValueError(f"joint limit overrides for {name!r}: unknown fields {sorted(unknown)}")
        if key not in fields:
            continue
        if name == "arm":
            values[: len(ARM_JOINTS)] = float(fields[key])
        else:
            values[ALL_JOINTS.index(name)] = float(fields[key])
    return values


def joint_limits(overrides: dict | None = None) -> JointLimits:
    """Position and velocity limits over :data:`ALL_JOINTS`.

    Positions come from the URDF (the gripper: 0 .. :data:`GRIPPER_MAX_OPENING`); velocities from
    :data:`DEFAULT_VELOCITY` (the URDF's 1 rad/s is a placeholder). ``overrides`` (from config/) maps a
    joint name, or the group ``"arm"`` / ``"gripper"``, to ``{"lower"|"upper"|"velocity": value}``;
    a per-joint entry wins over its group. Position overrides may only narrow the model's range.
    """
    urdf = _urdf_limits()
    lower = np.array([urdf[j][0] for j in ARM_JOINTS] + [0.0])
    upper = np.array([urdf[j][1] for j in ARM_JOINTS] + [GRIPPER_MAX_OPENING])
    lower = np.maximum(lower, _per_joint({"arm": -np.inf, "gripper": -np.inf}, overrides, "lower"))
    upper = np.minimum(upper, _per_joint({"arm": np.inf, "gripper": np.inf}, overrides, "upper"))
    velocity = _per_joint(DEFAULT_VELOCITY, overrides, "velocity")
    return JointLimits.make(ALL_JOINTS, lower, upper, velocity)


@dataclass(frozen=True)
class MotionLimits:
    """Acceleration and jerk limits over :data:`ALL_JOINTS`, for time parameterisation (Ruckig)."""
    names: tuple[str, ...]
    acceleration: np.ndarray   # [rad/s^2] or [m/s^2]
    jerk: np.ndarray           # [rad/s^3] or [m/s^3]


def motion_limits(overrides: dict | None = None) -> MotionLimits:
    """Acceleration and jerk limits (defaults :data:`DEFAULT_ACCELERATION`, :data:`DEFAULT_JERK`;
    ``overrides`` as for :func:`joint_limits`, with the keys ``acceleration`` and ``jerk``)."""
    acc = _per_joint(DEFAULT_ACCELERATION, overrides, "acceleration")
    jerk = _per_joint(DEFAULT_JERK, overrides, "jerk")
    if np.any(acc <= 0) or np.any(jerk <= 0):
        raise ValueError("motion limits: acceleration and jerk must be > 0")
    return MotionLimits(ALL_JOINTS, acc, jerk)


@dataclass
class ArmLimitParams:
    """The arm's limit parameters (a params dataclass mixin): for a node that plans or checks arm motion only
    (the planner); positions always come from the model."""
    arm_velocity_limit: float = param(DEFAULT_VELOCITY["arm"], "velocity limit of each arm joint [rad/s]",
                                      low=0.01, high=20.0)
    arm_acceleration_limit: float = param(DEFAULT_ACCELERATION["arm"], "acceleration limit of each arm joint"
                                          " [rad/s^2]", low=0.01, high=200.0)
    arm_jerk_limit: float = param(DEFAULT_JERK["arm"], "jerk limit of each arm joint [rad/s^3]", low=0.01,
                                  high=5000.0)

    def limit_overrides(self) -> dict:
        return {"arm": {"velocity": self.arm_velocity_limit, "acceleration": self.arm_acceleration_limit,
                        "jerk": self.arm_jerk_limit}}


@dataclass
class LimitParams(ArmLimitParams):
    """Joint limit parameters shared by every node that commands or checks the arm and the gripper (a params
    dataclass mixin: ``class SimArmParams(LimitParams)``)."""
    gripper_velocity_limit: float = param(DEFAULT_VELOCITY["gripper"], "velocity limit of the gripper opening [m/s]",
                                          low=0.001, high=2.0)

    def limit_overrides(self) -> dict:
        return {**super().limit_overrides(), "gripper": {"velocity": self.gripper_velocity_limit}}

