"""``arbiter``: the SkipVLA indicator (Eq. 10) driving the arm, and the episode bookkeeping; the ROS shell of
``core/arbitration.py`` (the state machine: modes, fallback, watchdogs, holds, e-stop; read it for the
behaviour). This node converts the messages, calls the state machine under one lock, and publishes what it
emits.

Planner mode: plan requests on ``/skipvla/planner/request``, the planner's trajectory forwarded to
``/arm_controller/joint_trajectory``. VLA mode: chunk requests on ``/skipvla/vla/request`` (``header.stamp``:
the earliest observation time the VLA may use, zero: any), the chunk's arm part to the arm controller and its
gripper part to ``/gripper_controller/joint_trajectory``. Episodes start on a task (``/skipvla/task``, or the
``task`` parameter with ``/skipvla/episode/start``) and end with ``/sim/task_success`` (where it exists), the
operator's ``/skipvla/episode/end`` (SetBool: the success), the timeout, a fault that does not clear, or the
e-stop. ``/skipvla/mode`` (latched) says idle | planner | vla | fault | estop | done; ``/skipvla/metrics``
carries the episode's counts and times, units in the keys (``result`` is ``running`` until the episode ends).

E-stop: ``/skipvla/estop`` (std_msgs/Bool) ``true`` holds the arm at once (first thing in its callback, on its
own executor thread, before any lock; the time from the e-stop's publication to the hold is logged and on
``/diagnostics`` as ``estop_hold_ms``), then ends a running episode (result ``estop``); tasks are refused while
it lasts. ``false`` does not clear it: only the ``/skipvla/estop/reset`` service (std_srvs/Trigger) does, back
to ``idle``, and it publishes ``false`` on ``/skipvla/estop`` then, which releases the drivers' own e-stops. Bad input (malformed joint states, plans, chunks, statuses, tasks) is logged with the reason and
counted per reason on ``/diagnostics``; it never moves the arm.
"""

from __future__ import annotations

import sys
import threading
import time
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
from skipvla_ros.core import arbitration as arb
from skipvla_ros.core import indicator as ind
from skipvla_ros.core import robot_model
from skipvla_ros.core.episode import ESTOP, FAULT

LEVELS = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR}


@dataclass
class ArbiterParams(robot_model.LimitParams):
    mode: str = params.param("skipvla", "skipvla: Eq. 10; vla_only: the VLA drives the whole task (baseline);"
                             " height: the ablation, object height change ends a skill", choices=ind.KINDS)
    task: str = params.param("", "task for /skipvla/episode/start (a task on /skipvla/task starts an episode too)")
    eps_d: float = params.param(0.02, "arrival tolerance eps_d of Eq. 10 [m]", low=0.001, high=0.2)
    gripper_close_below: float = params.param(ind.CLOSE_BELOW, "gripper state: closed when the opening falls below"
                                              " this [m]", low=0.0, high=0.2)
    gripper_open_above: float = params.param(ind.OPEN_ABOVE, "gripper state: open when the opening rises above this"
                                             " [m] (skipvla label's --open-above; the stand-in releases to 65 mm)",
                                             low=0.0, high=0.2)
    gripper_squeeze_m: float = params.param(
        ind.SQUEEZE_M, "gripper state: closed also while the fingers rest this far short of the set-point the arbiter"
        " commanded, for 0.2 s (an object wider than gripper_close_below, or one turned onto an edge in the"
        " grasp), until the set-point is no longer below them [m]; 0: the opening alone", low=0.0, high=0.1)
    release_still_s: float = params.param(
        arb.RELEASE_STILL_S, "after a place the hand-over to the planner waits until the fingers rest (the opening within 1 mm)"
        " this long, the VLA's chunk running on: the plan starts from their final opening, and a last release"
        " is read by /sim/task_success first [s]; 0: at once", low=0.0, high=5.0)
    release_wait_s: float = params.param(arb.RELEASE_WAIT_S, "... or this long at most [s]", low=0.0, high=10.0)
    height_threshold: float = params.param(0.03, "height mode: object height change that ends a skill [m]",
                                           low=0.001, high=0.5)
    height_source: str = params.param("boxes", "height mode: object heights from the detector's boxes or from"
                                      " the stand-in's ground truth", choices=("boxes", "sim_objects"))
    control_rate_hz: float = params.param(30.0, "control rate: VLA actions are executed at this rate [Hz]",
                                          low=1.0, high=500.0)
    n_action_steps: int = params.param(25, "actions executed of each chunk before the next query", low=1, high=1000)
    chunk_timeout_s: float = params.param(
        5.0, "a chunk that has not arrived by then is requested again [s]; one asked for early (latency_hiding)"
        " counts from the arrival its observation waits for", low=0.1, high=120.0)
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
        " another machine needs its clock synced to this one. A state older than the last is ignored, unless"
        " the stamps went back by more than 1 s and it is fresh (a restarted simulator)", low=0.01, high=10.0)
    start_wait_s: float = params.param(
        5.0, "a task that comes before the first /joint_states, or before the planner and the VLA node"
        " subscribe to this node's requests (DDS discovery after a start: a request published before is lost),"
        " waits up to this long for them before its episode starts all the same [s]", low=0.0, high=120.0)
    fault_probe_period_s: float = params.param(1.0, "in a VLA fault, a probe chunk request this long after the"
                                               " last failed one [s]", low=0.05, high=60.0)
    fault_timeout_s: float = params.param(30.0, "a fault not cleared within this ends the episode (result"
                                          " fault) [s]", low=0.1, high=3600.0)
    planner_timeout_s: float = params.param(5.0, "a plan that has not arrived by then falls back to the VLA [s]",
                                            low=0.1, high=120.0)
    duration_scale: float = params.param(1.2, "a planner trajectory still short of the target after its duration"
                                         " times this (and at least 0.3 s after its end) is stopped and the transit handed to the VLA", low=1.0,
                                         high=5.0)
    latency_hiding: bool = params.param(True, "request a skill's first chunk, for an observation at the arrival,"
                                        " while the planner trajectory still has the measured VLA latency to go"
                                        " (stand-in, single, 0.25 s, 20 episodes each: faster on 16 of 20 seeds,"
                                        " medians 9.48 -> 8.85 s; again with the order swapped 15 of 20,"
                                        " 8.94 -> 8.53 s; README, Benchmarks)")
    vla_latency_prior_s: float = params.param(
        0.3, "latency_hiding's VLA latency (chunk request to chunk) until the first chunk measures it, so that"
        " the first skill after a start is hidden too (0: not hidden). Too high costs nothing: the request waits"
        " at the VLA for the observation at the arrival [s]", low=0.0, high=10.0)
    timeout_s: float = params.param(90.0, "episode timeout [s] (the paper's real-world single-object timeout)",
                                    low=1.0, high=3600.0)
    success_settle_s: float = params.param(0.0, "success must hold this long before the episode ends [s]",
                                           low=0.0, high=10.0)
    metrics_rate_hz: float = params.param(
        1.0, "/skipvla/metrics publish rate from the first episode on (idle: the last episode's final values) [Hz]",
        low=0.1, high=50.0)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


def read_trajectory(msg: JointTrajectory) -> arb.Trajectory | conversions.ConversionError:
    """A plan or a chunk for the state machine, or why it cannot be read."""
    try:
        times, positions, velocities = conversions.trajectory_arrays(msg)
    except conversions.ConversionError as exc:
        return exc
    return arb.Trajectory(list(msg.joint_names), times, positions, velocities)


class Arbiter(Node):
    def __init__(self):
        super().__init__("arbiter")
        self.p = params.declare(self, ArbiterParams)
        self.lock = threading.RLock()
        self.last_task: tuple[int, str] | None = None  # (source timestamp, text) of the last task publication
        self.mode_pub = self.create_publisher(String, topics.MODE, topics.qos("latched"))
        self.metrics_pub = self.create_publisher(DiagnosticArray, topics.METRICS, topics.qos("events"))
        self.arm_pub = self.create_publisher(JointTrajectory, topics.ARM_COMMAND, topics.qos("state"))
        self.grip_pub = self.create_publisher(JointTrajectory, topics.GRIPPER_COMMAND, topics.qos("state"))
        self.plan_req_pub = self.create_publisher(JointState, topics.PLANNER_REQUEST, topics.qos("events"))
        self.vla_req_pub = self.create_publisher(Header, topics.VLA_REQUEST, topics.qos("events"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        # The reset releases the drivers' own e-stops too (they hold from `true` until `false`).
        self.estop_pub = self.create_publisher(Bool, topics.ESTOP, topics.qos("events"))
        self.core = arb.Arbitration(self.p, self, self._now)
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_joint_state, topics.qos("state"))
        self.create_subscription(JointTrajectory, topics.PLANNER_TRAJECTORY, self._on_plan, topics.qos("events"))
        self.create_subscription(DiagnosticStatus, topics.PLANNER_STATUS, self._on_plan_status,
                                 topics.qos("events"))
        self.create_subscription(JointTrajectory, topics.VLA_ACTION_CHUNK, self._on_chunk, topics.qos("events"))
        self.create_subscription(DiagnosticStatus, topics.VLA_STATUS, self._on_vla_status, topics.qos("events"))
        self.create_subscription(Bool, topics.SIM_TASK_SUCCESS, self._on_success, topics.qos("latched"))
        # The e-stop on its own node and executor thread: the main executor's dispatch, shared by 100 Hz joint
        # states, the control tick and the planner and VLA traffic, was seen to hold a ready e-stop for 100-800 ms
        # on a loaded 2-core machine; a thread that waits on nothing else wakes within milliseconds.
        # Without the process's global arguments: its `__node:=` remap would name this node after the arbiter.
        self.estop_node = Node(f"{self.get_name()}_estop", namespace=self.get_namespace(), use_global_arguments=False)
        self.estop_node.create_subscription(Bool, topics.ESTOP, self._on_estop, topics.qos("events"))
        # The task here too: both callbacks read the message info (the publication's source timestamp), which
        # the main executor (rclpy 7.1.6's EventsExecutor, rosnode.run) cannot pass ("SystemError: null
        # argument to internal routine").
        self.estop_node.create_subscription(String, topics.TASK, self._on_task, topics.qos("latched"))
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
        self.create_timer(1.0 / self.p.control_rate_hz, self._tick)
        self.create_timer(1.0 / self.p.metrics_rate_hz, self._publish_metrics)
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        self.get_logger().info(f"arbiter up: mode {self.p.mode!r}, eps_d {self.p.eps_d * 1000:.0f} mm, control"
                               f" {self.p.control_rate_hz:.0f} Hz, {self.p.n_action_steps} actions per chunk")

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ---- the state machine's outputs (arb.Outputs) ----
    def publish_mode(self, mode: str) -> None:
        self.mode_pub.publish(String(data=mode))

    def command_arm(self, names, times, positions, velocities=None) -> None:
        self.arm_pub.publish(conversions.trajectory_msg(names, times, positions, velocities))

    def command_gripper(self, times, openings, velocities=None) -> None:
        self.grip_pub.publish(conversions.trajectory_msg((robot_model.GRIPPER_JOINT,), times, openings, velocities))

    def request_plan(self, plan_id: str, gripper_setpoint: float | None) -> None:
        msg = JointState(header=Header(stamp=self.get_clock().now().to_msg(), frame_id=plan_id))
        if gripper_setpoint is not None:
            msg.name, msg.position = [robot_model.GRIPPER_JOINT], [float(gripper_setpoint)]
        self.plan_req_pub.publish(msg)

    def request_chunk(self, chunk_id: str, not_before: float) -> None:
        self.vla_req_pub.publish(Header(stamp=conversions.to_time(not_before), frame_id=chunk_id))

    def episode_ended(self) -> None:
        self._publish_metrics()

    def unheard(self) -> list[str]:
        used = [self.vla_req_pub] if self.p.mode == "vla_only" else [self.plan_req_pub, self.vla_req_pub]
        return [pub.topic_name for pub in used if pub.get_subscription_count() == 0]

    def log(self, level: str, text: str, throttle_s: float = 0.0) -> None:
        # One call site per severity and filter: rclpy fixes both per call site, and throttles per call site.
        logger = self.get_logger()
        if level == "info":
            logger.info(text)
        elif throttle_s > 0.0:
            logger.warning(text, throttle_duration_sec=throttle_s)
        else:
            logger.warning(text)

    # ---- inputs ----
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            q = conversions.joint_positions(msg, robot_model.ALL_JOINTS)
        except conversions.ConversionError as exc:
            with self.lock:
                self.core.reject("joint_state", str(exc))
            return
        velocity = np.asarray(msg.velocity, dtype=float)
        arm_velocity = None
        if len(velocity) == len(msg.name) and np.all(np.isfinite(velocity)):
            named = dict(zip(msg.name, velocity))
            arm_velocity = np.array([named[n] for n in robot_model.ARM_JOINTS])
        with self.lock:
            self.core.joint_state(q, conversions.from_time(msg.header.stamp), arm_velocity)

    def _on_success(self, msg: Bool) -> None:
        with self.lock:
            self.core.set_success(bool(msg.data))

    def _on_objects(self, msg: MarkerArray) -> None:
        """The height ablation's objects (not the sim's container box), by marker namespace and id."""
        cubes = [m for m in msg.markers if m.type == m.CUBE and m.text != "box" and m.ns != "box_label"]
        objects = {f"{m.ns}/{m.id}": (m.pose.position.x, m.pose.position.y, m.pose.position.z) for m in cubes}
        stamp = conversions.from_time(cubes[0].header.stamp) if cubes else float("inf")
        with self.lock:
            self.core.set_objects(objects, stamp)

    def _on_task(self, msg: String, info: dict) -> None:
        with self.lock:
            if not msg.data.strip():
                self.core.reject("task", "empty task")
                return
            # One publication delivered twice (seen when this node had just started and matched the latched
            # publisher) would abort the episode it started: a task counts once per publication.
            publication = (info["source_timestamp"], msg.data)
            if publication == self.last_task:
                self.get_logger().info(f"task {msg.data!r} delivered again (same publication): ignored")
                return
            self.last_task = publication
            self.core.start_episode(msg.data)

    def _on_start(self, _request, response):
        if not self.p.task:
            response.success, response.message = False, "no task: set the task parameter or publish /skipvla/task"
            return response
        with self.lock:
            number = self.core.start_episode(self.p.task)
        if number is None:
            response.success, response.message = False, "e-stopped: call /skipvla/estop/reset first"
        else:
            response.success, response.message = True, f"episode {number}: {self.p.task}"
        return response

    def _on_end(self, request, response):
        with self.lock:
            ended = self.core.end_by_operator(bool(request.data))
        response.success, response.message = (True, "episode ended") if ended else (False, "no episode running")
        return response

    def _on_plan_status(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            self.core.plan_status(msg.name, values, msg.level == DiagnosticStatus.ERROR, msg.message)

    def _on_plan(self, msg: JointTrajectory) -> None:
        plan = read_trajectory(msg)
        with self.lock:
            self.core.plan(msg.header.frame_id, plan)

    def _on_vla_status(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            self.core.vla_status(msg.hardware_id, msg.level == DiagnosticStatus.OK, msg.message, values)

    def _on_chunk(self, msg: JointTrajectory) -> None:
        chunk = read_trajectory(msg)
        with self.lock:
            self.core.chunk(msg.header.frame_id, chunk)

    # ---- e-stop ----
    def destroy_node(self) -> None:
        self.estop_executor.shutdown()
        self.estop_node.destroy_node()
        super().destroy_node()

    def _on_estop(self, msg: Bool, info: dict) -> None:
        if msg.data:
            # First of all, before the lock (a tick may hold it): the hold reads one atomic reference.
            self.core.hold()
            held_ms = (time.time_ns() - info["source_timestamp"]) * 1e-6
        with self.lock:
            if msg.data:
                self.core.estop(held_ms)
            elif self.core.estopped:
                self.get_logger().info("e-stop released; it stays on until /skipvla/estop/reset")

    def _on_estop_reset(self, _request, response):
        with self.lock:
            cleared = self.core.estop_reset()
        if cleared:
            self.estop_pub.publish(Bool(data=False))
        response.success, response.message = (True, "e-stop cleared; idle") if cleared else (False, "not e-stopped")
        return response

    # ---- the control loop and the reports ----
    def _tick(self) -> None:
        with self.lock:
            self.core.tick()

    def _publish_metrics(self) -> None:
        with self.lock:
            values = self.core.metrics()
            mode = self.core.mode
        if values is None:
            return
        level = DiagnosticStatus.ERROR if mode in (FAULT, ESTOP) else DiagnosticStatus.OK
        status = DiagnosticStatus(level=level, name="skipvla: episode", message=values["result"], hardware_id="arbiter",
                                  values=conversions.key_values(values))
        self.metrics_pub.publish(conversions.diagnostic_array(self.get_clock().now().to_msg(), status))

    def _publish_diagnostics(self) -> None:
        with self.lock:
            level, message, values = self.core.diagnostics()
        status = DiagnosticStatus(level=LEVELS[level], name="arbiter", message=message, hardware_id="arbiter",
                                  values=conversions.key_values(values))
        self.diag_pub.publish(conversions.diagnostic_array(self.get_clock().now().to_msg(), status))


def main(args=None) -> int:
    # One executor thread (rclpy's multi-threaded executor cost half as much CPU again at 100 Hz joint states);
    # the e-stop has its own.
    return rosnode.run(Arbiter, "arbiter", args)


if __name__ == "__main__":
    sys.exit(main())
