"""``arbiter``: the SkipVLA indicator (Eq. 10) driving the arm, and the episode bookkeeping.

Planner mode (I = 1): request a plan on ``/skipvla/planner/request``, forward the planner's trajectory to
the arm controller, and switch to VLA mode once the end-effector (forward kinematics of ``/joint_states``)
is within ``eps_d`` of the target (the hover pose: the forward kinematics of the trajectory's last point).
VLA mode (I = 0): request action chunks on ``/skipvla/vla/request`` and execute ``n_action_steps`` of each
at the control rate (arm part to the arm controller, gripper part to the gripper controller), asking for
the next chunk after them; a gripper toggle (with hysteresis) switches back to planner mode. Fallback
(beyond the paper): a planner that reports no target, an IK or planning failure, or does not answer in
time hands that transit to the VLA, which is counted; the arbiter never stalls.

Episodes start on a task (``/skipvla/task``, or the ``task`` parameter with ``/skipvla/episode/start``) and
end with ``/sim/task_success`` (where it exists), the operator's ``/skipvla/episode/end`` (SetBool: the
success), or the timeout. ``/skipvla/mode`` (latched) says idle | planner | vla | done | fault; every switch
is logged with its reason; ``/skipvla/metrics`` carries the episode's counts and times, units in the keys.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass, field

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Header, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, topics
from skipvla_ros.core import indicator as ind
from skipvla_ros.core import robot_model
from skipvla_ros.core import trajectory as traj
from skipvla_ros.core.kinematics import Kinematics

IDLE, PLANNER, VLA, DONE, FAULT = "idle", "planner", "vla", "done", "fault"
PLANNER_FAILURES = ("no_target", "ik_failure", "planning_failure", "invalid_start")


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
    planner_timeout_s: float = params.param(5.0, "a plan that has not arrived by then falls back to the VLA [s]",
                                            low=0.1, high=120.0)
    duration_scale: float = params.param(1.2, "a planner trajectory still short of the target after its duration"
                                         " times this is stopped and the transit handed to the VLA", low=1.0,
                                         high=5.0)
    latency_hiding: bool = params.param(False, "request the first chunk while the planner trajectory still has"
                                        " the measured VLA latency to go")
    timeout_s: float = params.param(90.0, "episode timeout [s] (the paper's real-world single-object timeout)",
                                    low=1.0, high=3600.0)
    success_settle_s: float = params.param(0.0, "success must hold this long before the episode ends [s]",
                                           low=0.0, high=10.0)
    metrics_rate_hz: float = params.param(1.0, "/skipvla/metrics publish rate during an episode [Hz]",
                                          low=0.1, high=50.0)


@dataclass
class Episode:
    number: int
    task: str
    start: float
    mode_since: float
    time_in: dict = field(default_factory=lambda: {PLANNER: 0.0, VLA: 0.0})
    chunk_queries: int = 0
    feature_queries: int = 0
    planner_calls: int = 0
    planner_fallbacks: int = 0
    switches: int = 0
    vla_compute_s: float = 0.0
    vla_wait_s: float = 0.0
    planner_compute_ms: float = 0.0
    last_switch: str = ""
    result: str = "running"
    end: float | None = None


def _kv(values: dict) -> list[KeyValue]:
    return [KeyValue(key=k, value=f"{v:.3f}" if isinstance(v, float) else str(v)) for k, v in values.items()]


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
        self.q_stamp = 0.0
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
        self.vla_latency_s = 0.0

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
        if self.p.mode == "height":
            source = topics.SIM_OBJECTS if self.p.height_source == "sim_objects" else topics.BOXES
            self.create_subscription(MarkerArray, source, self._on_objects, topics.qos("latched"))
        self.create_service(Trigger, topics.EPISODE_START, self._on_start)
        self.create_service(SetBool, topics.EPISODE_END, self._on_end)
        self.create_timer(1.0 / self.p.control_rate_hz, self._tick)
        self.create_timer(1.0 / self.p.metrics_rate_hz, self._publish_metrics)
        self._set_mode(IDLE, "started")
        self.get_logger().info(f"arbiter up: mode {self.p.mode!r}, eps_d {self.p.eps_d * 1000:.0f} mm, control"
                               f" {self.p.control_rate_hz:.0f} Hz, {self.p.n_action_steps} actions per chunk")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ---- inputs ----
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = conversions.joint_positions(msg, robot_model.ALL_JOINTS)
        except conversions.ConversionError as exc:
            self.get_logger().error(f"ignored joint state: {exc}", throttle_duration_sec=5.0)
            return
        with self.lock:
            self.q, self.q_stamp = q, self._now()

    def _on_success(self, msg: Bool) -> None:
        with self.lock:
            self.success = bool(msg.data)
            self.success_since = self._now() if msg.data else None

    def _on_objects(self, msg: MarkerArray) -> None:
        with self.lock:
            self.objects = msg

    def _on_task(self, msg: String) -> None:
        if msg.data:
            self._start_episode(msg.data)

    def _on_start(self, _request, response):
        if not self.p.task:
            response.success, response.message = False, "no task: set the task parameter or publish /skipvla/task"
            return response
        number = self._start_episode(self.p.task)
        response.success, response.message = True, f"episode {number}: {self.p.task}"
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
    def _start_episode(self, task: str) -> int:
        with self.lock:
            self.episodes += 1
            now = self._now()
            self.episode = Episode(self.episodes, task, now, now)
            self.success, self.success_since = False, None
            self.indicator = ind.Indicator(self.p.mode, self.p.eps_d, self.p.gripper_close_below,
                                           self.p.gripper_open_above, self.p.height_threshold)
            self.get_logger().info(f"episode {self.episodes}: {task!r} in {self.p.mode} mode")
            if self.indicator.source == ind.Source.VLA:
                self._enter_vla("vla_only: the VLA drives the whole task")
            else:
                self._enter_planner("episode start (I_0 = 1)")
            return self.episodes

    def _finish(self, result: str, reason: str) -> None:
        ep = self.episode
        now = self._now()
        self._account(now)
        ep.result, ep.end = result, now
        self.plan_id = self.chunk_id = None
        self._hold()
        self._set_mode(DONE, f"{result}: {reason}")
        self.get_logger().info(
            f"episode {ep.number} {result} ({reason}) in {now - ep.start:.2f} s: {ep.chunk_queries} chunk +"
            f" {ep.feature_queries} features queries, {ep.planner_calls} plans ({ep.planner_fallbacks} fell back),"
            f" planner share {self._planner_share(ep, now):.2f}")
        self._publish_metrics()

    # ---- modes ----
    def _set_mode(self, mode: str, reason: str) -> None:
        if self.episode is not None and mode != self.mode:
            self._account(self._now())
            if mode in (PLANNER, VLA) and self.mode in (PLANNER, VLA):
                self.episode.switches += 1
            self.episode.last_switch = f"{self.mode} -> {mode}: {reason}"
        self.get_logger().info(f"mode {self.mode} -> {mode}: {reason}")
        self.mode = mode
        self.mode_pub.publish(String(data=mode))

    def _account(self, now: float) -> None:
        ep = self.episode
        if ep is not None and ep.end is None:
            if self.mode in ep.time_in:
                ep.time_in[self.mode] += now - ep.mode_since
            ep.mode_since = now

    def _enter_planner(self, reason: str) -> None:
        self.chunk_id = None
        self._hold_arm()
        self._set_mode(PLANNER, reason)
        self.target, self.plan_end = None, None
        self.plan_id = f"plan-{self.episode.number}-{next(self.ids)}"
        self.plan_sent = self._now()
        self.episode.planner_calls += 1
        self.plan_req_pub.publish(Header(stamp=self.get_clock().now().to_msg(), frame_id=self.plan_id))

    def _enter_vla(self, reason: str, fallback: bool = False) -> None:
        self.plan_id = None
        if fallback:
            self.episode.planner_fallbacks += 1
            self.indicator.force(ind.Source.VLA)
        self._set_mode(VLA, reason)
        if self.chunk_id is None:
            self._request_chunk()

    def _request_chunk(self) -> None:
        self.chunk_id = f"chunk-{self.episode.number}-{next(self.ids)}"
        self.chunk_sent = self._now()
        self.episode.chunk_queries += 1
        self.vla_req_pub.publish(Header(stamp=self.get_clock().now().to_msg(), frame_id=self.chunk_id))

    # ---- planner results ----
    def _on_plan_status(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            if self.episode is not None and "total_ms" in values:
                try:
                    self.episode.planner_compute_ms += float(values["total_ms"])
                except ValueError:
                    pass
            if msg.name != self.plan_id or self.mode != PLANNER:
                return
            result = values.get("result", "")
            if result in PLANNER_FAILURES or msg.level == DiagnosticStatus.ERROR:
                self._enter_vla(f"planner {result or 'error'}: {msg.message}; the VLA takes this transit",
                                fallback=True)

    def _on_plan(self, msg: JointTrajectory) -> None:
        with self.lock:
            if msg.header.frame_id != self.plan_id or self.mode != PLANNER:
                return
            try:
                times, positions, velocities = conversions.trajectory_arrays(msg)
                index = self.arm_limits.index(list(msg.joint_names))
                last = np.asarray(positions[-1], dtype=float)
                q_goal = np.empty(6)
                q_goal[index] = last
                self._validate(self.arm_limits, msg.joint_names, times, positions)
            except (traj.TrajectoryRejected, conversions.ConversionError, IndexError, ValueError) as exc:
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
                return
            if values.get("kind") == "features":
                ep.feature_queries += 1
            try:
                ep.vla_compute_s += float(values.get("compute_ms", 0.0)) / 1e3
                ep.vla_wait_s += float(values.get("emulated_wait_ms", 0.0)) / 1e3
            except ValueError:
                pass

    def _on_chunk(self, msg: JointTrajectory) -> None:
        with self.lock:
            if msg.header.frame_id != self.chunk_id or self.mode != VLA:
                return
            now = self._now()
            self.vla_latency_s = now - self.chunk_sent
            try:
                times, positions, _ = conversions.trajectory_arrays(msg)
                names = list(msg.joint_names)
                if set(names) != set(robot_model.ALL_JOINTS):
                    raise conversions.ConversionError(f"chunk joints {names}, expected {list(robot_model.ALL_JOINTS)}")
                actions = np.asarray(positions, dtype=float)[: self.p.n_action_steps]
                actions = actions[:, [names.index(n) for n in robot_model.ALL_JOINTS]]
                steps = (np.arange(len(actions)) + 1) / self.p.control_rate_hz
                self._validate(self.arm_limits, robot_model.ARM_JOINTS, steps, actions[:, :6])
                self._validate(self.grip_limits, (robot_model.GRIPPER_JOINT,), steps, actions[:, 6:])
            except (traj.TrajectoryRejected, conversions.ConversionError, ValueError) as exc:
                self.get_logger().error(f"{self.chunk_id}: chunk rejected, holding: {exc}")
                self._hold()
                self.chunk_id = None
                self.next_chunk_at = now
                return
            self.chunk_id = None
            self.chunk_retry = 0
            self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, steps, actions[:, :6]))
            self.grip_pub.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), steps, actions[:, 6:]))
            self.next_chunk_at = now + len(actions) / self.p.control_rate_hz

    def _validate(self, limits: traj.JointLimits, names, times, positions) -> None:
        """Never forward what a driver must reject: names, NaN, limits, velocities between the points
        (the first segment is checked by the driver against its set-point)."""
        positions = np.asarray(positions, dtype=float)
        first = np.zeros(len(limits.names))
        first[limits.index(list(names))] = positions[0]
        traj.build(limits, first, 0.0, names, times, positions)

    # ---- the control loop: Eq. 10 at the control rate ----
    def _tick(self) -> None:
        with self.lock:
            ep = self.episode
            if ep is None or ep.end is not None or self.q is None:
                return
            now = self._now()
            if self.success and now - (self.success_since or now) >= self.p.success_settle_s:
                self._finish("success", "/sim/task_success")
                return
            if now - ep.start > self.p.timeout_s:
                self._finish("timeout", f"no success within {self.p.timeout_s:.0f} s")
                return
            ee = self.kinematics.fk(self.q[:6])[0]
            switch = self.indicator.update(ee, self.target if self.mode == PLANNER else None, float(self.q[6]),
                                           self._object_height(ee))
            if self.mode == PLANNER:
                self._tick_planner(now, switch)
            elif self.mode == VLA:
                self._tick_vla(now, switch)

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
            self._request_chunk()
        overdue = now - (self.plan_end - self.plan_duration) > self.plan_duration * self.p.duration_scale
        if overdue:
            distance = np.linalg.norm(self.kinematics.fk(self.q[:6])[0] - self.target)
            self._enter_vla(f"trajectory ran past {self.p.duration_scale:.1f}x its duration"
                            f" {distance * 1000:.0f} mm short of the target; stopped, the VLA takes over",
                            fallback=True)

    def _tick_vla(self, now: float, switch: ind.Switch | None) -> None:
        if switch is not None and switch.source == ind.Source.PLANNER:
            self._enter_planner(switch.reason)
            return
        if self.chunk_id is None:
            if now >= self.next_chunk_at:
                self._request_chunk()
            return
        if now - self.chunk_sent > self.p.chunk_timeout_s:
            if self.chunk_retry >= self.p.chunk_retries:
                self._hold()
                self._set_mode(FAULT, f"no chunk after {self.chunk_retry + 1} requests of"
                                      f" {self.p.chunk_timeout_s:.1f} s")
                self.episode.result = "fault"
                return
            self.chunk_retry += 1
            self.get_logger().warn(f"{self.chunk_id}: no chunk within {self.p.chunk_timeout_s:.1f} s; holding,"
                                   f" retry {self.chunk_retry}/{self.p.chunk_retries}")
            self._hold()
            self._request_chunk()

    def _object_height(self, ee) -> float | None:
        if self.p.mode != "height" or self.objects is None or not self.objects.markers:
            return None
        cubes = [m for m in self.objects.markers if m.type == m.CUBE and m.text != "box" and m.ns != "box_label"]
        if not cubes:
            return None
        nearest = min(cubes, key=lambda m: np.hypot(m.pose.position.x - ee[0], m.pose.position.y - ee[1]))
        return float(nearest.pose.position.z)

    # ---- commands ----
    def _hold(self) -> None:
        self._hold_arm()
        if self.q is not None:
            self.grip_pub.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), [0.1],
                                                             [self.grip_limits.clip(self.q[6:])]))

    def _hold_arm(self) -> None:
        """Stay where the joints are (clipped into the limits: a reading may sit a hair outside)."""
        if self.q is not None:
            self.arm_pub.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, [0.1],
                                                            [self.arm_limits.clip(self.q[:6])]))

    # ---- metrics ----
    @staticmethod
    def _planner_share(ep: Episode, now: float) -> float:
        total = (ep.end or now) - ep.start
        return ep.time_in[PLANNER] / total if total > 0 else 0.0

    def _publish_metrics(self) -> None:
        with self.lock:
            ep = self.episode
            if ep is None:
                return
            now = self._now()
            if ep.end is None:
                self._account(now)
            values = {
                "episode": ep.number, "task": ep.task, "indicator": self.p.mode, "mode": self.mode,
                "result": ep.result, "wall_time_s": (ep.end or now) - ep.start,
                "time_planner_s": ep.time_in[PLANNER], "time_vla_s": ep.time_in[VLA],
                "planner_share": self._planner_share(ep, now), "vla_queries": ep.chunk_queries + ep.feature_queries,
                "vla_chunk_queries": ep.chunk_queries, "vla_features_queries": ep.feature_queries,
                "planner_calls": ep.planner_calls, "planner_fallbacks": ep.planner_fallbacks,
                "switches": ep.switches, "last_switch": ep.last_switch,
                "vla_compute_s": ep.vla_compute_s, "vla_emulated_wait_s": ep.vla_wait_s,
                "planner_compute_ms": ep.planner_compute_ms, "vla_latency_last_s": self.vla_latency_s,
            }
        level = DiagnosticStatus.ERROR if self.mode == FAULT else DiagnosticStatus.OK
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status.append(DiagnosticStatus(level=level, name="skipvla: episode", message=values["result"],
                                             hardware_id="arbiter", values=_kv(values)))
        self.metrics_pub.publish(array)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = Arbiter()
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
