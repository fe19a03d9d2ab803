"""The low-level motion planner P of the paper (Sec. Method, Eq. 9) and the hover target of the target pose
predictor: from the joint state, the detected boxes and the box the scorer chose, a collision-free,
time-parameterised joint trajectory to a top-down hover pose above that box. No rclpy here.

Shaped like MoveIt's planning pipeline: request adapters -> planner -> response adapters. Each stage
is a plain function ``stage(ctx: PlanningContext) -> None`` that reads and fills the context, or raises
:class:`PlanningError` with a :class:`Result` and the reason; :data:`PIPELINE` lists them in order and
:meth:`Planner.plan` runs them, timing each:

1. ``check_request``: start state finite and within the joint bounds (an excursion up to
   ``bounds_tolerance`` is clipped, as MoveIt's FixStartStateBounds), boxes finite, the box grasped (if
   given) usable, a target given.
2. ``load_scene``: the collision scene on a PyBullet DIRECT client: the table (top at ``table_height``,
   raised by ``table_margin``), every detected box as a static cuboid inflated by ``box_margin``,
   self-collision of the arm (the corrected URDF), and a held object attached to the gripper.
3. ``check_start``: the start state collision-free. A start inside or touching an obstacle the arm is
   leaving (the tray after a release, the table after a grasp) is fixed by a short straight retreat
   along the TCP's approach axis (up, for a top-down gripper) with those contacts allowed, up to
   ``retreat_distance``; otherwise INVALID_START with the colliding pairs named. With the gripper open
   and the TCP less than ``release_clearance`` above the surface under it, the retreat reaches that
   height, and is ``release_rise`` long, at least (a post-place retreat): what the fingers just let go of is
   not among the obstacles.
4. ``target_pose``: the hover pose (:func:`hover_pose`) above the target box, one per candidate yaw; above the
   top of its stack where other boxes rest on it (:func:`stack_top`, chosen in ``load_scene``).
5. ``goal_ik``: IK (``core.kinematics``, PyBullet DLS on the same URDF) of each yaw from the reference
   top-down posture turned towards the target (:meth:`Planner.posture_seed`); where no solution is within
   the joint limits and collision-free, from the start state and then random seeds. Of the free solutions
   the one the arm reaches soonest is the goal (IK_FAILURE otherwise, naming what the solutions hit: a
   blocked goal).
6. ``plan``: the straight joint-space line when it is free (the common case in a sparse scene, and
   the shortest path), otherwise OMPL RRTConnect in joint space with the PyBullet validity checker,
   within ``planning_time``. Before RRTConnect a retreat is lengthened, up to ``retreat_distance``, until
   the line from its end to the goal is free (a pick's post-grasp retreat). Straight lines are checked at
   the planner's states and the midpoints between them, the states ``validate`` checks.
7. ``simplify``: OMPL's ``reduceVertices`` and ``collapseCloseVertices`` (cheap shortcutting; the full
   ``simplify`` with B-spline smoothing takes tens of ms and adds waypoints).
8. ``time_parameterize``: Ruckig, one segment per waypoint pair with zero velocity and acceleration at
   the waypoints, phase-synchronised (the joints move on the straight line between waypoints), within
   the joint velocity, acceleration and jerk limits times ``velocity_scale`` / ``acceleration_scale``
   (jerk scales with acceleration). ``intermediate_positions`` is never used (the community build of
   Ruckig sends it to a cloud API).
9. ``validate``: the timed trajectory re-checked before it is returned: every sample within the
   position, velocity and acceleration limits and on the planned line, and collision-free at states
   sampled from the timed trajectory no more than ``check_resolution / 2`` apart (the planner's states on
   a straight line and the midpoints between them; RRTConnect's edges were checked on OMPL's own grid).

Collision model, held objects and the target (documented choices):

- Resolution and margins: on a joint-space line no point of the arm (or of the held object) moves more
  than ``sum_i reach_i |dq_i|`` (``reach_i``: how far the geometry moved by joint i gets from its axis,
  from the model). The planner checks states at most ``check_resolution`` [m] of that motion apart (its
  straight lines with the midpoints too), the validation states at most ``check_resolution / 2`` apart on
  every segment of the timed trajectory, so every point of the arm is within ``check_resolution / 4`` of a
  pose that validation checked, which the margins (``box_margin``, ``table_margin`` >=
  ``check_resolution / 4`` + ``HULL_INSIDE_M``, the planning hulls' shortfall below) cover. RRTConnect's
  own edge checks use the equivalent L2 joint-space resolution, on a grid of their own: only the
  validation's covers its edges to ``check_resolution / 4`` (the midpoints of the planner's grid left
  points up to 3 cm from a checked pose on its edges).
- Model: :func:`collision_urdf`, the corrected URDF with one convex hull of <= 64 vertices per link (at
  most 1.4 mm inside the full hulls), twice as fast to check. Self-collision: PyBullet's parent-child
  exclusion plus the pairs in contact at the zero pose (the two fingers); the finger opening is the start
  state's (a transit does not move the gripper).
- Held object: the gripper is closed on something when its opening is above ``empty_grip_opening`` and
  below ``held_max_opening``, or its fingers stopped more than ``held_squeeze_m`` above the opening commanded
  (the request's ``setpoint``: squeezing an object wider than that, as the arbiter reads it). A detected
  box containing the TCP (grown by ``held_tolerance``), no wider than the open gripper on its narrower horizontal side and reaching ``HELD_MIN_REACH`` above the fingertips
  (not the block under the one held) is then the held object, of several the one whose
  centre is nearest the TCP (a block grasped at the tray's rim is inside the tray's grown box too); it
  leaves the obstacles and rides on the TCP as a cuboid of its extents, and the others stay obstacles.
  With none
  detected (the detector cuts the points around the gripper out): the request's ``grasped`` box (the one
  the last transit went to, before the grasp), where it passes the same test, whole, with the boxes inside it
  (its part below the cut: a tall object leaves a box of its own there, which looked like a block under the
  one held); else a cube as wide as the opening. The attached cuboid collides with the table, the boxes and the arm, not the gripper and
  fingers holding it. The held box cannot be the target (NO_TARGET).
- Open fingers: an object the gripper just let go of is between them, where the detector cuts the points
  out, so it is no obstacle, and a transit from there can sweep it away (the height ablation ends a place
  that low). Hence the post-place retreat of ``check_start``: the TCP first rises to ``release_clearance``
  above the surface under it; the fingertips, 1.5 cm below the TCP, then clear an object of up to about
  5 cm at the default 0.07 m. It rises by ``release_rise`` at least: the surface read can be too low, where
  the object under the one let go of is hidden as well (a tower's base under the arm, its top between the
  fingers: seen on `stack` once the indicator switched at the release, the table read as the surface, a 1 cm
  retreat, and the transit took the block off the tower).
- Target: it stays an obstacle (a transit never passes through it), inflated by ``box_margin`` on its
  sides and below but not above its top face, so the hover pose ``clearance`` above the true top face
  is never invalidated by the target's margin. A held object reaching further below the TCP than
  ``clearance`` less ``box_margin`` and ``HELD_HOVER_GAP`` raises the hover by that much.
"""

from __future__ import annotations

import enum
import re
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from skipvla_ros.core import robot_model
from skipvla_ros.core.indicator import SQUEEZE_M
from skipvla_ros.core.kinematics import Kinematics, top_down_quat
from skipvla_ros.core.trajectory import JointLimits

N_ARM = len(robot_model.ARM_JOINTS)
IK_POS_TOL = 2e-3       # [m] a goal's TCP within this of the hover position (0.4 mm seen)
IK_ROT_TOL = 0.02       # [rad] and within this of its orientation
RETREAT_STEP = 0.02     # [m] a retreat lengthened for a free line to the goal grows by this
HELD_MIN_REACH = 0.005  # [m] a held box's top is at least this above the fingertips (between the fingers)
HELD_HOVER_GAP = 0.01   # [m] a held object's lowest point at the hover is this beyond box_margin above the target


class Result(str, enum.Enum):
    """Outcome of a plan request (like nav2's TaskResult); the value is what the status topic carries."""
    SUCCESS = "success"
    NO_TARGET = "no_target"
    IK_FAILURE = "ik_failure"
    PLANNING_FAILURE = "planning_failure"
    INVALID_START = "invalid_start"
    SUPERSEDED = "superseded"   # not planned: a newer request came before it was served (the newest is served)


class PlanningError(Exception):
    """A stage's failure: the result and the reason (``str()``)."""

    def __init__(self, result: Result, reason: str):
        super().__init__(reason)
        self.result = result


@dataclass
class PlannerConfig:
    """Settings of the planner (the planner node's parameters of the same names)."""
    clearance: float = 0.08           # [m] TCP above the target's top face at the hover pose (>= 0.08)
    box_margin: float = 0.017         # [m] growth of each detected box (>= check_resolution / 4 + HULL_INSIDE_M)
    table_height: float = 0.0         # [m] table top in the base frame
    table_margin: float = 0.017       # [m] the table top is raised by this (>= check_resolution / 4 + HULL_INSIDE_M)
    check_resolution: float = 0.06    # [m] motion of any point of the arm between the planner's checks
    planning_time: float = 0.05       # [s] RRTConnect time limit
    ik_seeds: int = 4                 # IK seeds per candidate yaw (posture, start, then random)
    square_tolerance: float = 0.01    # [m] footprint sides this close: 4 grasp yaws (else 2, across the narrow side)
    velocity_scale: float = 0.5       # fraction of the joint velocity limits
    acceleration_scale: float = 0.5   # fraction of the joint acceleration and jerk limits
    sample_period: float = 0.02       # [s] between trajectory samples
    bounds_tolerance: float = 0.01    # [rad] start excursion beyond a joint limit that is clipped
    retreat_distance: float = 0.12    # [m] longest retreat out of a start in contact (also lengthened)
    release_clearance: float = 0.07   # [m] an open gripper's TCP below this above the surface under it rises to it
    release_rise: float = 0.05        # [m] and by at least this much (the surface read may be too low: see below)
    empty_grip_opening: float = 0.004  # [m] at or below: closed on nothing
    held_max_opening: float = 0.06    # [m] below (and above empty_grip_opening): closed on an object
    held_squeeze_m: float = SQUEEZE_M  # [m] fingers stopped this far above the set-point: closed on an object
    held_tolerance: float = 0.02      # [m] a box containing the TCP grown by this is the held one
    seed: int = 0                     # IK random seeds and OMPL's (process-wide, set once)

    def __post_init__(self):
        if self.clearance < 0.08:
            raise ValueError("clearance must be >= 0.08 m above the target's top face (a realistic hover)")
        for name in ("box_margin", "table_margin", "bounds_tolerance", "retreat_distance", "held_tolerance",
                     "empty_grip_opening", "held_squeeze_m", "release_clearance", "release_rise"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        for name in ("check_resolution", "planning_time", "sample_period"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0")
        if not (0 < self.velocity_scale <= 1 and 0 < self.acceleration_scale <= 1):
            raise ValueError("velocity_scale and acceleration_scale must be in (0, 1]")
        if self.ik_seeds < 1:
            raise ValueError("ik_seeds must be >= 1")
        if min(self.box_margin, self.table_margin) < self.check_resolution / 4 + HULL_INSIDE_M - 1e-12:
            raise ValueError(f"box_margin and table_margin must be >= check_resolution / 4 + {HULL_INSIDE_M}"
                             f" ({self.check_resolution / 4 + HULL_INSIDE_M:.4f} m): the margins cover the motion"
                             " between checks and the planning hulls' shortfall")


# ----------------------------------------------------------------------------- boxes and the hover pose
MAX_BOX_EXTENT = 2.0    # [m] a box larger along any axis is no object on a tabletop (a detector fault)
MAX_BOX_DISTANCE = 5.0  # [m] nor one whose centroid is further from the base


def usable_boxes(boxes) -> np.ndarray:
    """Per box [K, 6]: finite, extents in (0, MAX_BOX_EXTENT], centroid within MAX_BOX_DISTANCE of the base.
    (Huge boxes poison the scene: PyBullet misses contacts with boxes of 1e16 m, a parked one of 400 m still
    encloses the arm, and one taken for the held object makes the checks' step count explode.)"""
    arr = np.asarray(boxes, dtype=float).reshape(-1, 6)
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(arr), axis=1) & np.all(arr[:, 3:] > 0, axis=1)
                & np.all(arr[:, 3:] <= MAX_BOX_EXTENT, axis=1) & (np.linalg.norm(arr[:, :3], axis=1) <= MAX_BOX_DISTANCE))


def finite_boxes(boxes) -> tuple[np.ndarray, np.ndarray]:
    """(the usable boxes [K, 6] (:func:`usable_boxes`), the indices kept of the input)."""
    arr = np.asarray(boxes, dtype=float).reshape(-1, 6)
    keep = usable_boxes(arr)
    return arr[keep], np.nonzero(keep)[0]


_top_down_quat = lru_cache(maxsize=64)(top_down_quat)     # the candidate yaws repeat


def stack_top(boxes, target: int, exclude=(), gap: float = 0.02) -> int:
    """The box on top of the stack ``target`` is the bottom of: a box whose footprint centre lies within the one
    under it and whose bottom face is within ``gap`` [m] of that one's top face rests on it (a tower the
    detector saw as two boxes, its base's top cut short by the block on it). ``target`` if nothing rests on it;
    boxes in ``exclude`` (the held one) are not part of a stack."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 6)
    top, others = int(target), [k for k in range(len(boxes)) if k != int(target) and k not in exclude]
    while True:
        b = boxes[top]
        on = [k for k in others if np.all(np.abs(boxes[k, :2] - b[:2]) <= b[3:5] / 2)
              and abs((boxes[k, 2] - boxes[k, 5] / 2) - (b[2] + b[5] / 2)) <= gap]
        if not on:
            return top
        top = max(on, key=lambda k: boxes[k, 2] + boxes[k, 5] / 2)
        others.remove(top)


def hover_pose(box, clearance: float = 0.08, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Top-down TCP pose (position [3], quaternion xyzw [4]) ``clearance`` [m] above the top face of
    ``box`` (centroid xyz, extents xyz, axis-aligned in the base frame), over its centre, with the
    fingers' closing axis at ``yaw`` [rad] about the base z axis."""
    box = np.asarray(box, dtype=float).reshape(6)
    pos = np.array([box[0], box[1], box[2] + box[5] / 2 + clearance])
    return pos, _top_down_quat(float(yaw)).copy()


def tcp_yaw(quat) -> float:
    """Angle of the TCP's closing axis (+x) about the base z axis [rad]."""
    m = p.getMatrixFromQuaternion([float(v) for v in quat])     # row-major 3x3
    return float(np.arctan2(m[3], m[0]))


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, float)))


def hover_yaws(box, current_yaw: float, square_tolerance: float = 0.01, box_yaw: float = 0.0,
               sides=None) -> list[float]:
    """Candidate closing-axis yaws of a top-down grasp of an axis-aligned box whose footprint's sides are
    at ``box_yaw`` [rad], ``sides`` long (along it and across; None or NaN: the box's x and y extents, its
    axis-aligned bounds, near equal for a turned rectangle): across its narrower side (both directions), or
    all four sides when the footprint is square within ``square_tolerance``, each turned by ``box_yaw``;
    nearest to ``current_yaw`` first (the least TCP rotation; ``goal_ik`` then takes the solution reached
    soonest)."""
    known = sides is not None and np.all(np.isfinite(sides))
    ex, ey = (float(sides[0]), float(sides[1])) if known else (float(box[3]), float(box[4]))
    if abs(ex - ey) <= square_tolerance:
        yaws = [0.0, np.pi / 2, np.pi, -np.pi / 2]
    elif ex < ey:
        yaws = [0.0, np.pi]
    else:
        yaws = [np.pi / 2, -np.pi / 2]
    return sorted((float(_wrap(y + box_yaw)) for y in yaws), key=lambda y: abs(float(_wrap(y - current_yaw))))


# ----------------------------------------------------------------------------- collision checking
COLLISION_VERTICES = 64   # per link hull of the planning model
HULL_INSIDE_M = 0.002     # [m] the planning model's hulls lie at most this inside the full ones (1.4 mm: link4)


@lru_cache(maxsize=None)
def collision_urdf(max_vertices: int = COLLISION_VERTICES) -> Path:
    """The corrected URDF (:func:`robot_model.corrected_urdf`) with each link's collision geometry (the
    finger pieces too) replaced by one convex hull of at most ``max_vertices`` vertices (quadric decimation
    of the hull, then its hull): PyBullet checks about twice as fast as with the 130-720 vertex hulls.
    The reduced hull lies inside the full one, by at most 1.4 mm (link4) at 64 vertices; the box and table
    margins cover that (HULL_INSIDE_M). Generated once beside the corrected URDF (keyed by its folder, so by its source
    and generator version); safe when several processes call it at once."""
    src = robot_model.corrected_urdf()
    final = src.parent.with_name(f"{src.parent.name}_planning{max_vertices}")
    name = "yam_planning.urdf"

    def fill(tmp: Path) -> None:
        import open3d as o3d

        for mesh in src.parent.glob("*_collision.obj"):
            points = o3d.io.read_triangle_mesh(str(mesh)).vertices
            hull, _ = o3d.geometry.PointCloud(points).compute_convex_hull()
            triangles = 2 * max_vertices
            while len(hull.vertices) > max_vertices and triangles >= 8:
                reduced, _ = hull.simplify_quadric_decimation(triangles).compute_convex_hull()
                if len(reduced.vertices) <= max_vertices:
                    hull = reduced
                triangles -= 4
            o3d.io.write_triangle_mesh(str(tmp / mesh.name), hull, write_vertex_colors=False,
                                       write_triangle_uvs=False)
        text = re.sub(rf'filename="{re.escape(str(src.parent))}/(\w+_collision\.obj)"',
                      lambda m: f'filename="{final.resolve()}/{m.group(1)}"', src.read_text())
        (tmp / name).write_text(text)

    return robot_model.generate_once(final, name, fill)


@dataclass
class Attached:
    """An object held in the gripper: a cuboid of ``extents`` at ``tcp_T_object`` (4x4) in the TCP frame."""
    extents: np.ndarray
    tcp_T_object: np.ndarray
    source: str                       # "box 3" (a detected box), "grasped" (the request's: the box the last transit
                                      # went to) or "opening" (a cube as wide as the opening)


class CollisionWorld(robot_model.PyBulletClient):
    """The planning scene on a private PyBullet DIRECT client (not thread safe): the arm with
    self-collision, the table, static cuboids and an attached object. A state is in collision when
    ``performCollisionDetection`` finds a contact with negative distance between a pair the collision
    filters allow (``getContactPoints``; ``getClosestPoints`` would ignore the filters)."""

    TABLE_HALF = (1.5, 1.5, 0.5)      # [m] the table as a big slab under its top face
    QUANTUM = 0.0025                  # [m] cuboid half extents are rounded up to this
    POOL_SIZE = 64                    # cuboid bodies kept for reuse

    def __init__(self, urdf=None):
        c = self._client = p.connect(p.DIRECT)
        self._robot = p.loadURDF(str(urdf or collision_urdf()), useFixedBase=True,
                                 flags=p.URDF_USE_SELF_COLLISION, physicsClientId=c)
        n = p.getNumJoints(self._robot, physicsClientId=c)
        info = [p.getJointInfo(self._robot, j, physicsClientId=c) for j in range(n)]
        names = [i[1].decode() for i in info]
        self.link_names = {-1: "base", **{j: info[j][12].decode() for j in range(n)}}
        self._arm = [names.index(x) for x in robot_model.ARM_JOINTS]
        self._fingers = [names.index(x) for x in robot_model.FINGER_JOINTS]
        links = {v: k for k, v in self.link_names.items()}
        self._tcp = links[robot_model.TCP_LINK]
        self._holding_links = [links[robot_model.GRIPPER_LINK]] + self._fingers
        self._table = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=self.TABLE_HALF,
                                                                  physicsClientId=c), physicsClientId=c)
        self._boxes: list[int] = []
        self._pool: dict[tuple, list[int]] = {}
        self.box_names: dict[int, str] = {}
        self._attached: int | None = None
        self._attached_pose = ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])    # in the TCP frame
        self._allow_default_pairs()
        self._link_reach, self._tcp_reach = self._reaches()
        self.reach = self._link_reach.copy()

    def _reaches(self, samples: int = 200) -> tuple[np.ndarray, np.ndarray]:
        """Per arm joint, how far [m] the collision vertices of the links it moves, and the TCP, get from
        its axis: the largest over random configurations, plus 10 %. A point of the arm then moves at most
        ``sum(reach * |dq|)`` on a joint-space line (:meth:`sweep`)."""
        c, rng = self._client, np.random.default_rng(0)
        lim = robot_model.joint_limits()
        n = p.getNumJoints(self._robot, physicsClientId=c)
        axes = [np.array(p.getJointInfo(self._robot, j, physicsClientId=c)[13]) for j in self._arm]
        parent = {j: p.getJointInfo(self._robot, j, physicsClientId=c)[16] for j in range(n)}
        links = [k for k in range(n) if p.getMeshData(self._robot, k, physicsClientId=c)[0] > 0]
        local = {k: np.array(p.getMeshData(self._robot, k, physicsClientId=c)[1]) for k in links}

        def moved_by(j: int, k: int) -> bool:
            while k >= 0 and k != j:
                k = parent[k]
            return k == j

        link_reach, tcp_reach = np.zeros(N_ARM), np.zeros(N_ARM)
        for _ in range(samples):
            self._set(rng.uniform(lim.lower[:N_ARM], lim.upper[:N_ARM]))
            states = {k: p.getLinkState(self._robot, k, computeForwardKinematics=True, physicsClientId=c)
                      for k in range(n)}
            points = {k: local[k] @ np.reshape(p.getMatrixFromQuaternion(states[k][1]), (3, 3)).T + states[k][0]
                      for k in links}      # mesh vertices are in the link's inertial frame
            tcp = np.array(states[self._tcp][4])
            for i, j in enumerate(self._arm):
                origin = np.array(states[j][4])
                axis = np.reshape(p.getMatrixFromQuaternion(states[j][5]), (3, 3)) @ axes[i]
                for pts, reach in ((np.concatenate([points[k] for k in links if moved_by(j, k)]), link_reach),
                                   (tcp[None, :], tcp_reach)):
                    v = pts - origin      # distance to the axis: |v|^2 - (v . axis)^2
                    d2 = np.einsum("ij,ij->i", v, v) - (v @ axis) ** 2
                    reach[i] = max(reach[i], float(np.sqrt(max(d2.max(), 0.0))))
        return 1.1 * link_reach, 1.1 * tcp_reach

    def sweep(self, q0, q1) -> float:
        """Upper bound [m] on the path length of any point of the arm (and the held object) on the
        joint-space line q0 -> q1: sum over joints of reach * |dq|."""
        return float(np.dot(self.reach, np.abs(np.asarray(q1, float)[:N_ARM] - np.asarray(q0, float)[:N_ARM])))

    def _allow_default_pairs(self) -> None:
        """Disable the self-collision pairs in contact at the zero pose, gripper open and closed (as
        MoveIt's setup assistant disables "default" collisions)."""
        for opening in (0.0, robot_model.GRIPPER_MAX_OPENING):
            self.set_gripper(opening)
            for a, b in self._pairs(np.zeros(N_ARM)):
                if a[0] == b[0] == self._robot:
                    p.setCollisionFilterPair(self._robot, self._robot, a[1], b[1], 0, physicsClientId=self._client)

    # ---- scene ----
    def set_scene(self, boxes, table_top: float, opening: float, attached: Attached | None = None,
                  names: list[str] | None = None) -> None:
        """Obstacles: cuboids ``boxes`` [K, 6] (centroid, extents; already inflated), the table top at
        ``table_top``; the gripper at ``opening``; an attached object or None."""
        c = self._client
        for body in self._boxes + ([self._attached] if self._attached is not None else []):
            self._park(body)
        self._boxes, self.box_names, self._attached = [], {}, None
        p.resetBasePositionAndOrientation(self._table, [0.0, 0.0, table_top - self.TABLE_HALF[2]], [0, 0, 0, 1],
                                          physicsClientId=c)
        used: set[int] = set()
        for k, box in enumerate(np.asarray(boxes, float).reshape(-1, 6)):
            body = self._cuboid(box[3:], False, used)
            p.resetBasePositionAndOrientation(body, box[:3].tolist(), [0, 0, 0, 1], physicsClientId=c)
            self._boxes.append(body)
            self.box_names[body] = names[k] if names else f"box {k}"
        if attached is not None:
            # dynamic (mass > 0) so that it collides with the static table and boxes; never stepped
            self._attached = self._cuboid(attached.extents, True, used)
            t = np.asarray(attached.tcp_T_object, float)
            self._attached_pose = (t[:3, 3].tolist(), Rotation.from_matrix(t[:3, :3]).as_quat().tolist())
            for link in self._holding_links:
                p.setCollisionFilterPair(self._attached, self._robot, -1, link, 0, physicsClientId=c)
        extra = 0.0 if attached is None else (float(np.linalg.norm(self._attached_pose[0]))
                                              + float(np.linalg.norm(attached.extents)) / 2)
        self.reach = np.maximum(self._link_reach, self._tcp_reach + extra)
        self.set_gripper(opening)

    def _cuboid(self, extents, dynamic: bool, used: set[int]) -> int:
        """A parked cuboid body of (at least) ``extents``, rounded up to :data:`QUANTUM` so that bodies are
        reused across scenes (creating one takes about 0.5 ms)."""
        half = np.ceil(np.asarray(extents, float) / 2 / self.QUANTUM) * self.QUANTUM
        key = (*np.round(half / self.QUANTUM).astype(int).tolist(), dynamic)
        for body in self._pool.setdefault(key, []):
            if body not in used:
                used.add(body)
                return body
        if sum(len(v) for v in self._pool.values()) >= self.POOL_SIZE:
            for bodies in self._pool.values():
                for body in [b for b in bodies if b not in used]:
                    # PyBullet keeps a body's collision filter pairs after removeBody and gives its id to the
                    # next body created: a box must not inherit a held object's pairs with the fingers.
                    for link in self._holding_links:
                        p.setCollisionFilterPair(body, self._robot, -1, link, 1, physicsClientId=self._client)
                    p.removeBody(body, physicsClientId=self._client)
                    bodies.remove(body)
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=self._client)
        body = p.createMultiBody(1.0 if dynamic else 0.0, shape, physicsClientId=self._client)
        self._park(body)
        self._pool[key].append(body)
        used.add(body)
        return body

    def _park(self, body: int) -> None:
        """Out of the way, and apart from the other parked bodies (overlapping ones would be checked)."""
        p.resetBasePositionAndOrientation(body, [10.0 * (body + 1), 0.0, -100.0], [0, 0, 0, 1],
                                          physicsClientId=self._client)

    def set_gripper(self, opening: float) -> None:
        p.resetJointStatesMultiDof(self._robot, self._fingers,
                                   [[q] for q in robot_model.finger_positions(opening)], physicsClientId=self._client)

    def body_name(self, body: int, link: int) -> str:
        if body == self._robot:
            return self.link_names.get(link, f"link {link}")
        if body == self._table:
            return "table"
        if body == self._attached:
            return "held object"
        return self.box_names.get(body, f"body {body}")

    # ---- checks ----
    def _set(self, q) -> None:
        c = self._client
        p.resetJointStatesMultiDof(self._robot, self._arm, [[x] for x in np.asarray(q, float)[:N_ARM].tolist()],
                                   physicsClientId=c)
        if self._attached is not None:
            s = p.getLinkState(self._robot, self._tcp, computeForwardKinematics=True, physicsClientId=c)
            pos, quat = p.multiplyTransforms(s[4], s[5], *self._attached_pose, physicsClientId=c)
            p.resetBasePositionAndOrientation(self._attached, pos, quat, physicsClientId=c)

    def _pairs(self, q) -> set[tuple[tuple[int, int], tuple[int, int]]]:
        """Colliding ((body, link), (body, link)) pairs at ``q``."""
        self._set(q)
        c = self._client
        p.performCollisionDetection(physicsClientId=c)
        points = list(p.getContactPoints(bodyA=self._robot, physicsClientId=c))
        if self._attached is not None:
            points += p.getContactPoints(bodyA=self._attached, physicsClientId=c)
        return {((cp[1], cp[3]), (cp[2], cp[4])) for cp in points if cp[8] < 0.0}

    def valid(self, q, allowed: frozenset = frozenset()) -> bool:
        """No collision at arm joints ``q`` [6], except contacts with the obstacle bodies in ``allowed``."""
        self._set(q)
        c = self._client
        p.performCollisionDetection(physicsClientId=c)
        for body in (self._robot, self._attached):
            if body is None:
                continue
            for cp in p.getContactPoints(bodyA=body, physicsClientId=c):
                if cp[8] < 0.0 and cp[2] not in allowed:
                    return False
        return True

    def contacts(self, q) -> list[tuple[str, str, int]]:
        """The colliding pairs at ``q`` as (name, name, obstacle body or -1 for self-collision)."""
        out = []
        for a, b in sorted(self._pairs(q)):
            obstacle = b[0] if b[0] not in (self._robot, self._attached) else (
                a[0] if a[0] not in (self._robot, self._attached) else -1)
            out.append((self.body_name(*a), self.body_name(*b), obstacle))
        return out

    def describe(self, q) -> str:
        pairs = sorted({f"{a} vs {b}" for a, b, _ in self.contacts(q)})
        return ", ".join(pairs) if pairs else "no contact"

    def steps(self, q0, q1, resolution: float) -> int:
        """Checks on the line q0 -> q1 so that no point of the arm moves more than ``resolution`` [m]
        between consecutive ones."""
        return max(1, int(np.ceil(self.sweep(q0, q1) / resolution)))

    def segment_valid(self, q0, q1, resolution: float, allowed: frozenset = frozenset(),
                      midpoints: bool = False) -> bool:
        """States on the joint-space line q0 -> q1 (q1 included, q0 not), :meth:`steps` of them
        (``resolution`` [m] of motion apart), with ``midpoints`` also the midpoints between them (the states
        :func:`validate` checks), collision-free but for ``allowed``."""
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        n = self.steps(q0, q1, resolution) * (2 if midpoints else 1)
        for u in np.arange(1, n + 1) / n:
            if not self.valid(q0 + u * (q1 - q0), allowed):
                return False
        return True


# ----------------------------------------------------------------------------- time parameterisation
@dataclass
class TimedTrajectory:
    """Samples of a time-parameterised joint trajectory of the 6 arm joints; row 0 is the start (t = 0)."""
    times: np.ndarray                 # [S] [s]
    positions: np.ndarray             # [S, 6] [rad]
    velocities: np.ndarray            # [S, 6] [rad/s]
    accelerations: np.ndarray         # [S, 6] [rad/s^2]
    waypoint_times: np.ndarray        # [W] when each waypoint is reached (at rest), W = segments + 1
    segments: list = field(default_factory=list, repr=False)   # ruckig.Trajectory per segment

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) [6] each at time ``t`` (clamped to [0, duration])."""
        t = min(max(float(t), 0.0), self.duration)
        k = min(max(int(np.searchsorted(self.waypoint_times, t, side="right")) - 1, 0), len(self.segments) - 1)
        pos, vel, acc = self.segments[k].at_time(t - self.waypoint_times[k])
        return np.array(pos), np.array(vel), np.array(acc)


def time_parameterize_path(path: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
                           jerk: np.ndarray, sample_period: float) -> TimedTrajectory:
    """Ruckig through the waypoints ``path`` [W, 6], at rest at each, phase-synchronised (straight lines),
    sampled every ``sample_period`` s plus at each waypoint. Raises PlanningError if Ruckig fails."""
    import ruckig

    path = np.asarray(path, float)
    otg = ruckig.Ruckig(N_ARM)
    segments, starts = [], [0.0]
    for q0, q1 in zip(path[:-1], path[1:]):
        inp = ruckig.InputParameter(N_ARM)
        inp.current_position, inp.target_position = q0.tolist(), q1.tolist()
        inp.current_velocity = inp.current_acceleration = [0.0] * N_ARM
        inp.target_velocity = inp.target_acceleration = [0.0] * N_ARM
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = velocity.tolist(), acceleration.tolist(), jerk.tolist()
        inp.synchronization = ruckig.Synchronization.Phase
        traj = ruckig.Trajectory(N_ARM)
        result = otg.calculate(inp, traj)
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise PlanningError(Result.PLANNING_FAILURE, f"Ruckig failed on segment {len(segments)}: {result}")
        segments.append(traj)
        starts.append(starts[-1] + traj.duration)
    starts = np.array(starts)
    grid = np.arange(0.0, starts[-1], sample_period)
    times = np.unique(np.concatenate([grid, starts]))
    times = times[np.concatenate([[True], np.diff(times) > 1e-6])]
    seg = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(segments) - 1)
    samples = np.array([segments[k].at_time(min(t - starts[k], segments[k].duration)) for k, t in zip(seg, times)])
    positions, velocities, accelerations = (samples[:, i].copy() for i in range(3))
    positions[0], positions[-1] = path[0], path[-1]
    return TimedTrajectory(times, positions, velocities, accelerations, starts, segments)


# ----------------------------------------------------------------------------- the pipeline
@dataclass
class PlanRequest:
    q_start: np.ndarray               # [7] joint1..joint6 [rad], gripper opening [m]
    boxes: np.ndarray                 # [M, 6] detected boxes: centroid xyz, extents xyz [m], base frame
    target: int | None                # index into ``boxes`` (the scorer's choice); None: no target
    yaws: np.ndarray | None = None    # [M] each box's footprint yaw [rad] (detection.Box.yaw; None: 0): the hover
                                      # lines up with the faces of the box it is above (the target, or its stack's top)
    sides: np.ndarray | None = None   # [M, 2] each footprint's sides along its yaw and across [m] (detection.Box.sides;
                                      # None or a NaN row: the extents' x, y): which side the grasp closes across
    setpoint: float | None = None     # the gripper's commanded opening [m] (None: unknown): fingers stopped
                                      # further above it than held_squeeze_m hold an object, however wide
    grasped: np.ndarray | None = None  # [6] the box the last transit went to (None: none): the object the VLA
                                      # grasped there, whole, where the detector now sees only its part below the
                                      # fingers (module doc, "Held object")


@dataclass
class PlanningContext:
    """What the stages read and fill, in order."""
    request: PlanRequest
    config: PlannerConfig
    planner: "Planner"
    q_start: np.ndarray | None = None         # [6] (clipped into the bounds)
    start_pose: tuple | None = None           # its TCP (position [3], quaternion xyzw [4]), base frame
    opening: float = 0.0
    closed: bool = False                      # the gripper closed on an object (module doc, "Held object")
    boxes: np.ndarray | None = None           # [M, 6] as requested
    yaws: np.ndarray | None = None            # [M] their footprint yaws [rad]
    sides: np.ndarray | None = None           # [M, 2] their footprint sides [m] (NaN: unknown)
    grasped: np.ndarray | None = None         # [6] the box the last transit went to (None: none)
    target: int = 0                           # the box the hover is above: the requested one, or the top of its stack
    attached: Attached | None = None
    held: list[int] = field(default_factory=list)      # index of the held box, if any (not an obstacle)
    q_retreat: np.ndarray | None = None       # [6] end of the retreat out of a start in contact
    retreat_length: float = 0.0               # [m] its length along the approach axis
    retreat_allowed: frozenset = frozenset()  # obstacle bodies the retreat may touch
    hover_poses: list = field(default_factory=list)    # [(position, quaternion, yaw)]
    hover: tuple | None = None                # the one the goal reaches
    q_goal: np.ndarray | None = None          # [6]
    planner_used: str = ""                    # "direct" or "rrtconnect"
    path: np.ndarray | None = None            # [W, 6] waypoints, the start first
    trajectory: TimedTrajectory | None = None
    notes: list[str] = field(default_factory=list)


def check_request(ctx: PlanningContext) -> None:
    """Start state finite and within the bounds (clipped within ``bounds_tolerance``); boxes [M, 6]
    finite; the grasped box usable, if any; a target index in range (the caller drops NaN boxes first: :func:`finite_boxes`)."""
    req, cfg, lim = ctx.request, ctx.config, ctx.planner.limits
    q = np.asarray(req.q_start, dtype=float).reshape(-1)
    if q.size != N_ARM + 1 or not np.all(np.isfinite(q)):
        raise PlanningError(Result.INVALID_START, f"start state must be {N_ARM + 1} finite values, got {q.tolist()}")
    lo, hi = lim.lower[:N_ARM], lim.upper[:N_ARM]
    out = np.maximum(lo - q[:N_ARM], q[:N_ARM] - hi)
    if np.any(out > cfg.bounds_tolerance):
        j = int(np.argmax(out))
        raise PlanningError(Result.INVALID_START, f"start {robot_model.ARM_JOINTS[j]}={q[j]:.4f} outside its"
                            f" limits [{lo[j]:.4f}, {hi[j]:.4f}] by more than {cfg.bounds_tolerance}")
    ctx.q_start = np.clip(q[:N_ARM], lo, hi)
    ctx.start_pose = ctx.planner.kin.fk(ctx.q_start)
    ctx.opening = float(q[N_ARM])
    if req.setpoint is not None and not np.isfinite(req.setpoint):
        raise PlanningError(Result.INVALID_START, f"gripper set-point {req.setpoint}: not finite")
    squeezed = req.setpoint is not None and cfg.held_squeeze_m > 0 and ctx.opening - req.setpoint > cfg.held_squeeze_m
    ctx.closed = cfg.empty_grip_opening < ctx.opening and (ctx.opening < cfg.held_max_opening or squeezed)
    boxes = np.asarray(req.boxes, dtype=float).reshape(-1, 6)
    if not np.all(usable_boxes(boxes)):
        raise PlanningError(Result.NO_TARGET, f"boxes must be finite with extents in (0, {MAX_BOX_EXTENT}] m and"
                            f" centroids within {MAX_BOX_DISTANCE} m (drop the others first: finite_boxes)")
    ctx.boxes = boxes
    yaws = np.zeros(len(boxes)) if req.yaws is None else np.asarray(req.yaws, dtype=float).reshape(-1)
    if len(yaws) != len(boxes) or not np.all(np.isfinite(yaws)):
        raise PlanningError(Result.NO_TARGET, f"yaws must be {len(boxes)} finite values, one per box, got {yaws.tolist()}")
    ctx.yaws = yaws
    sides = np.full((len(boxes), 2), np.nan) if req.sides is None else np.asarray(req.sides, dtype=float)
    if sides.shape != (len(boxes), 2) or np.any(sides <= 0):
        raise PlanningError(Result.NO_TARGET, f"sides must be [{len(boxes)}, 2] values > 0 (NaN: unknown), got"
                            f" {sides.tolist()}")
    ctx.sides = sides
    if req.grasped is not None:
        grasped = np.asarray(req.grasped, dtype=float).reshape(-1)
        if grasped.shape != (6,) or not np.all(usable_boxes(grasped)):
            raise PlanningError(Result.INVALID_START, f"grasped must be None or one box [6], finite, extents in"
                                f" (0, {MAX_BOX_EXTENT}] m, its centroid within {MAX_BOX_DISTANCE} m; got {grasped.tolist()}")
        ctx.grasped = grasped
    if req.target is None or len(boxes) == 0:
        raise PlanningError(Result.NO_TARGET, "no target box" if len(boxes) else "no boxes detected")
    if not 0 <= int(req.target) < len(boxes):
        raise PlanningError(Result.NO_TARGET, f"target index {req.target} not among the {len(boxes)} boxes")


def load_scene(ctx: PlanningContext) -> None:
    """The collision scene: table, inflated boxes (the target not above its top), the held object."""
    cfg, world = ctx.config, ctx.planner.world
    tcp, quat = ctx.start_pose
    if ctx.closed:
        t_base_tcp = np.eye(4)
        t_base_tcp[:3, :3], t_base_tcp[:3, 3] = Rotation.from_quat(quat).as_matrix(), tcp
        fingertips_z = float((tcp + robot_model.FINGERTIP_LENGTH * t_base_tcp[:3, 2])[2])

        def holds(b, tolerance: float) -> bool:
            """Containing the TCP (grown by ``tolerance``), narrow enough to be between the fingers, and reaching
            up between them: a box whose top is below the fingertips (the block under the one held, that one cut
            out by the detector) is not held."""
            return bool(np.all(np.abs(tcp - b[:3]) <= b[3:] / 2 + tolerance)
                        and min(b[3], b[4]) <= robot_model.GRIPPER_MAX_OPENING
                        and b[2] + b[5] / 2 > fingertips_z + HELD_MIN_REACH)

        def attach(b, source: str) -> None:
            t_base_obj = np.eye(4)
            t_base_obj[:3, 3] = b[:3]
            ctx.attached = Attached(np.asarray(b[3:], dtype=float).copy(), np.linalg.inv(t_base_tcp) @ t_base_obj,
                                    source)

        inside = [k for k, b in enumerate(ctx.boxes) if holds(b, cfg.held_tolerance)]
        grasped = ctx.grasped
        if inside:
            # until 2026-12-22 any box, the largest, and all of them left the obstacles: a block grasped at the
            # tray's rim attached the tray (bench planner --starts toggles, stack seed 2008: no hover free of
            # it), with the block cut out by the detector too
            k = min(inside, key=lambda i: float(np.linalg.norm(ctx.boxes[i, :3] - tcp)))
            ctx.held = [k]
            attach(ctx.boxes[k], f"box {k}")
        elif grasped is not None and holds(grasped, 0.0):
            # the TCP inside it, with no tolerance: a block grasped beside it (touching it) is not it; the boxes
            # inside it (grown by held_tolerance on its sides, HELD_MIN_REACH below and above): not a plate under it
            slack = np.array([cfg.held_tolerance, cfg.held_tolerance, HELD_MIN_REACH])
            ctx.held = [k for k, b in enumerate(ctx.boxes)
                        if np.all(np.abs(b[:3] - grasped[:3]) <= (grasped[3:] - b[3:]) / 2 + slack)]
            attach(grasped, "grasped")
            ctx.notes.append("held: the box the last transit went to" + (
                f" (boxes {ctx.held}: its part below the fingers)" if ctx.held else " (not seen)"))
        else:
            ctx.attached = Attached(np.full(3, ctx.opening), np.eye(4), "opening")
        if int(ctx.request.target) in ctx.held:
            raise PlanningError(Result.NO_TARGET, f"the target box {ctx.request.target} is the one held in the gripper")
    # A box with another resting on it: the hover is above the stack's top (seen: a tower seen as two boxes, the
    # scorer picked its base, and every hover over the base put the fingers in the block on it: IK_FAILURE).
    target = ctx.target = stack_top(ctx.boxes, int(ctx.request.target), ctx.held)
    if target != int(ctx.request.target):
        ctx.notes.append(f"box {ctx.request.target} has box {target} on it: the hover above the stack's top")
    grown = ctx.boxes.copy()
    grown[:, 3:] += 2 * cfg.box_margin
    top = ctx.boxes[target, 2] + ctx.boxes[target, 5] / 2      # the target: no margin above its top face
    bottom = grown[target, 2] - grown[target, 5] / 2
    grown[target, 2], grown[target, 5] = (top + bottom) / 2, top - bottom
    keep = [k for k in range(len(grown)) if k not in ctx.held]
    world.set_scene(grown[keep], cfg.table_height + cfg.table_margin, ctx.opening, ctx.attached,
                    names=[f"box {k}" for k in keep])


def _retreat_pose(ctx: PlanningContext, d: float, seed: np.ndarray) -> np.ndarray | None:
    """IK of the start's TCP moved ``d`` [m] back along its approach axis (up, for a top-down gripper)."""
    pos, quat = ctx.start_pose
    approach = Rotation.from_quat(quat).as_matrix()[:, 2]
    return ctx.planner.kin.ik(pos - d * approach, quat, seeds=[seed], n_seeds=1, pos_tol=IK_POS_TOL, rot_tol=IK_ROT_TOL)


def _post_place_retreat(ctx: PlanningContext) -> float:
    """How far [m] an open gripper's TCP is below ``release_clearance`` above the surface under it (the
    highest top of the detected boxes whose footprint holds it and whose bottom is below it, else the
    table), and at least ``release_rise`` where it is below at all; 0 with the gripper closed (on an object,
    or on nothing)."""
    cfg = ctx.config
    if ctx.closed or ctx.opening < cfg.held_max_opening:
        return 0.0
    tcp, _ = ctx.start_pose
    tops = [b[2] + b[5] / 2 for b in ctx.boxes
            if np.all(np.abs(tcp[:2] - b[:2]) <= b[3:5] / 2) and b[2] - b[5] / 2 < tcp[2]]
    surface = max(tops, default=cfg.table_height)
    below = surface + cfg.release_clearance - float(tcp[2])
    return max(below, cfg.release_rise) if below > 0.0 else 0.0


def check_start(ctx: PlanningContext) -> None:
    """The start collision-free, or a retreat along the approach axis out of the obstacles it touches; with
    the gripper open and low, a retreat that also reaches ``release_clearance`` (:func:`_post_place_retreat`)."""
    cfg, world = ctx.config, ctx.planner.world
    contacts = world.contacts(ctx.q_start)
    least = min(_post_place_retreat(ctx), cfg.retreat_distance)
    if not contacts and least == 0.0:
        return
    if any(obstacle < 0 for _, _, obstacle in contacts):
        raise PlanningError(Result.INVALID_START, f"start state in self-collision: {world.describe(ctx.q_start)}")
    allowed = frozenset(obstacle for _, _, obstacle in contacts)
    why = [f"out of {world.describe(ctx.q_start)}"] if contacts else []
    if least > 0.0:
        why.append(f"the open fingers below release_clearance: up {least:.3f} m")
    q = ctx.q_start
    for d in np.arange(0.01, cfg.retreat_distance + 1e-9, 0.01):
        q = _retreat_pose(ctx, d, q)
        if q is None or not world.valid(q, allowed):
            break
        if d >= least - 1e-9 and world.valid(q):
            if world.segment_valid(ctx.q_start, q, cfg.check_resolution, allowed, midpoints=True):
                ctx.q_retreat, ctx.retreat_allowed, ctx.retreat_length = q, allowed, float(d)
                ctx.notes.append(f"retreat {d:.2f} m ({'; '.join(why)})")
                return
            break
    if not contacts:                    # the start is free: plan from it, as before a post-place retreat
        ctx.notes.append(f"no straight retreat of {least:.2f} m ({why[0]}): planned from the start")
        return
    raise PlanningError(Result.INVALID_START, f"start state in collision ({world.describe(ctx.q_start)}) and no"
                        f" straight retreat out of it within {cfg.retreat_distance} m")


def held_drop(attached: Attached | None, quat) -> float:
    """How far [m] the held object reaches below the TCP at orientation ``quat`` (0 with none)."""
    if attached is None:
        return 0.0
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]) * attached.extents
    in_tcp = corners @ attached.tcp_T_object[:3, :3].T + attached.tcp_T_object[:3, 3]
    return max(0.0, -float((in_tcp @ Rotation.from_quat(quat).as_matrix().T)[:, 2].min()))


def target_pose(ctx: PlanningContext) -> None:
    """Hover poses above the target box, one per candidate yaw (nearest the current wrist yaw first): the TCP
    ``clearance`` above its top face, or higher where the held object would reach within ``box_margin`` +
    HELD_HOVER_GAP of it (a tall object; at ``clearance`` every goal collided with the target)."""
    box, cfg = ctx.boxes[ctx.target], ctx.config
    _, quat = ctx.start_pose
    # the drop below a top-down TCP is the same at every yaw (a turn about the vertical)
    clearance = max(cfg.clearance, held_drop(ctx.attached, _top_down_quat(0.0)) + cfg.box_margin + HELD_HOVER_GAP)
    for yaw in hover_yaws(box, tcp_yaw(quat), cfg.square_tolerance, float(ctx.yaws[ctx.target]),
                          ctx.sides[ctx.target]):
        pos, q = hover_pose(box, clearance, yaw)
        ctx.hover_poses.append((pos, q, yaw))


def goal_ik(ctx: PlanningContext) -> None:
    """Each candidate yaw's IK solution from its posture seed; where none of those is collision-free, each
    yaw's first from the start state (or the retreat's end) and then random seeds. Of the collision-free
    solutions the goal is the one the arm reaches soonest at the planner's velocity limits: the yaw nearest
    the TCP's alone is not enough, with the wrist's +-120 deg its solution can lie a wrist turn away (the
    first free solution of the nearest yaw, as until 6dd1934, turned joint6 up to 207 deg on 100 bench
    scenes from random starts, 156 deg now; trajectories 1.74 -> 1.62 s mean)."""
    planner, cfg = ctx.planner, ctx.config
    from_q = ctx.q_retreat if ctx.q_retreat is not None else ctx.q_start
    blocked, found = [], []

    def solve(pos, quat, yaw, seeds) -> None:
        for seed in seeds:
            q = planner.kin.ik(pos, quat, seeds=[seed], n_seeds=1, pos_tol=IK_POS_TOL, rot_tol=IK_ROT_TOL)
            if q is None:
                continue
            if planner.world.valid(q):
                found.append((planner.kin.seconds_between(from_q, q, planner.vmax), q, (pos, quat, yaw)))
                return
            blocked.append(planner.world.describe(q))

    for pos, quat, yaw in ctx.hover_poses:
        solve(pos, quat, yaw, [planner.posture_seed(pos, yaw)])
    if not found:
        for pos, quat, yaw in ctx.hover_poses:
            seeds = [from_q] + [planner.rng.uniform(planner.kin.lower, planner.kin.upper) for _ in range(cfg.ik_seeds - 2)]
            solve(pos, quat, yaw, seeds[: cfg.ik_seeds - 1])
    if found:
        _, ctx.q_goal, ctx.hover = min(found, key=lambda f: f[0])
        return
    pos = ctx.hover_poses[0][0] if ctx.hover_poses else None
    if blocked:
        raise PlanningError(Result.IK_FAILURE, f"hover pose {np.round(pos, 3).tolist()} blocked: every IK solution"
                            f" collides ({'; '.join(sorted(set(blocked)))})")
    raise PlanningError(Result.IK_FAILURE, f"hover pose {np.round(pos, 3).tolist()} unreachable: no IK solution"
                        f" within the joint limits for {len(ctx.hover_poses)} yaws x {cfg.ik_seeds} seeds")


def plan(ctx: PlanningContext) -> None:
    """The straight joint-space line if it is free, else OMPL RRTConnect from the start (or the retreat's
    end) to the goal. A retreat whose end has no free line to the goal is first lengthened
    (:func:`_lengthen_retreat`). A straight line is checked at the planner's states and the midpoints between
    them, the states ``validate`` checks: one that grazes an obstacle between the planner's checks fails here,
    not in validation. (Until 2026-12-22 it was checked at half ``check_resolution``, whose states are those
    midpoints only when the line's length in checks rounds up alike: `bench planner --starts toggles` found
    3 carries to the tower of 200 requests failing validation so.)"""
    planner, cfg = ctx.planner, ctx.config

    def free_to_goal(q):
        return planner.world.segment_valid(q, ctx.q_goal, cfg.check_resolution, midpoints=True)

    q0 = ctx.q_retreat if ctx.q_retreat is not None else ctx.q_start
    free = free_to_goal(q0)
    if not free and ctx.q_retreat is not None:
        free = _lengthen_retreat(ctx, free_to_goal)
        q0 = ctx.q_retreat
    prefix = [ctx.q_start] if ctx.q_retreat is not None else []
    if free:
        ctx.planner_used, ctx.path = "direct", np.array(prefix + [q0, ctx.q_goal])
        return
    states = planner.rrtconnect(q0, ctx.q_goal, cfg.planning_time)
    if states is None:
        raise PlanningError(Result.PLANNING_FAILURE, f"RRTConnect found no path within {cfg.planning_time * 1e3:.0f} ms"
                            f" ({planner.last_status})")
    ctx.planner_used, ctx.path = "rrtconnect", np.array(prefix + states)


def _lengthen_retreat(ctx: PlanningContext, free_to_goal: Callable[[np.ndarray], bool]) -> bool:
    """The retreat out of a start in contact, lengthened in ``RETREAT_STEP`` steps up to ``retreat_distance``
    until the straight line from its end to the goal is free, as a pick's post-grasp retreat: the shortest
    such retreat replaces the first. After a grasp the first retreat leaves the held object just above the
    table's margin, and the line from there to the hover mostly dips into it. True when lengthened; unchanged
    (False) when no retreat within ``retreat_distance`` has a free line."""
    world, cfg = ctx.planner.world, ctx.config
    q = ctx.q_retreat
    for d in np.arange(ctx.retreat_length + RETREAT_STEP, cfg.retreat_distance + 1e-9, RETREAT_STEP):
        q = _retreat_pose(ctx, d, q)
        if q is None or not world.valid(q):
            return False
        if free_to_goal(q) and world.segment_valid(ctx.q_start, q, cfg.check_resolution, ctx.retreat_allowed,
                                                   midpoints=True):
            ctx.q_retreat, ctx.retreat_length = q, float(d)
            ctx.notes.append(f"retreat lengthened to {d:.2f} m for a free line to the goal")
            return True
    return False


def simplify(ctx: PlanningContext) -> None:
    """OMPL reduceVertices + collapseCloseVertices on the planned part (the retreat is kept as it is)."""
    if len(ctx.path) <= 2 or ctx.planner_used == "direct":
        return
    head = 1 if ctx.q_retreat is not None else 0
    ctx.path = np.array(list(ctx.path[:head]) + ctx.planner.shortcut(ctx.path[head:]))


def time_parameterize(ctx: PlanningContext) -> None:
    planner, cfg = ctx.planner, ctx.config
    ctx.trajectory = time_parameterize_path(ctx.path, planner.vmax, planner.amax, planner.jmax, cfg.sample_period)


def validate(ctx: PlanningContext) -> None:
    """Limits at every sample, samples on the planned lines, and collision checks along the timed
    trajectory at most half ``check_resolution`` apart."""
    planner, cfg, traj, path = ctx.planner, ctx.config, ctx.trajectory, ctx.path
    lo, hi = planner.limits.lower[:N_ARM], planner.limits.upper[:N_ARM]
    tol = 1e-6
    checks = (("position", traj.positions, lo - tol, hi + tol),
              ("velocity", traj.velocities, -planner.vmax * (1 + tol) - tol, planner.vmax * (1 + tol) + tol),
              ("acceleration", traj.accelerations, -planner.amax * (1 + tol) - tol, planner.amax * (1 + tol) + tol))
    for label, values, low, high in checks:
        bad = np.argwhere((values < low) | (values > high))
        if bad.size:
            i, j = bad[0]
            raise PlanningError(Result.PLANNING_FAILURE, f"timed trajectory: {robot_model.ARM_JOINTS[j]} {label}"
                                f" {values[i, j]:.4f} beyond its limit at t={traj.times[i]:.3f} s")
    seg = np.clip(np.searchsorted(traj.waypoint_times, traj.times, side="right") - 1, 0, len(path) - 2)
    a, b = path[seg], path[seg + 1]
    d = b - a
    u = np.clip(np.einsum("ij,ij->i", traj.positions - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0, 1)
    off = np.linalg.norm(traj.positions - (a + u[:, None] * d), axis=1)
    if np.max(off) > 1e-4:
        i = int(np.argmax(off))
        raise PlanningError(Result.PLANNING_FAILURE, f"timed trajectory leaves the planned path by {off[i]:.4f} rad"
                            f" at t={traj.times[i]:.3f} s")
    for k in range(len(path) - 1):
        t0, t1 = traj.waypoint_times[k], traj.waypoint_times[k + 1]
        n = planner.world.steps(path[k], path[k + 1], cfg.check_resolution)
        allowed = ctx.retreat_allowed if (k == 0 and ctx.q_retreat is not None) else frozenset()
        for frac in np.arange(1, 2 * n + 1) / (2 * n):      # the planner's grid and its midpoints
            q = _state_at_fraction(traj.segments[k], path[k], path[k + 1], frac)
            if not planner.world.valid(q, allowed):
                raise PlanningError(Result.PLANNING_FAILURE, f"timed trajectory in collision between"
                                    f" t={t0:.3f} and {t1:.3f} s: {planner.world.describe(q)}")


def _state_at_fraction(seg, q0, q1, frac: float) -> np.ndarray:
    """The state of the timed rest-to-rest segment ``seg`` (q0 -> q1, phase-synchronised: monotone
    along the line) where it has covered ``frac`` of the line, from the time its fastest joint passes
    that fraction."""
    j = int(np.argmax(np.abs(q1 - q0)))
    t = seg.get_first_time_at_position(j, float(q0[j] + frac * (q1[j] - q0[j])))
    return np.array(seg.at_time(seg.duration * frac if t is None else t)[0])


PIPELINE: tuple[tuple[str, Callable[[PlanningContext], None]], ...] = (
    ("check_request", check_request),
    ("load_scene", load_scene),
    ("check_start", check_start),
    ("target_pose", target_pose),
    ("goal_ik", goal_ik),
    ("plan", plan),
    ("simplify", simplify),
    ("time_parameterize", time_parameterize),
    ("validate", validate),
)


@dataclass
class PlanResponse:
    result: Result
    message: str                               # the reason of a failure; notes of a success
    stage_ms: dict[str, float]                 # wall time of each stage run, in order
    stage_cpu_ms: dict[str, float]             # CPU time of the planning thread in each stage
    context: PlanningContext

    @property
    def success(self) -> bool:
        return self.result is Result.SUCCESS

    @property
    def total_ms(self) -> float:
        return float(sum(self.stage_ms.values()))

    @property
    def trajectory(self) -> TimedTrajectory | None:
        return self.context.trajectory if self.success else None

    @property
    def hover(self):
        return self.context.hover


_OMPL_SEEDED = False


class Planner:
    """Runs :data:`PIPELINE`. Owns two PyBullet DIRECT clients (IK and the collision scene) and the OMPL
    space; not thread safe (one planning thread)."""

    def __init__(self, config: PlannerConfig | None = None, limits: JointLimits | None = None,
                 motion: robot_model.MotionLimits | None = None, pipeline=PIPELINE):
        global _OMPL_SEEDED
        from ompl import base as ob
        from ompl import util as ou

        self.config = config or PlannerConfig()
        self.limits = limits or robot_model.joint_limits()
        motion = motion or robot_model.motion_limits()
        cfg = self.config
        self.vmax = self.limits.velocity[:N_ARM] * cfg.velocity_scale
        self.amax = motion.acceleration[:N_ARM] * cfg.acceleration_scale
        self.jmax = motion.jerk[:N_ARM] * cfg.acceleration_scale
        self.pipeline = pipeline
        self.rng = np.random.default_rng(cfg.seed)
        self.kin = Kinematics(seed=cfg.seed, limits=self.limits)   # IK within the bounds OMPL plans in
        self.world = CollisionWorld()
        ou.setLogLevel(ou.LOG_WARN)
        if not _OMPL_SEEDED:
            ou.RNG.setSeed(cfg.seed + 1)     # process-wide, before the first OMPL RNG exists
            _OMPL_SEEDED = True
        space = ob.RealVectorStateSpace(N_ARM)
        bounds = ob.RealVectorBounds(N_ARM)
        for j in range(N_ARM):
            bounds.setLow(j, float(self.limits.lower[j]))
            bounds.setHigh(j, float(self.limits.upper[j]))
        space.setBounds(bounds)
        self._space = space
        self._si = ob.SpaceInformation(space)
        self._si.setStateValidityChecker(self._ompl_valid)
        self._si.setup()
        self.last_status = ""
        self._posture = self._reference_posture()

    def close(self) -> None:
        self.kin.close()
        self.world.close()

    # ---- helpers the stages use ----
    def _ompl_valid(self, state) -> bool:
        return self.world.valid([state[j] for j in range(N_ARM)])

    def _state(self, q):
        s = self._si.allocState()
        for j in range(N_ARM):
            s[j] = float(q[j])
        return s

    def _reference_posture(self) -> tuple[np.ndarray, float]:
        """A top-down IK solution in front of the arm (x = 0.3 m, y = 0, z = 0.12 m) and its TCP yaw: the
        posture :meth:`posture_seed` turns towards a target."""
        q = self.kin.ik([0.3, 0.0, 0.12], top_down_quat(0.0), n_seeds=16)
        if q is None:
            raise RuntimeError("no top-down IK solution in front of the arm: wrong robot model?")
        return q, 0.0

    def posture_seed(self, pos, yaw: float) -> np.ndarray:
        """An IK seed for a top-down TCP at ``pos`` with closing-axis ``yaw`` (the reference posture turned
        by joint1 to the target's azimuth and by joint6 through the rest of the yaw), clipped into the
        limits."""
        q_ref, yaw_ref = self._posture
        az = float(np.arctan2(pos[1], pos[0]))
        q = q_ref.copy()
        q[0] = q_ref[0] + az
        # the TCP yaw turns with joint1 and against joint6 (top-down, z axes antiparallel)
        q[5] = q_ref[5] + float(_wrap(az - (yaw - yaw_ref)))
        return np.clip(q, self.kin.lower, self.kin.upper)

    def rrtconnect(self, q0, q1, seconds: float) -> list[np.ndarray] | None:
        from ompl import base as ob
        from ompl import geometric as og

        # OMPL checks edges at an L2 joint-space resolution: |reach|_2 * resolution bounds the motion
        self._si.setStateValidityCheckingResolution(
            self.config.check_resolution / float(np.linalg.norm(self.world.reach)) / self._space.getMaximumExtent())
        self._space.setup()
        ss = og.SimpleSetup(self._si)
        ss.setPlanner(og.RRTConnect(self._si))
        ss.setStartAndGoalStates(self._state(q0), self._state(q1))
        status = ss.solve(seconds)
        self.last_status = status.asString()
        if status.getStatus() != ob.PlannerStatus.EXACT_SOLUTION or not ss.haveExactSolutionPath():
            return None
        return [np.array([s[j] for j in range(N_ARM)]) for s in ss.getSolutionPath().getStates()]

    def shortcut(self, states) -> list[np.ndarray]:
        """OMPL's cheap simplifications of a path given as states [W, 6]."""
        from ompl import geometric as og

        path = og.PathGeometric(self._si, [self._state(q) for q in states])
        simplifier = og.PathSimplifier(self._si)
        simplifier.reduceVertices(path)
        simplifier.collapseCloseVertices(path)
        return [np.array([s[j] for j in range(N_ARM)]) for s in path.getStates()]

    # ---- the pipeline ----
    def plan(self, request: PlanRequest) -> PlanResponse:
        ctx = PlanningContext(request, self.config, self)
        wall: dict[str, float] = {}
        cpu: dict[str, float] = {}
        for name, stage in self.pipeline:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                stage(ctx)
            except PlanningError as e:
                return PlanResponse(e.result, str(e), wall, cpu, ctx)
            finally:
                wall[name] = (time.perf_counter() - t0) * 1e3
                cpu[name] = (time.thread_time() - c0) * 1e3
        return PlanResponse(Result.SUCCESS, "; ".join([ctx.planner_used] + ctx.notes), wall, cpu, ctx)
