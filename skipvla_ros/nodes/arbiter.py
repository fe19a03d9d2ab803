"""``arbiter``: the SkipVLA indicator (Eq. 10) driving the arm, and the episode bookkeeping.

Planner mode (I = 1): request a plan on ``/skipvla/planner/request``, forward the planner's trajectory to
the arm controller, and switch to VLA mode once the end-effector (forward kinematics of ``/joint_states``)
is within ``eps_d`` of the target (the hover pose: the forward kinematics of the trajectory's last point).
VLA mode (I = 0): request action chunks on ``/skipvla/vla/request`` and execute ``n_action_steps`` of each
at the control rate (arm part to the arm controller, gripper part to the gripper controller), asking for
the next chunk after them, once the arm has settled (``settle_speed``), for an observation taken then (the
request's ``header.stamp``: an observation of the arm in motion would start the chunk behind it, and the
start check would reject it); a gripper toggle (with hysteresis) switches back to planner mode. Fallback
(beyond the paper): a planner that reports no target, an IK or planning failure, or does not answer in
time hands that transit to the VLA, which is counted; the arbiter never stalls.

Episodes start on a task (``/skipvla/task``, or the ``task`` parameter with ``/skipvla/episode/start``) and
end with ``/sim/task_success`` (where it exists), the operator's ``/skipvla/episode/end`` (SetBool: the
success), the timeout, a fault that does not clear, or the e-stop. ``/skipvla/mode`` (latched) says
idle | planner | vla | fault | estop | done; every switch is logged with its reason; ``/skipvla/metrics``
carries the episode's counts and times, units in the keys (``result`` is ``running`` until the episode ends).

Safety (JTC- and MoveIt-style execution monitoring; nothing here stops a healthy episode):

- A hold: the arm at its measured position, zero velocity; the gripper at its measured opening, or at its
  set-point where that is smaller (squeezing a grasped object: holding at the measured opening would
  release the grip and drop it).
- Watchdogs, each a hold and mode ``fault`` with the reason:
  ``/joint_states`` measured (header stamp) longer ago than ``joint_state_timeout_s``; a VLA chunk that does
  not come (``chunk_timeout_s``, an error status or a rejected chunk) after ``chunk_retries`` further requests.
  A fault clears on its own: fresh joint states again, or a valid chunk answering a probe request (one each
  ``fault_probe_period_s``); the arbiter then resumes the activity it was in (a new plan, or the chunk),
  from where the arm is, with the gripper state read afresh. A fault that has not cleared after
  ``fault_timeout_s`` ends the episode (result ``fault``). A planner that does not answer within
  ``planner_timeout_s`` hands the transit to the VLA (no fault). A planner trajectory still short of its
  target after its duration times ``duration_scale`` is stopped (hold) and the transit handed to the VLA.
- Nothing is forwarded that a driver must reject (``_validate``: names, NaN/Inf, joint limits, velocity limits
  between the points and from the measured joints to the first point; positions clipped into the limits). A
  chunk's gripper part is rate-limited from the measured opening instead of rejected for its speed (a VLA's
  open / close step becomes a ramp at the gripper's speed).
- E-stop: ``/skipvla/estop`` (std_msgs/Bool) ``true`` holds the arm at once (first thing in its callback, before
  any lock; the time from the e-stop's publication to the hold is logged and on ``/diagnostics`` as
  ``estop_hold_ms``), drops every outstanding request, ends a running episode (result ``estop``) and puts the
  mode to ``estop``; tasks are refused while it lasts. ``false`` does not clear it: only the
  ``/skipvla/estop/reset`` service (std_srvs/Trigger) does, back to ``idle``.
- Bad input (malformed joint states, plans, chunks, statuses, tasks) is logged with the reason and counted
  per reason on ``/diagnostics``; it never moves the arm.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Header, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import indicator as ind
from skipvla_ros.core import robot_model
from skipvla_ros.core import trajectory as traj
from skipvla_ros.core.episode import DONE, ESTOP, FAULT, IDLE, PLANNER, VLA, Episode
from skipvla_ros.core.kinematics import Kinematics

PLANNER_FAILURES = ("no_target", "ik_failure", "planning_failure", "invalid_start")
HOLD_S = 0.1  # a hold command reaches the held position after this [s]
MAX_CHUNK_POINTS = 1000  # an action chunk longer than this is malformed (policies give tens)
GRIPPER_RATE_MARGIN = 0.95  # gripper commands move at most this fraction of its velocity limit per step


@dataclass
class ArbiterParams(robot_model.LimitParams):
    mode: str = params.param("skipvla", "skipvla: Eq. 10; vla_only: the VLA drives the whole task (baseline);"
                             " height: the ablation, object height change ends a skill", choices=ind.KINDS)
    task: str = params.param("", "task for /skipvla/episode/start (a task on /skipvla/task starts an episode too)")
    eps_d: float = params.param(0.02, "arrival tolerance eps_d of Eq. 10 [m]", low=0.001, high=0.2)
    gripper_close_below: float = params.param(0.05, "gripper state: closed when the opening falls below this [m]",
                                              low=0.0, high=0.2)
    gripper_open_above: float = params.param(0.07, "gripper state: open when the opening rises above this [m]",
                                             low=0.0, high=0.2)
    height_threshold: float = params.param(0.03, "height mode: object height change that ends a skill [m]",
                                           low=0.001, high=0.5)
    height_source: str = params.param("boxes", "height mode: object heights from the detector's boxes or from"
                                      " the stand-in's ground truth", choices=("boxes", "sim_objects"))
    control_rate_hz: float = params.param(30.0, "control rate: VLA actions are executed at this rate [Hz]",
                                          low=1.0, high=500.0)
    n_action_steps: int = params.param(25, "actions executed of each chunk before the next query", low=1, high=1000)
    chunk_timeout_s: float = params.param(5.0, "a chunk that has not arrived by then is requested again [s]",
                                          low=0.1, high=120.0)
    chunk_retries: int = params.param(2, "requests again before the mode goes to fault", low=0, high=100)
    chunk_retry_delay_s: float = params.param(
        0.3, "a failed chunk request is made again after this [s] (and once the arm has settled)",
        low=0.0, high=10.0)
    settle_speed: float = params.param(
        0.05, "a chunk is asked for once the fastest arm joint is slower than this [rad/s], from an observation"
        " taken then: one of the arm in motion starts the chunk where the arm has since left, and it is rejected",
        low=0.0, high=10.0)
    settle_timeout_s: float = params.param(1.0, "... or once this long has passed [s]; 0: at once", low=0.0,
                                           high=10.0)
    joint_state_timeout_s: float = params.param(
        0.1, "/joint_states measured (header stamp) longer ago than this: hold, mode fault [s]; a driver on"
        " another machine needs its clock synced to this one", low=0.01, high=10.0)
    joint_state_wait_s: float = params.param(
        5.0, "a task that comes before the first /joint_states waits this long for them before its episode"
        " starts (whose first phase then faults on the missing state) [s]", low=0.0, high=120.0)
    fault_probe_period_s: float = params.param(1.0, "in a VLA fault, a probe chunk request this long after the"
                                               " last failed one [s]", low=0.05, high=60.0)
    fault_timeout_s: float = params.param(30.0, "a fault not cleared within this ends the episode (result"
                                          " fault) [s]", low=0.1, high=3600.0)
    planner_timeout_s: float = params.param(5.0, "a plan that has not arrived by then falls back to the VLA [s]",
                                            low=0.1, high=120.0)
    duration_scale: float = params.param(1.2, "a planner trajectory still short of the target after its duration"
                                         " times this is stopped and the transit handed to the VLA", low=1.0,
                                         high=5.0)
    latency_hiding: bool = params.param(True, "request a skill's first chunk, for an observation at the arrival,"
                                        " while the planner trajectory still has the measured VLA latency to go"
                                        " (stand-in, single, 0.25 s, 10 episodes each: median 12.58 -> 12.43 s;"
                                        " README, Benchmarks)")
    timeout_s: float = params.param(90.0, "episode timeout [s] (the paper's real-world single-object timeout)",
                                    low=1.0, high=3600.0)
    success_settle_s: float = params.param(0.0, "success must hold this long before the episode ends [s]",
                                           low=0.0, high=10.0)
    metrics_rate_hz: float = params.param(1.0, "/skipvla/metrics publish rate during an episode [Hz]",
                                          low=0.1, high=50.0)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


class Arbiter(Node):
    def __init__(self):
        super().__init__("arbiter")
        self.p = params.declare(self, ArbiterParams)
        if self.p.gripper_close_below >= self.p.gripper_open_above:
            raise ValueError("gripper_close_below must be < gripper_open_above")
        limits = robot_model.joint_limits(self.p.limit_overrides())
        self.arm_limits = limits.subset(robot_model.ARM_JOINTS)
        self.grip_limits = limits.subset((robot_model.GRIPPER_JOINT,))
        self.kinematics = Kinematics()
        self.lock = threading.RLock()
        self.ids = itertools.count(1)
        self.mode = IDLE
        self.episode: Episode | None = None
        self.episodes = 0
        self.q: np.ndarray | None = None
        self.q_stamp = 0.0          # when the last joint state was measured: its header stamp, at most its receipt
        self.q_received = 0.0
        self.grip_command: tuple[float, np.ndarray, np.ndarray] | None = None  # last sent: (start, times, openings)
        self.speed = 0.0            # fastest arm joint [rad/s], from the last two joint states
        self.settle_since: float | None = None   # VLA mode: waiting for the arm to settle before a request
        self.success = False
        self.success_since: float | None = None
        self.objects: MarkerArray | None = None
        self.boxes: MarkerArray | None = None
        self.indicator: ind.Indicator | None = None
        # planner mode
        self.plan_id: str | None = None
        self.plan_sent = 0.0
        self.plan_end: float | None = None
        self.plan_duration = 0.0
        self.target: np.ndarray | None = None
        # vla mode
        self.chunk_id: str | None = None
        self.chunk_sent = 0.0
        self.chunk_retry = 0
        self.next_chunk_at = 0.0
        self.chunk_error: str | None = None  # why the outstanding request failed (the VLA's error status)
        self.early_chunk: JointTrajectory | None = None  # latency hiding: the chunk that came in planner mode
        self.vla_latency_s = 0.0
        # safety
        self.js_stamp = 0.0                    # header stamp of the last accepted joint state
        self.last_tick = 0.0
        self.stale_deferred = False
        self.fault_cause: str | None = None    # "joint_states" | "vla" while the mode is fault
        self.fault_from = PLANNER              # the activity a cleared fault resumes
        self.fault_since = 0.0
        self.estopped = False
        self.estops = 0
        self.pending: tuple[str, float] | None = None  # a task that came before the first joint state, and when
        self.last_task: tuple[int, str] | None = None  # (source timestamp, text) of the last task publication
        self.estop_hold_ms: float | None = None  # e-stop message published -> hold published, last e-stop
        self.rejected: Counter = Counter()
        self.last_rejection = ""
        self._reported = 0

        self.mode_pub = self.create_publisher(String, topics.MODE, topics.qos("latched"))
        self.metrics_pub = self.create_publisher(DiagnosticArray, topics.METRICS, topics.qos("events"))
        self.arm_pub = self.create_publisher(JointTrajectory, topics.ARM_COMMAND, topics.qos("state"))
        self.grip_pub = self.create_publisher(JointTrajectory, topics.GRIPPER_COMMAND, topics.qos("state"))
        self.plan_req_pub = self.create_publisher(Header, topics.PLANNER_REQUEST, topics.qos("events"))
        self.vla_req_pub = self.create_publisher(Header, topics.VLA_REQUEST, topics.qos("events"))
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_joint_state, topics.qos("state"))
        self.create_subscription(JointTrajectory, topics.PLANNER_TRAJECTORY, self._on_plan, topics.qos("events"))
        self.create_subscription(DiagnosticStatus, topics.PLANNER_STATUS, self._on_plan_status,
                                 topics.qos("events"))
        self.create_subscription(JointTrajectory, topics.VLA_ACTION_CHUNK, self._on_chunk, topics.qos("events"))
        self.create_subscription(DiagnosticStatus, topics.VLA_STATUS, self._on_vla_status, topics.qos("events"))
        self.create_subscription(String, topics.TASK, self._on_task, topics.qos("latched"))
        self.create_subscription(Bool, topics.SIM_TASK_SUCCESS, self._on_success, topics.qos("latched"))
        # The e-stop on its own node and executor thread: the main executor's dispatch, shared by 100 Hz joint
        # states, the control tick and the planner and VLA traffic, was seen to hold a ready e-stop for 100-800 ms
        # on a loaded 2-core machine; a thread that waits on nothing else wakes within milliseconds.
        # Without the process's global arguments: its `__node:=` remap would name this node after the arbiter.
        self.estop_node = Node(f"{self.get_name()}_estop", namespace=self.get_namespace(), use_global_arguments=False)
        self.estop_node.create_subscription(Bool, topics.ESTOP, self._on_estop, topics.qos("events"))
        self.estop_executor = SingleThreadedExecutor()
        self.estop_executor.add_node(self.estop_node)
        rosnode.start_thread(self.estop_executor.spin, "estop")   # ends quietly at shutdown
        sys.setswitchinterval(0.001)  # a woken e-stop thread gets the GIL within 1 ms, not Python's default 5
        if self.p.mode == "height":
            source = topics.SIM_OBJECTS if self.p.height_source == "sim_objects" else topics.BOXES
            self.create_subscription(MarkerArray, source, self._on_objects, topics.qos("latched"))
        self.create_service(Trigger, topics.EPISODE_START, self._on_start)
        self.create_service(SetBool, topics.EPISODE_END, self._on_end)
        self.create_service(Trigger, topics.ESTOP_RESET, self._on_estop_reset)
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        self.create_timer(1.0 / self.p.control_rate_hz, self._tick)
        self.create_timer(1.0 / self.p.metrics_rate_hz, self._publish_metrics)
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        self._set_mode(IDLE, "started")
        self.get_logger().info(f"arbiter up: mode {self.p.mode!r}, eps_d {self.p.eps_d * 1000:.0f} mm, control"
                               f" {self.p.control_rate_hz:.0f} Hz, {self.p.n_action_steps} actions per chunk")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ---- inputs ----
    def _reject(self, kind: str, reason: str) -> None:
        """Bad input: logged with the reason, counted per kind on /diagnostics; nothing else happens."""
        with self.lock:
            self.rejected[kind] += 1
            self.last_rejection = f"{kind}: {reason}"
        self.get_logger().warn(f"ignored {kind}: {reason}", throttle_duration_sec=1.0)

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = conversions.joint_positions(msg, robot_model.ALL_JOINTS)
        except conversions.ConversionError as exc:
            self._reject("joint_state", str(exc))
            return
        stamp = conversions.from_time(msg.header.stamp)
        with self.lock:
            # Older than the last one: out of order (a jump back of more than a second is a restarted source).
            if 0.0 < stamp < self.js_stamp and self.js_stamp - stamp < 1.0:
                self._reject("joint_state_out_of_order", f"stamp {stamp:.3f} before the last {self.js_stamp:.3f}")
                return
            # The driver's velocities where it gives them (encoder noise makes differences of positions
            # 10 ms apart a poor measure of rest), else the difference from the last state.
            velocity = np.asarray(msg.velocity, dtype=float)
            if len(velocity) == len(msg.name) and np.all(np.isfinite(velocity)):
                named = dict(zip(msg.name, velocity))
                self.speed = max(abs(named[n]) for n in robot_model.ARM_JOINTS)
            elif self.q is not None and stamp - self.js_stamp > 1e-3:
                self.speed = float(np.max(np.abs(q[:6] - self.q[:6]))) / (stamp - self.js_stamp)
            # Freshness from the header stamp (as MoveIt's CurrentStateMonitor), not the receipt: a backlog of
            # states worked off late on a loaded machine (seen: the last states of a killed driver, 0.5 s after)
            # is no evidence of a live driver. A stamp ahead of this clock, or none, counts as the receipt.
            now = self._now()
            self.q, self.q_received, self.js_stamp = q, now, stamp
            self.q_stamp = min(stamp, now) if stamp > 0.0 else now

    def _on_success(self, msg: Bool) -> None:
        with self.lock:
            self.success = bool(msg.data)
            self.success_since = self._now() if msg.data else None

    def _on_objects(self, msg: MarkerArray) -> None:
        with self.lock:
            self.objects = msg

    def _on_task(self, msg: String, info: dict) -> None:
        if not msg.data.strip():
            self._reject("task", "empty task")
            return
        # One publication delivered twice (seen when this node had just started and matched the latched
        # publisher) would abort the episode it started: a task counts once per publication.
        publication = (info["source_timestamp"], msg.data)
        with self.lock:
            if publication == self.last_task:
                self.get_logger().info(f"task {msg.data!r} delivered again (same publication): ignored")
                return
            self.last_task = publication
        self._start_episode(msg.data)

    def _on_start(self, _request, response):
        if not self.p.task:
            response.success, response.message = False, "no task: set the task parameter or publish /skipvla/task"
            return response
        number = self._start_episode(self.p.task)
        if number is None:
            response.success, response.message = False, "e-stopped: call /skipvla/estop/reset first"
        else:
            response.success, response.message = True, f"episode {number}: {self.p.task}"
        return response

    # ---- e-stop ----
    def destroy_node(self) -> None:
        self.estop_executor.shutdown()
        self.estop_node.destroy_node()
        super().destroy_node()

    def _on_estop(self, msg: Bool, info: dict) -> None:
        if msg.data:
            # First of all, before the lock (a tick may hold it): the last joint state is one atomic reference.
            self._hold()
            held_ms = (time.time_ns() - info["source_timestamp"]) * 1e-6
        with self.lock:
            if not msg.data:
                if self.estopped:
                    self.get_logger().info("e-stop released; it stays on until /skipvla/estop/reset")
                return
            if self.estopped:
                return
            self.estopped = True
            self.estops += 1
            self.pending = None
            self.estop_hold_ms = held_ms
            self.get_logger().warn(f"e-stop: hold sent {held_ms:.1f} ms after the e-stop was published")
            self.plan_id = self.chunk_id = None
            self.fault_cause = None
            reason = "e-stop on /skipvla/estop: holding; call /skipvla/estop/reset to clear"
            if self.episode is not None and self.episode.end is None:
                self._finish("estop", reason, mode=ESTOP)
            else:
                self._set_mode(ESTOP, reason)

    def _on_estop_reset(self, _request, response):
        with self.lock:
            if not self.estopped:
                response.success, response.message = False, "not e-stopped"
                return response
            self.estopped = False
            self._set_mode(IDLE, "e-stop reset by the operator")
        response.success, response.message = True, "e-stop cleared; idle"
        return response

    def _on_end(self, request, response):
        with self.lock:
            if self.episode is None or self.episode.end is not None:
                response.success, response.message = False, "no episode running"
                return response
            self._finish("success" if request.data else "failure", "ended by the operator")
        response.success, response.message = True, "episode ended"
        return response

    # ---- episodes ----
    def _start_episode(self, task: str, waited: bool = False) -> int | None:
        """A new episode (its number); None if e-stopped. Before the first /joint_states the task waits (the
        tick starts it once they come, or after ``joint_state_wait_s``, when its first phase faults)."""
        with self.lock:
            if self.estopped:
                self.get_logger().warn(f"task {task!r} refused: e-stopped (call /skipvla/estop/reset)")
                return None
            if self.q is None and not waited:
                self.pending = (task, self._now())
                self.get_logger().info(f"task {task!r}: waiting up to {self.p.joint_state_wait_s:.1f} s for the"
                                       " first /joint_states")
                return self.episodes + 1
            self.pending = None
            if self.episode is not None and self.episode.end is None:
                self._finish("aborted", "a new task arrived")
            self.episodes += 1
            now = self._now()
            self.episode = Episode(self.episodes, task, now, mode=self.mode)
            self.success, self.success_since = False, None
            self.indicator = ind.Indicator(self.p.mode, self.p.eps_d, self.p.gripper_close_below,
                                           self.p.gripper_open_above, self.p.height_threshold)
            self.get_logger().info(f"episode {self.episodes}: {task!r} in {self.p.mode} mode")
            if self.indicator.source == ind.Source.VLA:
                self._enter_vla("vla_only: the VLA drives the whole task")
            else:
                self._enter_planner("episode start (I_0 = 1)")
            return self.episodes

    def _finish(self, result: str, reason: str, mode: str = DONE) -> None:
        ep = self.episode
        now = self._now()
        ep.finish(result, reason, now)
        self.plan_id = self.chunk_id = None
        self.fault_cause = None
        self._hold()
        self._set_mode(mode, f"{result}: {reason}")
        self.get_logger().info(
            f"episode {ep.number} {result} ({reason}) in {now - ep.start:.2f} s: {ep.chunk_queries} chunk +"
            f" {ep.feature_queries} features queries, {ep.planner_calls} plans ({ep.planner_fallbacks} fell back),"
            f" planner share {ep.planner_share(now):.2f}")
        self._publish_metrics()

    # ---- modes ----
    def _set_mode(self, mode: str, reason: str) -> None:
        if self.episode is not None:
            self.episode.switch(mode, reason, self._now())
        self.get_logger().info(f"mode {self.mode} -> {mode}: {reason}")
        self.mode = mode
        self.mode_pub.publish(String(data=mode))

    def _enter_planner(self, reason: str) -> None:
        self.chunk_id, self.settle_since = None, None
        self._hold_arm()
        self._set_mode(PLANNER, reason)
        self.target, self.plan_end = None, None
        self.plan_id = f"plan-{self.episode.number}-{next(self.ids)}"
        self.plan_sent = self._now()
        self.episode.planner_calls += 1
        self.plan_req_pub.publish(Header(stamp=self.get_clock().now().to_msg(), frame_id=self.plan_id))

    def _enter_vla(self, reason: str, fallback: bool = False) -> None:
        """To VLA mode; the chunk is asked for once the arm has settled (the indicator switches within eps_d
        of the planner trajectory's end, which still runs; see _tick_vla)."""
        self.plan_id = None
        if fallback:
            self.episode.planner_fallbacks += 1
            self.indicator.force(ind.Source.VLA)
        self._set_mode(VLA, reason)
        early, self.early_chunk = self.early_chunk, None
        if early is not None and early.header.frame_id == self.chunk_id:
            self._execute_chunk(early)
        elif self.chunk_id is None:
            self.next_chunk_at = self._now()

    def _request_chunk(self, not_before: float | None = None) -> None:
        """Ask for a chunk; ``header.stamp`` is the earliest observation time the VLA may use (zero: any)."""
        self.chunk_id = f"chunk-{self.episode.number}-{next(self.ids)}"
        self.chunk_sent = self._now()
        self.episode.chunk_queries += 1
        header = Header(frame_id=self.chunk_id)
        if not_before is not None:
            header.stamp = conversions.to_time(not_before)
        self.vla_req_pub.publish(header)

    # ---- planner results ----
    def _on_plan_status(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            if self.episode is not None and "total_ms" in values:
                try:
                    self.episode.planner_compute_ms += float(values["total_ms"])
                except ValueError:
                    self._reject("planner_status", f"total_ms {values['total_ms']!r} is not a number")
            if msg.name != self.plan_id or self.mode != PLANNER:
                return
            result = values.get("result", "")
            if result in PLANNER_FAILURES or msg.level == DiagnosticStatus.ERROR:
                self._enter_vla(f"planner {result or 'error'}: {msg.message}; the VLA takes this transit",
                                fallback=True)

    def _on_plan(self, msg: JointTrajectory) -> None:
        with self.lock:
            if msg.header.frame_id != self.plan_id or self.mode != PLANNER or self.q is None:
                return
            try:
                times, positions, velocities = conversions.trajectory_arrays(msg)
                positions = self._validate(self.arm_limits, msg.joint_names, times, positions, self.q[:6],
                                           velocities)
                q_goal = self.q[:6].copy()
                q_goal[self.arm_limits.index(list(msg.joint_names))] = positions[-1]
            except (traj.TrajectoryRejected, conversions.ConversionError, IndexError, ValueError) as exc:
                self._reject("plan", str(exc))
                self._enter_vla(f"planner trajectory rejected: {exc}; the VLA takes this transit", fallback=True)
                return
            self.target = self.kinematics.fk(q_goal)[0]
            self.plan_duration = float(times[-1])
            self.plan_end = self._now() + self.plan_duration
            forward = conversions.trajectory_msg(msg.joint_names, times, positions, velocities)
            self.arm_pub.publish(forward)
            self.get_logger().info(f"{self.plan_id}: forwarding a {self.plan_duration:.2f} s trajectory to the"
                                   f" hover pose {np.round(self.target, 3).tolist()}")

    # ---- VLA results ----
    def _on_vla_status(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            ep = self.episode
            if ep is None or ep.end is not None or msg.level != DiagnosticStatus.OK:
                if msg.hardware_id == self.chunk_id and msg.level != DiagnosticStatus.OK:
                    self.get_logger().warn(f"VLA request {msg.hardware_id}: {msg.message}")
                    self.chunk_error = msg.message or "VLA error status"
                return
            if values.get("kind") == "features":
                ep.feature_queries += 1
            try:
                ep.vla_compute_s += float(values.get("compute_ms", 0.0)) / 1e3
                ep.vla_wait_s += float(values.get("emulated_wait_ms", 0.0)) / 1e3
            except ValueError:
                self._reject("vla_status", f"compute_ms / emulated_wait_ms not numbers in {values}")

    def _on_chunk(self, msg: JointTrajectory) -> None:
        with self.lock:
            probing = self.mode == FAULT and self.fault_cause == "vla"
            if msg.header.frame_id != self.chunk_id or self.q is None:
                return
            self.vla_latency_s = self._now() - self.chunk_sent
            if self.episode is not None and self.episode.end is None:
                self.episode.chunk_latency_s += self.vla_latency_s
                self.episode.chunks_received += 1
            if self.mode == PLANNER:  # latency hiding: asked for before the arrival, executed on it (_enter_vla)
                self.early_chunk = msg
            elif self.mode == VLA or probing:
                self._execute_chunk(msg, probing)

    def _execute_chunk(self, msg: JointTrajectory, probing: bool = False) -> None:
        """The requested chunk, validated: its first ``n_action_steps`` actions to the controllers."""
        now = self._now()
        try:
            if not 0 < len(msg.points) <= MAX_CHUNK_POINTS:
                raise conversions.ConversionError(f"{len(msg.points)} points: 1 to {MAX_CHUNK_POINTS} expected")
            times, positions, _ = conversions.trajectory_arrays(msg)
            names = list(msg.joint_names)
            if set(names) != set(robot_model.ALL_JOINTS):
                raise conversions.ConversionError(f"chunk joints {names}, expected {list(robot_model.ALL_JOINTS)}")
            actions = np.asarray(positions, dtype=float)[: self.p.n_action_steps]
            actions = actions[:, [names.index(n) for n in robot_model.ALL_JOINTS]]
            steps = (np.arange(len(actions)) + 1) / self.p.control_rate_hz
            arm = self._validate(self.arm_limits, robot_model.ARM_JOINTS, steps, actions[:, :6], self.q[:6])
            # The gripper part is rate-limited from the measured opening, not rejected for its speed: a VLA
            # may step it (open / close), and a gripper squeezing a block drifts between the observation and
            # now while its fingers meet the block; the drivers take it from where the fingers are.
            max_step = GRIPPER_RATE_MARGIN * self.grip_limits.velocity / self.p.control_rate_hz
            grip = self._validate(self.grip_limits, (robot_model.GRIPPER_JOINT,), steps,
                                  traj.rate_limit(self.q[6:], actions[:, 6:], max_step), self.q[6:])
        except traj.TrajectoryRejected as exc:
            self._hold()
            if exc.kind != "start":
                self._chunk_rejected(exc)
                return
            # Sound in itself, but it starts where the arm was when the observation was taken, not where it
            # is: the arm is stopped and a new chunk requested (no VLA failure: not counted towards a fault).
            self._reject("chunk_start", f"{self.chunk_id}: {exc}")
            self.episode.chunks_out_of_reach += 1
            self.chunk_id, self.chunk_error = None, None
            self.next_chunk_at = now
            return
        except (conversions.ConversionError, ValueError, IndexError) as exc:
            self._hold()
            self._chunk_rejected(exc)
            return
        self.chunk_id = None
        self.chunk_retry = 0
        if probing:
            self._resume("the VLA answered again", have_chunk=True)
        self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, steps, arm))
        self._command_gripper(now, steps, grip)
        self.next_chunk_at = now + len(actions) / self.p.control_rate_hz

    def _chunk_rejected(self, exc: Exception) -> None:
        """A malformed chunk: a failed request (the tick retries, then faults)."""
        self._reject("chunk", f"{self.chunk_id}: {exc}")
        self.chunk_error = f"chunk rejected: {exc}"

    def _validate(self, limits: traj.JointLimits, names, times, positions, start, velocities=None) -> np.ndarray:
        """Never forward what a driver must reject: names, NaN, limits, velocities between the points, and from
        ``start`` (where the controller's joints are now, in ``limits`` order) to the first point; the last is
        TrajectoryRejected of kind ``start``. Returns the positions [P, len(names)] clipped into the limits (a
        reading may sit a hair outside)."""
        index = limits.index(list(names))
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 2 or positions.shape[0] == 0 or positions.shape[1] != len(index):
            raise traj.TrajectoryRejected(f"positions of shape {list(positions.shape)} for {len(index)} joints",
                                          "size")
        own = np.array(start, dtype=float)
        own[index] = positions[0]
        traj.build(limits, own, 0.0, names, times, positions, velocities)   # the points among themselves
        try:
            checked = traj.build(limits, start, 0.0, names, times, positions, velocities)
        except traj.TrajectoryRejected as exc:
            raise traj.TrajectoryRejected(f"first point out of reach from the measured joints: {exc}", "start") \
                from None
        return checked.positions[1:][:, index]

    # ---- the control loop: Eq. 10 at the control rate ----
    def _tick(self) -> None:
        with self.lock:
            if self.pending is not None and (self.q is not None
                                             or self._now() - self.pending[1] > self.p.joint_state_wait_s):
                self._start_episode(self.pending[0], waited=True)
            ep = self.episode
            if ep is None or ep.end is not None or self.estopped:
                return
            now = self._now()
            if self.success and now - (self.success_since or now) >= self.p.success_settle_s:
                self._finish("success", "/sim/task_success")
                return
            if now - ep.start > self.p.timeout_s:
                self._finish("timeout", f"no success within {self.p.timeout_s:.0f} s")
                return
            # A tick late by more than a period means this process was not running (a loaded machine): the joint
            # states waiting in its queue are no evidence of a silent driver, so the next tick decides (once).
            starved = now - self.last_tick > 2.0 / self.p.control_rate_hz
            self.last_tick = now
            age = now - self.q_stamp
            old = age > self.p.joint_state_timeout_s
            defer = old and starved and not self.stale_deferred
            self.stale_deferred = defer
            stale = self.q is None or (old and not defer)
            if stale and self.fault_cause != "joint_states":
                self._fault("joint_states", "no /joint_states received" if self.q is None else
                            self._stale_reason(age, now - self.q_received))
            if self.mode == FAULT:
                self._tick_fault(now)
                return
            ee = self.kinematics.fk(self.q[:6])[0]
            switch = self.indicator.update(ee, self.target if self.mode == PLANNER else None, float(self.q[6]),
                                           self._object_positions())
            if self.mode == PLANNER:
                self._tick_planner(now, switch)
            elif self.mode == VLA:
                self._tick_vla(now, switch)

    def _stale_reason(self, age: float, received_age: float) -> str:
        reason = (f"/joint_states stale: the newest measured {age * 1000:.0f} ms ago (joint_state_timeout_s"
                  f" {self.p.joint_state_timeout_s:.2f})")
        if age - received_age > self.p.joint_state_timeout_s / 2:
            reason += (f", though received {received_age * 1000:.0f} ms ago: delivered late, or the driver's"
                       " clock is behind this one (sync the clocks of a driver on another machine)")
        return reason

    def _tick_planner(self, now: float, switch: ind.Switch | None) -> None:
        if switch is not None and switch.source == ind.Source.VLA:
            self._enter_vla(switch.reason)
            return
        if self.plan_end is None:
            if now - self.plan_sent > self.p.planner_timeout_s:
                self._enter_vla(f"planner did not answer within {self.p.planner_timeout_s:.1f} s; the VLA takes"
                                " this transit", fallback=True)
            return
        if self.p.latency_hiding and self.chunk_id is None and self.plan_end - now < self.vla_latency_s:
            # For an observation at the arrival: one of the arm still in transit would start the chunk where
            # the arm no longer is (the start check rejects it). The request waits at the VLA instead.
            self._request_chunk(not_before=self.plan_end)
        overdue = now - (self.plan_end - self.plan_duration) > self.plan_duration * self.p.duration_scale
        if overdue:
            distance = np.linalg.norm(self.kinematics.fk(self.q[:6])[0] - self.target)
            self._hold_arm()
            self._enter_vla(f"trajectory ran past {self.p.duration_scale:.1f}x its duration"
                            f" {distance * 1000:.0f} mm short of the target; stopped, the VLA takes over",
                            fallback=True)

    def _tick_vla(self, now: float, switch: ind.Switch | None) -> None:
        if switch is not None and switch.source == ind.Source.PLANNER:
            self._enter_planner(switch.reason)
            return
        if self.chunk_id is None:
            # Stop and go: the next chunk is asked for once the arm has settled where the last one left it,
            # from an observation taken then (one of the arm still moving starts the chunk behind it).
            if self.settle_since is None and now >= self.next_chunk_at:
                self.settle_since = now
            if self.settle_since is not None and (self.speed <= self.p.settle_speed
                                                  or now - self.settle_since >= self.p.settle_timeout_s):
                self.settle_since = None
                self._request_chunk(not_before=now)
            return
        failure = self._chunk_failure(now)
        if failure is None:
            return
        self.chunk_id, self.chunk_error = None, None
        self._hold()
        if self.chunk_retry >= self.p.chunk_retries:
            self._fault("vla", f"VLA: {failure}, after {self.chunk_retry + 1} requests")
            self.next_chunk_at = now + self.p.fault_probe_period_s
            return
        self.chunk_retry += 1
        self.get_logger().warn(f"VLA: {failure}; holding, retry {self.chunk_retry}/{self.p.chunk_retries} in"
                               f" {self.p.chunk_retry_delay_s:.2f} s")
        self.next_chunk_at = now + self.p.chunk_retry_delay_s

    def _chunk_failure(self, now: float) -> str | None:
        """Why the outstanding chunk request failed (an error status, a rejected chunk, the timeout), or None."""
        if self.chunk_error:
            return self.chunk_error
        if now - self.chunk_sent > self.p.chunk_timeout_s:
            return f"no chunk within {self.p.chunk_timeout_s:.1f} s"
        return None

    # ---- faults: hold, then resume once the cause has cleared ----
    def _fault(self, cause: str, reason: str) -> None:
        now = self._now()
        if self.mode != FAULT:
            self.fault_from, self.fault_since = self.mode, now
            self.episode.faults += 1
        self.fault_cause = cause
        self.episode.last_fault = reason
        self.plan_id, self.target, self.plan_end = None, None, None
        if cause != "vla":
            self.chunk_id = None
        self._hold()
        self._set_mode(FAULT, reason)

    def _tick_fault(self, now: float) -> None:
        if now - self.fault_since > self.p.fault_timeout_s:
            self._finish("fault", f"{self.episode.last_fault}; not cleared within {self.p.fault_timeout_s:.0f} s")
            return
        if self.fault_cause == "joint_states":
            if now - self.q_stamp <= self.p.joint_state_timeout_s:
                self._resume("/joint_states fresh again")
            return
        # VLA: one probe request at a time; a valid chunk answering it resumes (see _on_chunk).
        if self.chunk_id is None:
            if now >= self.next_chunk_at:
                self._request_chunk()
        elif self._chunk_failure(now) is not None:
            self.chunk_id, self.chunk_error = None, None
            self.next_chunk_at = now + self.p.fault_probe_period_s

    def _resume(self, reason: str, have_chunk: bool = False) -> None:
        """Back to the activity the fault interrupted, from where the arm is now (``have_chunk``: a probe's
        chunk is about to be executed)."""
        self.episode.recoveries += 1
        self.fault_cause = None
        self.chunk_retry = 0
        self.indicator.resync()
        reason = f"fault cleared ({reason}) after {self._now() - self.fault_since:.1f} s; resuming {self.fault_from}"
        if self.fault_from == PLANNER:
            self._enter_planner(reason)
        elif have_chunk:
            self._set_mode(VLA, reason)
        else:
            self._enter_vla(reason)

    def _object_positions(self) -> dict[str, tuple[float, float, float]] | None:
        """The height ablation's objects (not the sim's container box), by marker namespace and id."""
        if self.p.mode != "height" or self.objects is None:
            return None
        return {f"{m.ns}/{m.id}": (m.pose.position.x, m.pose.position.y, m.pose.position.z)
                for m in self.objects.markers if m.type == m.CUBE and m.text != "box" and m.ns != "box_label"}

    # ---- commands ----
    def _hold(self) -> None:
        """Hold the arm, and the gripper where it is; a gripper squeezing an object (its set-point below
        the measured opening) keeps its set-point, so that a grasped block does not slip out."""
        self._hold_arm()
        if self.q is not None:
            now = self._now()
            opening = float(self.q[6])
            if self.grip_command is not None:
                start, times, openings = self.grip_command
                opening = min(opening, float(np.interp(now - start, times, openings)))
            self._command_gripper(now, [HOLD_S], self.grip_limits.clip(np.array([[opening]])), [[0.0]])

    def _command_gripper(self, now: float, times, openings, velocities=None) -> None:
        openings = np.asarray(openings, dtype=float)
        self.grip_pub.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), times, openings, velocities))
        self.grip_command = (now, np.asarray(times, dtype=float), openings[:, 0])

    def _hold_arm(self) -> None:
        """Stay where the joints are, at zero velocity (clipped into the limits: a reading may sit a hair
        outside)."""
        if self.q is not None:
            self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, [HOLD_S],
                                                            [self.arm_limits.clip(self.q[:6])], [np.zeros(6)]))

    # ---- metrics ----
    def _publish_metrics(self) -> None:
        with self.lock:
            ep = self.episode
            if ep is None:
                return
            values = {**ep.metrics(self._now()), "indicator": self.p.mode, "vla_latency_last_s": self.vla_latency_s}
        level = DiagnosticStatus.ERROR if self.mode in (FAULT, ESTOP) else DiagnosticStatus.OK
        status = DiagnosticStatus(level=level, name="skipvla: episode", message=values["result"], hardware_id="arbiter",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.metrics_pub.publish(array)

    def _publish_diagnostics(self) -> None:
        with self.lock:
            total = sum(self.rejected.values())
            values = {"mode": self.mode, "estop": self.estopped, "estops": self.estops,
                      "estop_hold_ms": "" if self.estop_hold_ms is None else f"{self.estop_hold_ms:.1f}",
                      "fault_cause": self.fault_cause or "",
                      "joint_state_age_ms": f"{(self._now() - self.q_stamp) * 1e3:.1f}" if self.q is not None else "",
                      "episodes": self.episodes, "rejected_total": total,
                      **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())},
                      "last_rejection": self.last_rejection}
            if self.mode in (FAULT, ESTOP):
                level, message = DiagnosticStatus.ERROR, self.mode
            elif total > self._reported:  # bad input this period
                level, message = DiagnosticStatus.WARN, f"{total - self._reported} inputs ignored"
            else:
                level, message = DiagnosticStatus.OK, self.mode
            self._reported = total
        status = DiagnosticStatus(level=level, name="arbiter", message=message, hardware_id="arbiter",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)


def main(args=None) -> int:
    # One executor thread (rclpy's multi-threaded executor cost half as much CPU again at 100 Hz joint states);
    # the e-stop has its own.
    return rosnode.run(Arbiter, "arbiter", args)


if __name__ == "__main__":
    sys.exit(main())
