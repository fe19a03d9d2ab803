"""``planner``: the fast control module pi_fast of SkipVLA: the target pose predictor f_tgt (the scorer over
the detected boxes and the VLA's VL tokens, then a hover pose above the box it picks) and the motion
planner P (Eq. 9; ``skipvla_ros.core.planning``: IK, OMPL, Ruckig, on PyBullet).

A request on ``/skipvla/planner/request`` (sensor_msgs/JointState: ``header.frame_id`` = request id,
``header.stamp`` = the switch; ``gripper``'s position, where given, the opening the gripper is commanded to:
the held-object test reads a squeeze from it) is served in a worker
thread; when requests queue up behind one being served, only the newest is served and each older one is
answered at once (result ``superseded``). Serving a request:

1. inputs: the latest ``/joint_states``; the latest boxes from ``/skipvla/boxes`` if their frame was taken at
   or after the request's ``header.stamp`` and at most ``boxes_max_age_s`` ago, else a ``/skipvla/boxes/request``
   with that stamp and up to ``boxes_wait_s`` for the reply, the latent's wait meanwhile (boxes with NaN are
   dropped with a warning); a latent from ``/skipvla/vla/latent`` whose observation is at most
   ``latent_max_age_s`` old and taken at or after the request's ``header.stamp`` (the arbiter stamps it with
   the switch: tokens of the scene before a gripper event belong to the segment before it), else a
   features-only request on ``/skipvla/vla/features_request`` with the id ``<request id>/features`` and the
   request's stamp (the VLA waits for an observation at or after it), and up to ``latent_wait_s`` for its
   latent;
2. the scorer (``scorer_path``) picks the target box from the boxes, the VL tokens and the joint state;
3. the planner core plans to the hover pose above it, with the box the episode's last transit went to (the
   object the VLA grasped there, whole: the held test where the detector cut all but its part below the
   fingers out; none after a failed request, whose transit the VLA drives).

Publishes ``/skipvla/target_box`` (visualization_msgs/Marker, the chosen box), ``/skipvla/target_pose``
(geometry_msgs/PoseStamped, frame ``base``, the hover pose the goal reaches), ``/skipvla/planner/trajectory``
(trajectory_msgs/JointTrajectory over ``joint1..joint6``, ``header.frame_id`` = the request id, a point
every ``sample_period`` s from the first sample after the start, positions and velocities, zero stamp:
it starts on receipt) and, for EVERY request, ``/skipvla/planner/status`` (diagnostic_msgs/DiagnosticStatus:
``name`` = request id, ``level`` OK / WARN (a planning result other than success) / ERROR (an internal
error), ``message`` = the reason, ``values``: ``result`` = success | no_target | ik_failure |
planning_failure | invalid_start | superseded, the time of each stage ``<stage>_ms``, ``latent_ms`` (the wait
for the latent) and ``boxes_ms`` (the wait for the boxes left after it: they are asked for first; until 2026-12-23
the boxes' wait came first), ``inputs_ms`` (both), ``scorer_ms``, ``pipeline_ms`` (the planning stages together),
``total_ms`` (from the request to the status), and the target: ``target_box_id``, ``target_box`` (centre and
extents [m]), ``target_score``, ``scores`` (the scorer's logits) and ``scored_box_ids`` (the box of each score:
those of /skipvla/boxes in its order, less any dropped as unusable); the
log line of each request has the result, the target box, the message and the stage times).
Counts and timings on ``/diagnostics`` once a second.

Bad input is dropped on arrival (the last good input stays), logged with the reason and counted per reason on
``/diagnostics`` (``rejected_<reason>``): a joint state without the seven joints or with NaN, a malformed
latent or one with NaN, a latent of another width than the scorer's, boxes with NaN or non-positive extents
(kept: only those boxes are dropped, at planning), a request without an id (a request whose gripper set-point
is not finite is served with it unknown).
"""

from __future__ import annotations

import sys
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, fields

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, Header, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import planning, robot_model

_C = planning.PlannerConfig()   # the core's defaults


@dataclass
class PlannerParams(robot_model.ArmLimitParams):
    scorer_path: str = params.param("", "trained target scorer folder (scorer.pt + scorer.json, from skipvla"
                                    " train-scorer); required")
    clearance: float = params.param(_C.clearance, "hover height of the TCP above the target's top face [m]",
                                    low=0.08, high=0.5)
    box_margin: float = params.param(_C.box_margin, "growth of each detected box [m] (>= check_resolution / 4 + 0.002)",
                                     low=0.0, high=0.2)
    table_height: float = params.param(_C.table_height, "table top in the base frame [m]", low=-1.0, high=1.0)
    table_margin: float = params.param(_C.table_margin, "the table top is raised by this [m]"
                                       " (>= check_resolution / 4 + 0.002)", low=0.0, high=0.2)
    check_resolution: float = params.param(_C.check_resolution, "motion of any point of the arm between"
                                           " collision-checked states [m] (validation checks the midpoints)",
                                           low=0.001, high=0.5)
    planning_time: float = params.param(_C.planning_time, "RRTConnect time limit [s]", low=0.001, high=10.0)
    ik_seeds: int = params.param(_C.ik_seeds, "IK seeds per candidate hover yaw", low=1, high=64)
    velocity_scale: float = params.param(_C.velocity_scale, "fraction of the joint velocity limits the"
                                         " trajectory uses", low=0.01, high=1.0)
    acceleration_scale: float = params.param(_C.acceleration_scale, "fraction of the joint acceleration and"
                                             " jerk limits the trajectory uses", low=0.01, high=1.0)
    sample_period: float = params.param(_C.sample_period, "time between trajectory points [s]", low=0.001,
                                        high=1.0)
    retreat_distance: float = params.param(_C.retreat_distance, "longest straight retreat out of a start in"
                                           " contact (the table after a grasp, the tray after a release), also"
                                           " when lengthened for a free line to the goal [m]", low=0.0, high=0.5)
    release_clearance: float = params.param(_C.release_clearance, "with the gripper open (at or above"
                                            " held_max_opening, not squeezing), a TCP lower than this above the"
                                            " surface under it first retreats straight up to it: what the"
                                            " fingers let go of is not seen [m]", low=0.0, high=0.5)
    release_rise: float = params.param(_C.release_rise, "and by at least this much: the object under the one let"
                                       " go of may be hidden too (a tower's base under the arm), and the surface"
                                       " read the table [m]", low=0.0, high=0.5)
    held_max_opening: float = params.param(_C.held_max_opening, "a gripper opening below this (above"
                                           " empty_grip_opening) holds an object [m]", low=0.0, high=0.2)
    held_squeeze_m: float = params.param(_C.held_squeeze_m, "so do fingers stopped more than this above the"
                                         " opening the request says is commanded (an object wider than"
                                         " held_max_opening squeezed; the arbiter's gripper_squeeze_m); 0: the"
                                         " opening alone [m]", low=0.0, high=0.1)
    empty_grip_opening: float = params.param(_C.empty_grip_opening, "a gripper opening at or below this is"
                                             " closed on nothing [m]", low=0.0, high=0.2)
    boxes_max_age_s: float = params.param(1.0, "boxes whose frame is older than this, or taken before the"
                                          " request's stamp, are refreshed with a /skipvla/boxes/request [s]",
                                          low=0.0, high=3600.0)
    boxes_wait_s: float = params.param(1.0, "how long to wait for the detector's reply from asking (the wait for"
                                       " the latent runs meanwhile) [s]; then no_target", low=0.0, high=10.0)
    latent_max_age_s: float = params.param(0.5, "a latent whose observation is older than this is refreshed"
                                           " with a features-only request [s]", low=0.0, high=3600.0)
    latent_wait_s: float = params.param(3.0, "how long to wait for the VLA's latent [s]; then no_target",
                                        low=0.0, high=60.0)
    joint_state_max_age_s: float = params.param(0.5, "the joint state must be this recent, by its stamp (by its"
                                                " receipt where unstamped) [s]", low=0.0, high=3600.0)
    base_frame: str = params.param("base", "frame of /skipvla/target_pose and /skipvla/target_box (the boxes"
                                   " and the planning are in the arm's base frame)")
    torch_threads: int = params.param(1, "torch intra-op threads of the scorer (a tiny model: 1 avoids"
                                      " contention with the VLA's); 0: torch's default", low=0, high=256)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


CORE_FIELDS = tuple(f.name for f in fields(planning.PlannerConfig) if f.name in {g.name for g in fields(PlannerParams)})


class InputError(Exception):
    """A request that cannot be planned for lack of an input: the result and the reason."""

    def __init__(self, result: planning.Result, reason: str):
        super().__init__(reason)
        self.result = result


class PlannerNode(Node):
    def __init__(self, selector=None):
        """``selector``: ``(boxes [M, 6], tokens [T, d], state [7]) -> (index, scores)``; by default the
        scorer loaded from ``scorer_path``."""
        super().__init__("planner")
        self.p = params.declare(self, PlannerParams)
        overrides = self.p.limit_overrides()
        config = planning.PlannerConfig(**{name: getattr(self.p, name) for name in CORE_FIELDS})
        if selector is None:
            if not self.p.scorer_path:
                raise ValueError("parameter scorer_path: the planner needs a trained scorer (skipvla train-scorer)")
            from pathlib import Path

            import torch

            from skipvla_ros.core.scorer import TargetScorer

            if self.p.torch_threads:
                torch.set_num_threads(self.p.torch_threads)
            scorer = TargetScorer.load(Path(self.p.scorer_path).expanduser())
            selector = scorer.select
            self.token_dim: int | None = scorer.config.token_dim
            self.token_layout = scorer.meta.get("token_layout", "")   # "" for a scorer saved before it existed
        else:
            self.token_dim, self.token_layout = None, ""
        self.select = selector
        self.core = planning.Planner(config, robot_model.joint_limits(overrides), robot_model.motion_limits(overrides))

        self.cond = threading.Condition()
        self.joint_state: tuple[float, JointState] | None = None     # (receipt monotonic, msg)
        self.boxes: MarkerArray | None = None
        self.latent: tuple[float, np.ndarray, str, int] | None = None  # (receipt, tokens, id, stamp ns)
        self.vla_error: tuple[str, str] | None = None   # (features request id, the VLA's reason), the last
        self.task = ""
        # The box the last transit of this episode went to (None: none, or the VLA took it): what the VLA grasped
        # there, whole, for the held test where the detector cuts all but its part below the fingers out.
        self.last_target: np.ndarray | None = None
        self.episode = 0                    # counts the tasks: a request served across one keeps no last_target
        self.counts: Counter = Counter()
        self.rejected: Counter = Counter()
        self.last_rejection = ""
        self.dropped_boxes = 0
        self.total_ms: deque[float] = deque(maxlen=100)
        self.last_error = ""
        self.requests: queue.Queue[str | None] = queue.Queue()

        events = topics.qos("events")
        self.traj_pub = self.create_publisher(JointTrajectory, topics.PLANNER_TRAJECTORY, events)
        self.status_pub = self.create_publisher(DiagnosticStatus, topics.PLANNER_STATUS, events)
        self.pose_pub = self.create_publisher(PoseStamped, topics.TARGET_POSE, events)
        self.box_pub = self.create_publisher(Marker, topics.TARGET_BOX, events)
        self.boxes_req_pub = self.create_publisher(Header, topics.BOXES_REQUEST, events)
        self.features_pub = self.create_publisher(Header, topics.VLA_FEATURES_REQUEST, events)
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, events)
        self.create_subscription(JointState, topics.PLANNER_REQUEST, self._on_request, events)
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_joint_state, topics.qos("state"))
        self.create_subscription(MarkerArray, topics.BOXES, self._on_boxes, topics.qos("latched"))
        self.create_subscription(Float32MultiArray, topics.VLA_LATENT, self._on_latent, events)
        self.create_subscription(DiagnosticStatus, topics.VLA_STATUS, self._on_vla_status, events)
        self.create_subscription(String, topics.TASK, self._on_task, topics.qos("latched"))
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        self.worker = rosnode.start_thread(self._work, "planner")
        self.get_logger().info(f"planner up: clearance {self.p.clearance:.3f} m, box margin {self.p.box_margin:.3f} m,"
                               f" velocity scale {self.p.velocity_scale}, scorer {self.p.scorer_path or 'injected'}")

    # ---- inputs (executor thread) ----
    def _reject(self, kind: str, reason: str) -> None:
        with self.cond:
            self.rejected[kind] += 1
            self.last_rejection = f"{kind}: {reason}"
        self.get_logger().warn(f"ignored {kind}: {reason}", throttle_duration_sec=1.0)

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            conversions.joint_positions(msg, robot_model.ALL_JOINTS)
        except conversions.ConversionError as exc:
            self._reject("joint_state", str(exc))
            return
        with self.cond:
            self.joint_state = (time.monotonic(), msg)

    def _on_boxes(self, msg: MarkerArray) -> None:
        frames = {m.header.frame_id for m in msg.markers if m.ns == conversions.BOX_NS} - {self.p.base_frame}
        if frames:   # no TF here: boxes in another frame would be obstacles in the wrong place
            self._reject("boxes_frame", f"boxes in frame {sorted(frames)}, expected {self.p.base_frame!r}:"
                                        " the message is not used")
            return
        found = conversions.boxes_from_markers(msg)
        raw = np.array([np.concatenate([c, e]) for _, c, e in found]).reshape(-1, 6)
        bad = len(raw) - len(planning.finite_boxes(raw)[1])
        if bad:
            self._reject("boxes", f"{bad} of {len(raw)} boxes not finite, with extents outside (0,"
                                  f" {planning.MAX_BOX_EXTENT}] m or further than {planning.MAX_BOX_DISTANCE} m"
                                  " (dropped when planning)")
        bad_yaws = [i for i, yaw in conversions.box_yaws_from_markers(msg).items() if not np.isfinite(yaw)]
        if bad_yaws:
            self._reject("boxes", f"boxes {bad_yaws}: footprint yaw not finite (taken as 0 when planning)")
        with self.cond:
            self.boxes = msg
            self.cond.notify_all()

    def _on_vla_status(self, msg: DiagnosticStatus) -> None:
        """An error (or a refusal) answering one of this node's features requests ends its wait at once, with
        the reason."""
        if msg.level in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR) and msg.hardware_id.endswith("/features"):
            with self.cond:
                self.vla_error = (msg.hardware_id, msg.message)
                self.cond.notify_all()

    def _on_latent(self, msg: Float32MultiArray) -> None:
        try:
            tokens, request_id, stamp_ns = conversions.latent_arrays(msg)
        except (conversions.ConversionError, ValueError) as e:
            self._reject("latent", str(e))
            return
        if not np.all(np.isfinite(tokens)):
            self._reject("latent", f"NaN or Inf in the latent of {request_id!r}")
            return
        if self.token_dim is not None and tokens.shape[1] != self.token_dim:
            self._reject("latent_width", f"latent of {request_id!r} is [{tokens.shape[0]}, {tokens.shape[1]}];"
                                         f" the scorer takes tokens of width {self.token_dim}")
            return
        layout = conversions.latent_layout(msg)
        if self.token_layout and layout and layout != self.token_layout:
            reason = (f"latent of {request_id!r} has token layout {layout}, the scorer was trained on"
                      f" {self.token_layout}: another policy config or feeding (feature_map, resize_images)"
                      " than in training")
            self._reject("latent_layout", reason)
            with self.cond:                  # the features request waiting for it fails now, with the reason
                self.vla_error = (request_id, reason)
                self.cond.notify_all()
            return
        with self.cond:
            self.latent = (time.monotonic(), tokens, request_id, stamp_ns)
            self.cond.notify_all()

    def _on_task(self, msg: String) -> None:
        with self.cond:
            if msg.data != self.task:
                self.latent = None          # a latent of another instruction is no use
            self.task = msg.data
            self.last_target, self.episode = None, self.episode + 1     # a new episode

    def _on_request(self, msg: JointState) -> None:
        if not msg.header.frame_id:
            self._reject("request", "planner request without an id (header.frame_id): its answer could not be"
                                    " matched")
            return
        try:
            setpoint = conversions.joint_state_dict(msg).get(robot_model.GRIPPER_JOINT)
        except conversions.ConversionError as e:     # NaN, or names and positions that do not pair up
            self._reject("request_setpoint", f"planner request {msg.header.frame_id}: {e}; served with the gripper's"
                                             " set-point unknown")
            setpoint = None
        self.requests.put((msg.header.frame_id, msg.header.stamp, setpoint))

    # ---- inputs (worker thread) ----
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _state(self) -> np.ndarray:
        with self.cond:
            js = self.joint_state
        if js is None:
            raise InputError(planning.Result.INVALID_START, f"no joint state received on {topics.JOINT_STATES}")
        # aged by its stamp (a driver that stalls and sends its last state again is no arm at rest there), by
        # its receipt where it has none, as the arbiter does
        stamp_ns = conversions.time_ns(js[1].header.stamp)
        age = (self._now_ns() - stamp_ns) * 1e-9 if stamp_ns > 0 else time.monotonic() - js[0]
        if age > self.p.joint_state_max_age_s:
            raise InputError(planning.Result.INVALID_START, f"the newest joint state on {topics.JOINT_STATES} is"
                             f" {age:.2f} s old {'by its stamp' if stamp_ns > 0 else 'unstamped, by its receipt'}"
                             f" (joint_state_max_age_s {self.p.joint_state_max_age_s})")
        try:
            return conversions.joint_positions(js[1], robot_model.ALL_JOINTS)
        except conversions.ConversionError as e:
            raise InputError(planning.Result.INVALID_START, f"joint state: {e}") from None

    def _recent(self, stamp_ns: int, not_before_ns: int, max_age_s: float) -> bool:
        """An input of an observation taken at ``stamp_ns``: at or after ``not_before_ns`` (the switch) and at
        most ``max_age_s`` old."""
        return stamp_ns >= not_before_ns and (self._now_ns() - stamp_ns) * 1e-9 <= max_age_s

    def _fresh_boxes(self, boxes: MarkerArray | None, not_before_ns: int) -> bool:
        """Boxes of a frame taken at or after ``not_before_ns`` and at most boxes_max_age_s old."""
        stamp_ns = conversions.time_ns(boxes.markers[0].header.stamp) if boxes and boxes.markers else -1
        return self._recent(stamp_ns, not_before_ns, self.p.boxes_max_age_s)

    def _ask_boxes(self, request_id: str, not_before) -> float | None:
        """Unless the latest boxes are fresh for a request stamped ``not_before``, a /skipvla/boxes/request for a
        frame at or after it (answered while the VLA computes the latent); when it was asked (monotonic)."""
        with self.cond:
            if self._fresh_boxes(self.boxes, conversions.time_ns(not_before)):
                return None
        self.boxes_req_pub.publish(Header(stamp=not_before, frame_id=request_id))
        return time.monotonic()

    def _boxes(self, request_id: str, not_before,
               asked: float | None) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """(track ids, boxes [M, 6], their footprint yaws [M] (0 where none or not finite) and sides [M, 2]
        (NaN where none), notes): boxes of a frame at or after ``not_before`` (:meth:`_fresh_boxes`; up to
        boxes_wait_s from ``asked``), unusable ones dropped (planning.finite_boxes). The boxes of a frame
        before the switch show the scene before it: at an episode's start the last layout, whose boxes the
        scorer picked (8 first targets of 20 episodes on `single`, until 2026-12-23)."""
        notes = []
        wanted = conversions.time_ns(not_before)
        if asked is None:           # fresh when asked for, they may have aged during the latent's wait
            asked = self._ask_boxes(request_id, not_before)
        with self.cond:
            if asked is not None:
                self.cond.wait_for(lambda: self._fresh_boxes(self.boxes, wanted),
                                   max(0.0, asked + self.p.boxes_wait_s - time.monotonic()))
            cached = self.boxes
        if not self._fresh_boxes(cached, wanted):
            if cached is None or not cached.markers:
                latest = "none received"
            else:
                stamp_ns = conversions.time_ns(cached.markers[0].header.stamp)
                latest = (f"the latest of a frame {(wanted - stamp_ns) * 1e-9:.2f} s before it" if stamp_ns < wanted
                          else f"the latest {(self._now_ns() - stamp_ns) * 1e-9:.2f} s old")
            raise InputError(planning.Result.NO_TARGET, f"no boxes on {topics.BOXES} of a frame at or after the request"
                             f" (and at most {self.p.boxes_max_age_s} s old) within {self.p.boxes_wait_s} s of"
                             f" asking ({latest})")
        found = conversions.boxes_from_markers(cached)
        ids = [i for i, _, _ in found]
        raw = np.array([np.concatenate([c, e]) for _, c, e in found]).reshape(-1, 6)
        boxes, keep = planning.finite_boxes(raw)
        if len(keep) < len(raw):
            dropped = [ids[k] for k in range(len(raw)) if k not in set(keep.tolist())]
            self.dropped_boxes += len(dropped)
            self.get_logger().warn(f"{request_id}: dropped boxes {dropped} (not finite, too large or too far)")
            notes.append(f"dropped boxes {dropped}")
        kept = [ids[k] for k in keep]
        footprint = conversions.box_footprints_from_markers(cached)
        yaws = np.array([footprint[i][0] if i in footprint else 0.0 for i in kept])
        sides = np.array([footprint[i][1] if i in footprint and footprint[i][1] is not None else [np.nan, np.nan]
                          for i in kept], dtype=float).reshape(-1, 2)
        return kept, boxes, np.where(np.isfinite(yaws), yaws, 0.0), sides, notes

    def _tokens(self, request_id: str, not_before) -> np.ndarray:
        """VL tokens [T, d] of an observation at most latent_max_age_s old and taken at or after ``not_before``
        (a builtin_interfaces/Time; a features-only request if needed)."""
        not_before_ns = conversions.time_ns(not_before)

        def fresh(latent) -> bool:
            return latent is not None and self._recent(latent[3], not_before_ns, self.p.latent_max_age_s)

        with self.cond:
            latent = self.latent
        if fresh(latent):
            return latent[1]
        features_id = f"{request_id}/features"
        # Only an answer to this request counts: an arbiter restarted beside this node numbers its requests
        # from 1 again, and an error or a latent kept from its predecessor's request of the same id is not one.
        with self.cond:
            self.vla_error, asked = None, time.monotonic()
        answered = lambda latent: latent[0] >= asked and latent[2] == features_id or fresh(latent)  # noqa: E731
        self.features_pub.publish(Header(stamp=not_before, frame_id=features_id))
        with self.cond:
            failed = lambda: self.vla_error is not None and self.vla_error[0] == features_id  # noqa: E731
            self.cond.wait_for(lambda: failed() or self.latent is not None and answered(self.latent),
                               self.p.latent_wait_s)
            latent, error = self.latent, self.vla_error[1] if failed() else None
        if latent is None or not answered(latent):
            if error is not None:
                raise InputError(planning.Result.NO_TARGET, f"no VL latent: features request {features_id!r}: {error}")
            raise InputError(planning.Result.NO_TARGET, f"no VL latent: features request {features_id!r} not answered"
                             f" on {topics.VLA_LATENT} within {self.p.latent_wait_s} s")
        return latent[1]

    # ---- planning (worker thread) ----
    def _work(self) -> None:
        while True:
            request = self.requests.get()
            # Only the newest request is served; one still queued behind a newer one is answered at once (a
            # burst served in order delayed the live request past its sender's timeout).
            while request is not None and not self.requests.empty():
                newer = self.requests.get()
                if newer is not None:
                    self._status(request[0], DiagnosticStatus.WARN, planning.Result.SUPERSEDED,
                                 f"superseded by {newer[0]} before it was served", {})
                request = newer
            if request is None:
                return
            request_id, stamp, setpoint = request
            try:
                self._serve(request_id, stamp, setpoint)
            except Exception as e:  # a bug must not take the node down: say so on the status
                with self.cond:
                    self.last_target = None         # the VLA takes this transit
                reason = f"internal error: {type(e).__name__}: {e}"
                self.get_logger().error(f"{request_id}: {reason}")
                self.status_pub.publish(DiagnosticStatus(
                    level=DiagnosticStatus.ERROR, name=request_id, message=reason, hardware_id="planner",
                    values=conversions.key_values({"result": planning.Result.PLANNING_FAILURE.value, "request_id": request_id})))

    def _serve(self, request_id: str, stamp, setpoint: float | None) -> None:
        t0 = time.perf_counter()
        values: dict = {}
        try:
            self._state()           # no joint state: fail before asking the VLA for tokens
            asked = self._ask_boxes(request_id, stamp)
            t_latent = time.perf_counter()
            tokens = self._tokens(request_id, stamp)
            values["latent_ms"] = f"{(time.perf_counter() - t_latent) * 1e3:.2f}"
            t_boxes = time.perf_counter()
            ids, boxes, yaws, sides, notes = self._boxes(request_id, stamp, asked)
            values["boxes_ms"] = f"{(time.perf_counter() - t_boxes) * 1e3:.2f}"
            if len(boxes) == 0:
                raise InputError(planning.Result.NO_TARGET, "no boxes detected" + (f" ({'; '.join(notes)})" if notes else ""))
            q = self._state()       # after the waits for boxes and tokens: the plan starts where the arm is now
            values["inputs_ms"] = f"{(time.perf_counter() - t0) * 1e3:.2f}"
            t1 = time.perf_counter()
            try:
                index, scores = self.select(boxes, tokens, q)
            except ValueError as e:
                raise InputError(planning.Result.NO_TARGET, f"scorer: {e}") from None
            values["scorer_ms"] = f"{(time.perf_counter() - t1) * 1e3:.2f}"
        except InputError as e:
            with self.cond:
                self.last_target = None     # the VLA takes this transit, wherever it goes
            values["total_ms"] = f"{(time.perf_counter() - t0) * 1e3:.2f}"
            self._status(request_id, DiagnosticStatus.WARN, e.result, str(e), values)
            return
        box = boxes[index]
        scores = np.asarray(scores).reshape(-1)
        values.update(target_box_id=ids[index], target_box=" ".join(f"{v:.4f}" for v in box),
                      target_score=f"{scores[index]:.3f}", scores=" ".join(f"{s:.3f}" for s in scores),
                      scored_box_ids=" ".join(str(i) for i in ids))
        target = (f"box {ids[index]} (of the {len(boxes)} scored) at [{', '.join(f'{v:.4f}' for v in box[:3])}]"
                  f" (scorer logit {scores[index]:.3f})")
        self._publish_box(box, ids[index])
        with self.cond:
            grasped, episode = self.last_target, self.episode
        response = self.core.plan(planning.PlanRequest(q, boxes, int(index), yaws, sides, setpoint, grasped))
        with self.cond:
            if episode == self.episode:
                self.last_target = response.context.boxes[response.context.target].copy() if response.success else None
        values.update({f"{name}_ms": f"{ms:.2f}" for name, ms in response.stage_ms.items()})
        values["pipeline_ms"] = f"{response.total_ms:.2f}"
        message = "; ".join([response.message] + notes)
        if response.success:
            traj = response.trajectory
            pos, quat, yaw = response.hover
            self._publish_pose(pos, quat)
            self.traj_pub.publish(self._trajectory_msg(traj, request_id))
            values.update(duration_s=f"{traj.duration:.3f}", waypoints=len(response.context.path),
                          planner=response.context.planner_used, hover=" ".join(f"{v:.4f}" for v in pos),
                          hover_yaw=f"{yaw:.4f}")
        values["total_ms"] = f"{(time.perf_counter() - t0) * 1e3:.2f}"
        level = DiagnosticStatus.OK if response.success else DiagnosticStatus.WARN
        self._status(request_id, level, response.result, message, values, target)

    def _trajectory_msg(self, traj: planning.TimedTrajectory, request_id: str) -> JointTrajectory:
        """Points after the start (the arm is there), or one at the goal if the arm is already there."""
        times, positions, velocities = traj.times[1:], traj.positions[1:], traj.velocities[1:]
        if len(times) == 0:
            times, positions, velocities = np.array([self.p.sample_period]), traj.positions[-1:], np.zeros((1, 6))
        return conversions.trajectory_msg(robot_model.ARM_JOINTS, times, positions, velocities, frame_id=request_id)

    # ---- outputs ----
    def _status(self, request_id: str, level: int, result: planning.Result, message: str, values: dict,
                target: str = "") -> None:
        """The status of a request, and its log line (``target``: the box the scorer picked, for the log)."""
        status = DiagnosticStatus(level=level, name=request_id, message=message, hardware_id="planner",
                                  values=conversions.key_values({"result": result.value, "request_id": request_id, "task": self.task,
                                              **values}))
        self.status_pub.publish(status)
        self.counts[result.value] += 1
        if "total_ms" in values:
            self.total_ms.append(float(values["total_ms"]))
        stages = ", ".join(f"{name} {values[f'{name}_ms']}" for name in ("boxes", "latent", "scorer", "pipeline")
                           if f"{name}_ms" in values)
        about = f"{target}; {message}" if target else message
        line = f"{request_id}: {result.value}: {about} ({values.get('total_ms', '?')} ms" \
               + (f": {stages})" if stages else ")")
        if result is planning.Result.SUCCESS:
            self.get_logger().info(line)
        else:
            self.get_logger().warn(line)
            self.last_error = line

    def _publish_box(self, box: np.ndarray, box_id: int) -> None:
        m = Marker(type=Marker.CUBE, action=Marker.ADD, ns="target_box", id=0)
        m.header.stamp, m.header.frame_id = self.get_clock().now().to_msg(), self.p.base_frame
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in box[:3])
        m.pose.orientation.w = 1.0
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in box[3:])
        m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.9, 0.2, 0.6
        m.text = f"box {box_id}"
        self.box_pub.publish(m)

    def _publish_pose(self, pos, quat) -> None:
        msg = PoseStamped()
        msg.header.stamp, msg.header.frame_id = self.get_clock().now().to_msg(), self.p.base_frame
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in pos)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in quat)
        self.pose_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        values = {**{f"{r.value}": self.counts[r.value] for r in planning.Result}, "dropped_boxes": self.dropped_boxes,
                  "rejected_total": sum(self.rejected.values()),
                  **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())}, "last_rejection": self.last_rejection,
                  "queued": self.requests.qsize(), "last_error": self.last_error, "task": self.task}
        if self.total_ms:
            values["total_ms_p50"] = f"{np.percentile(self.total_ms, 50):.1f}"
            values["total_ms_max"] = f"{max(self.total_ms):.1f}"
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name="planner", message="running", hardware_id="planner",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def destroy_node(self):
        self.requests.put(None)
        self.worker.join(timeout=5.0)
        self.core.close()
        super().destroy_node()


def main(args=None) -> int:
    return rosnode.run(PlannerNode, "planner", args)


if __name__ == "__main__":
    sys.exit(main())
