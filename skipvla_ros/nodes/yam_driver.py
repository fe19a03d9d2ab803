"""``yam_driver``: the real I2RT YAM arm on the I2RT Python SDK (``dreamscale-i2rt``), with sim_arm's topics.

The graph cannot tell it from the PyBullet stand-in: ``/joint_states`` (``joint1``..``joint6`` [rad] and
``gripper``, the fingertip opening [m]) at ``rate_hz``; arm commands as ``trajectory_msgs/JointTrajectory``
on ``/arm_controller/joint_trajectory`` and the gripper's on ``/gripper_controller/joint_trajectory``, with
JointTrajectoryController semantics (:mod:`skipvla_ros.core.trajectory`: a new command replaces the
current one, positions are interpolated in time, the joints hold the last point at the end). Conversions
to the SDK's conventions (gripper 0 = closed .. 1 = open): :mod:`skipvla_ros.core.yam_conventions`.

A control loop thread runs at ``rate_hz``: it samples the current arm and gripper trajectories at the
loop time, sends the set-point with ``command_joint_pos`` (the SDK's own thread runs the motors' PD loop
over CAN), reads the state with ``get_observations`` (``joint_pos`` and ``gripper_pos``, their velocities: the
API the real ``MotorChainRobot`` and ``SimRobot`` share; the real one has no ``get_joint_state``) and
publishes it. ``sim: true`` uses the SDK's MuJoCo ``SimRobot``
instead of CAN (kinematic: it sets the joints to each set-point; offline, up in about 2 s).

Safety at the driver, whoever sends the commands:

- A command is checked as a whole before it replaces anything (core/trajectory.py): unknown joint names,
  NaN or Inf, positions outside the joint limits, implied velocities beyond the velocity limits, times
  that do not increase (run backwards). A rejected command is logged with the reason, counted on
  /diagnostics, and the joints hold the current set-point.
- A new trajectory starts from the current set-point (not the measured position, so replacing a trajectory
  never makes the set-point jump), but for a joint whose first point lies on the other side of it from the
  set-point (a squeeze let go of, an obstacle left): it starts where it is measured; the first segment's
  velocity is checked from the measured position. Start time: the package's one rule for
  both drivers (``core.trajectory.start_time``: the header stamp, or the receipt when it is zero; a stamp in
  the future holds until then). A command that ended before it was received is rejected (as JTC); one
  stamped in the past but not over starts on receipt, whole (JTC skips its elapsed part: a set-point jump).
  Trajectories run on the monotonic clock (a stamp is converted at receipt): a step of the system clock,
  which ROS time follows, does not move a running one.
- ``cmd_timeout`` [s], per controller (arm, gripper): when a trajectory is still moving and no new
  command for that controller has been received for ``cmd_timeout`` seconds, the driver abandons it and
  holds the set-point it last sent. So a command stream (VLA action chunks, replaced at the control
  rate) that stops mid-chunk stops the arm within ``cmd_timeout`` instead of finishing the chunk. 0
  disables it (every accepted trajectory runs to its end). Unlike ros2_controllers' ``cmd_timeout``,
  which counts from a trajectory's last point (and so never cuts one short), ours counts from the
  receipt of the last command: a single trajectory longer than ``cmd_timeout`` (a planner transit) is
  cut short unless its sender re-sends it (the remaining part) before the timeout.
- E-stop, the driver's own (whatever the arbiter does): ``/skipvla/estop`` ``true`` holds the arm where it
  is measured (as JTC holds) and the gripper at its set-point (a squeezed block stays held), and every
  command is refused (counted as ``rejected_<arm|gripper>_estop``) until ``false``, which the arbiter's
  ``/skipvla/estop/reset`` publishes (the arbiter itself stays stopped until then).
- When the SDK fails (an exception, or its motor thread is gone), the error is logged and counted, and
  /joint_states stops (no stale state is published) while /diagnostics reports ERROR.
- On shutdown (SIGINT, SIGTERM): the control loop stops, the last set-point is held for
  ``hold_before_close_s``, then the SDK is closed. NOTE: closing the real SDK powers the motors down
  (I2RT's ``close`` sets zero torque): park the arm first.

/diagnostics (1 Hz): control loop rate, period jitter (p99, max), time spent in SDK calls, rejected
commands, command timeouts, SDK errors.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core import trajectory as traj
from skipvla_ros.core.yam_conventions import YamConventions


@dataclass
class YamDriverParams(robot_model.LimitParams):
    sim: bool = params.param(
        False, "true: the I2RT SDK's MuJoCo SimRobot (no hardware, offline); false: the arm on CAN")
    channel: str = params.param("can0", "SocketCAN interface of the arm (`ip link`; 1 Mbit/s); ignored with sim")
    rate_hz: float = params.param(100.0, "control loop and /joint_states rate [Hz]", low=10.0, high=500.0)
    cmd_timeout: float = params.param(
        0.0, "hold the last set-point when a trajectory is still moving and no new command for its controller"
        " came for this long [s], counted from the receipt of the last command; 0: off", low=0.0, high=60.0)
    velocity_tolerance: float = params.param(
        0.02, "fraction by which a command's implied velocity may exceed the limit", low=0.0, high=1.0)
    start_tolerance: float = params.param(
        0.01, "a point at time 0 may be this far from the current set-point [rad or m] (as JTC)", low=0.0)
    gripper_stroke: float = params.param(
        float(robot_model.GRIPPER_MAX_OPENING),
        "fingertip opening [m] at the SDK's gripper command 1 (fully open; 0 is closed)", low=0.01, high=0.2)
    gripper_limits: list = params.param(
        [0.0, 0.0], "gripper motor positions [rad] (closed, open) from an earlier calibration; [0, 0]: the SDK"
        " calibrates at start-up (it drives the gripper to both ends). Ignored with sim")
    sim_initial_positions: list = params.param(
        [0.0] * 7, "sim only: joint1..joint6 [rad] and gripper opening [m] at start-up (the SDK's SimRobot"
        " starts at zeros, the YAM's folded rest pose)")
    realtime_priority: int = params.param(
        0, "SCHED_FIFO priority of the control loop thread (1-99; needs root or an rtprio limit); 0: normal"
        " scheduling", low=0, high=99)
    hold_before_close_s: float = params.param(
        0.5, "on shutdown: hold the last set-point this long before closing the SDK [s]", low=0.0, high=10.0)
    rate_warn_below: float = params.param(
        0.9, "diagnostics WARN when the loop rate falls below this fraction of rate_hz", low=0.0, high=1.0)
    jitter_warn_ms: float = params.param(
        5.0, "diagnostics WARN when the loop period's p99 deviation exceeds this [ms]", low=0.0, high=1000.0)


class SdkStartError(RuntimeError):
    """The SDK did not come up; ``str()`` says why."""


@dataclass
class _Controller:
    """One JointTrajectoryController-like command input: the arm or the gripper."""
    name: str
    limits: traj.JointLimits
    index: slice                  # its joints in the ALL_JOINTS vector
    trajectory: traj.Trajectory
    last_command: float = float("-inf")   # receipt time of the last accepted command [s]


class YamDriver(Node):
    def __init__(self):
        super().__init__("yam_driver")
        self.p = params.declare(self, YamDriverParams)
        self.conv = YamConventions(gripper_stroke=self.p.gripper_stroke)
        limits = robot_model.joint_limits(self.p.limit_overrides())
        self.hardware_id = "yam@mujoco_sim" if self.p.sim else f"yam@{self.p.channel}"
        tic = time.monotonic()
        try:
            self.robot = self._open_sdk()
        except Exception as exc:   # CAN down, motors off or out of their limits, a bad calibration...
            raise SdkStartError(f"could not start the I2RT SDK ({self.hardware_id}): {type(exc).__name__}: {exc}"
                                " (README, On the robot: CAN set-up)") from exc
        try:
            if self.p.sim:
                initial = np.asarray(self.p.sim_initial_positions, dtype=float)
                if initial.size != 7 or np.any(initial < limits.lower - 1e-9) or np.any(initial > limits.upper + 1e-9):
                    raise ValueError(f"sim_initial_positions {initial.tolist()}: 7 values within the joint limits"
                                     " expected")
                self.robot.command_joint_pos(self.conv.command_to_sdk(initial))
            self.setpoint = self._read_state()[0]
        except Exception as exc:   # the SDK's threads are not daemons: close it, or the process hangs
            self.robot.close()
            raise SdkStartError(f"the I2RT SDK ({self.hardware_id}) started but its first state could not be read:"
                                f" {type(exc).__name__}: {exc}") from exc
        self.measured = self.setpoint.copy()
        self.get_logger().info(f"I2RT SDK up in {time.monotonic() - tic:.2f} s ({self.hardware_id}),"
                               f" joints at {np.round(self.setpoint, 4).tolist()}")

        now = self._now()
        arm, grip = slice(0, 6), slice(6, 7)
        self.controllers = {
            "arm": _Controller("arm", limits.subset(robot_model.ARM_JOINTS), arm, traj.hold(now, self.setpoint[arm])),
            "gripper": _Controller("gripper", limits.subset((robot_model.GRIPPER_JOINT,)), grip,
                                   traj.hold(now, self.setpoint[grip])),
        }
        self.lock = threading.Lock()
        self.rejected = 0
        self.rejected_kinds: collections.Counter = collections.Counter()   # "<arm|gripper>_<kind>"
        self.last_rejection = ""
        self.timeouts = 0
        self.estop = traj.Estop()
        self.sdk_errors = 0
        self.last_sdk_error = ""
        self.sdk_alive = True
        self.periods = collections.deque(maxlen=2000)   # loop tick intervals [s]
        self.work = collections.deque(maxlen=2000)      # time in SDK calls per tick [s]
        self.ticks = collections.deque(maxlen=2000)     # tick start times (perf_counter)
        self.overruns = 0

        self.js_pub = self.create_publisher(JointState, topics.JOINT_STATES, topics.qos("state"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        self.create_subscription(JointTrajectory, topics.ARM_COMMAND,
                                 lambda msg: self._on_command(msg, "arm"), topics.qos("state"))
        self.create_subscription(JointTrajectory, topics.GRIPPER_COMMAND,
                                 lambda msg: self._on_command(msg, "gripper"), topics.qos("state"))
        self.create_subscription(Bool, topics.ESTOP, self._on_estop, topics.qos("events"))
        self.create_timer(1.0, self._publish_diagnostics)
        self.running = True
        self.loop_thread = rosnode.start_thread(self._control_loop, "control_loop")
        self.get_logger().info(f"YAM driver up: control loop {self.p.rate_hz:.0f} Hz, cmd_timeout"
                               f" {self.p.cmd_timeout:g} s" + (" (off)" if self.p.cmd_timeout == 0 else ""))

    def _open_sdk(self):
        from i2rt.robots.get_robot import get_yam_robot
        from i2rt.robots.utils import ArmType, GripperType

        limits = np.asarray(self.p.gripper_limits, dtype=float)
        if limits.size != 2:
            raise ValueError(f"gripper_limits {limits.tolist()}: two motor positions (closed, open) expected")
        # zero_gravity_mode=False: the SDK holds the joints where they are from the start (I2RT's advice
        # when the motors' own timeout is off) instead of a limp gravity-compensated arm.
        return get_yam_robot(channel=self.p.channel, arm_type=ArmType.YAM, gripper_type=GripperType.LINEAR_4310,
                             zero_gravity_mode=False, sim=self.p.sim,
                             gripper_limits_override=None if limits[0] == limits[1] else limits)

    def _now(self) -> float:
        """The trajectories' clock: monotonic (core.trajectory.start_time converts a command's stamp to it)."""
        return time.monotonic()

    # ---- commands (JointTrajectoryController semantics, see core/trajectory.py) ----
    def _on_command(self, msg: JointTrajectory, which: str) -> None:
        ctrl = self.controllers[which]
        try:   # read outside the lock: the control loop needs it
            arrays = conversions.trajectory_arrays(msg)
        except conversions.ConversionError as exc:
            arrays = exc
        with self.lock:
            now = self._now()   # here: a command stamped zero starts now, not when the loop let go of the lock
            ros_now = self.get_clock().now().nanoseconds * 1e-9
            start = traj.start_time(conversions.from_time(msg.header.stamp), ros_now, now)
            current = self.setpoint[ctrl.index].copy()
            # The first segment is checked from where the joints are (see core/trajectory.build).
            measured = self.measured[ctrl.index].copy()
            try:
                self.estop.check()
                if isinstance(arrays, Exception):
                    raise arrays
                times, positions, velocities = arrays
                ctrl.trajectory = traj.build(ctrl.limits, current, start, msg.joint_names, times, positions,
                                             velocities, velocity_tolerance=self.p.velocity_tolerance,
                                             start_tolerance=self.p.start_tolerance, measured=measured, now=now)
                ctrl.last_command = now
            except (traj.TrajectoryRejected, conversions.ConversionError) as exc:
                self.rejected += 1
                self.rejected_kinds[f"{which}_{getattr(exc, 'kind', 'size')}"] += 1  # ConversionError: point sizes
                self.last_rejection = f"{which}: {exc}"
                ctrl.trajectory = traj.hold(now, current)
                self.get_logger().error(f"rejected {which} command: {exc}; holding position")

    def _on_estop(self, msg: Bool) -> None:
        with self.lock:
            change = self.estop.set(msg.data)
            if change:
                now = self._now()
                hold = {"arm": self.measured, "gripper": self.setpoint}
                for ctrl in self.controllers.values():
                    ctrl.trajectory = traj.hold(now, hold[ctrl.name][ctrl.index])
                self.get_logger().error(traj.Estop.ON)
            elif change is False:
                self.get_logger().info(traj.Estop.OFF)

    # ---- the control loop ----
    def _tick(self, now: float) -> np.ndarray:
        """The set-point at ``now`` (applying cmd_timeout); call with the lock held."""
        for ctrl in self.controllers.values():
            stale = now - ctrl.last_command > self.p.cmd_timeout
            if self.p.cmd_timeout > 0 and stale and now < ctrl.trajectory.end_time:
                ctrl.trajectory = traj.hold(now, self.setpoint[ctrl.index])
                self.timeouts += 1
                self.get_logger().warning(f"{ctrl.name}: no command for {now - ctrl.last_command:.3f} s"
                                       f" (cmd_timeout {self.p.cmd_timeout:g} s) mid-trajectory; holding")
            self.setpoint[ctrl.index] = ctrl.trajectory.sample(now)
        return self.setpoint.copy()

    def _sdk_healthy(self) -> tuple[bool, str]:
        """The real SDK runs the motors from its own thread; a dead thread or a stopped motor chain means
        the joints are no longer controlled (SimRobot has neither and is always healthy)."""
        server = getattr(self.robot, "_server_thread", None)
        if server is not None and not server.is_alive():
            return False, "SDK motor thread stopped"
        chain = getattr(self.robot, "motor_chain", None)
        if chain is not None and not getattr(chain, "running", True):
            return False, "SDK motor chain stopped"
        return True, ""

    def _sdk_error(self, text: str) -> None:
        self.sdk_errors += 1
        self.last_sdk_error = text
        self.get_logger().error(f"I2RT SDK: {text}", throttle_duration_sec=1.0)

    def _read_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions [7], velocities [7]) in our conventions, from ``get_observations``; ValueError or KeyError
        for a state that is not one (no gripper, wrong sizes)."""
        obs = self.robot.get_observations()
        pos = np.concatenate([np.ravel(obs["joint_pos"]), np.ravel(obs["gripper_pos"])])
        vel = np.concatenate([np.ravel(obs["joint_vel"]), np.ravel(obs["gripper_vel"])])
        return self.conv.positions_from_sdk(pos), self.conv.velocities_from_sdk(vel)

    def _publish_state(self, state: tuple[np.ndarray, np.ndarray]) -> None:
        positions, velocities = state
        with self.lock:
            self.measured = positions
        try:
            self.js_pub.publish(conversions.joint_state_msg(
                robot_model.ALL_JOINTS, positions, velocities, self.get_clock().now().to_msg()))
        except Exception:
            if self.context.ok():
                raise
            # rclpy is shutting down (SIGINT): the loop goes on commanding until close() stops it

    def _set_realtime(self) -> None:
        """SCHED_FIFO for the calling thread (Linux applies it per thread), when asked for."""
        if self.p.realtime_priority == 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.p.realtime_priority))
            self.get_logger().info(f"control loop at SCHED_FIFO priority {self.p.realtime_priority}")
        except (OSError, AttributeError) as exc:
            self.get_logger().warning(f"no real-time scheduling for the control loop ({exc}); running without it")

    def _control_loop(self) -> None:
        self._set_realtime()
        period = 1.0 / self.p.rate_hz
        next_tick = time.perf_counter()
        last = None
        while self.running:
            tick = time.perf_counter()
            if last is not None:
                self.periods.append(tick - last)
            last = tick
            self.ticks.append(tick)
            with self.lock:
                q = self._tick(self._now())
            try:
                self.robot.command_joint_pos(self.conv.command_to_sdk(q))
                state = self._read_state()     # converted here: a malformed state is an SDK error, not the loop's end
                healthy, reason = self._sdk_healthy()
            except Exception as exc:  # the SDK's failures are many and untyped; none may stop the loop
                state, healthy, reason = None, False, f"{type(exc).__name__}: {exc}"
            self.work.append(time.perf_counter() - tick)
            if not healthy:
                self._sdk_error(reason)
            elif state is not None:
                self._publish_state(state)
            self.sdk_alive = healthy
            next_tick += period
            sleep = next_tick - time.perf_counter()
            if sleep > 0:
                time.sleep(sleep)
            else:
                self.overruns += 1
                if -sleep > period:   # more than a period late: start a new schedule, no burst of ticks
                    next_tick = time.perf_counter()

    # ---- diagnostics ----
    def loop_stats(self) -> dict:
        """Control loop rate [Hz] over the last second, period jitter |period - 1/rate_hz| p99 and max [ms]
        and SDK call time p99 [ms] over the last (up to) 2000 ticks."""
        now = time.perf_counter()
        ticks = np.array(tuple(self.ticks))   # tuple(): one C-level copy while the loop appends
        recent = ticks[ticks > now - 1.0]
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 else 0.0
        jitter = np.abs(np.array(tuple(self.periods)) - 1.0 / self.p.rate_hz) * 1e3
        work = np.array(tuple(self.work)) * 1e3
        return {"rate_hz": rate,
                "jitter_ms_p99": float(np.percentile(jitter, 99)) if jitter.size else 0.0,
                "jitter_ms_max": float(jitter.max()) if jitter.size else 0.0,
                "sdk_call_ms_p99": float(np.percentile(work, 99)) if work.size else 0.0}

    def _publish_diagnostics(self) -> None:
        stats = self.loop_stats()
        level, message = DiagnosticStatus.OK, "running"
        if not self.sdk_alive:
            level, message = DiagnosticStatus.ERROR, f"SDK failing: {self.last_sdk_error}"
        elif self.estop.on:
            level, message = DiagnosticStatus.ERROR, "e-stop on: holding, commands refused"
        elif stats["rate_hz"] < self.p.rate_warn_below * self.p.rate_hz:
            level, message = DiagnosticStatus.WARN, f"control loop at {stats['rate_hz']:.1f} Hz of {self.p.rate_hz:g}"
        elif stats["jitter_ms_p99"] > self.p.jitter_warn_ms:
            level, message = DiagnosticStatus.WARN, f"control loop jitter p99 {stats['jitter_ms_p99']:.2f} ms"
        if level == DiagnosticStatus.WARN:
            self.get_logger().warning(message, throttle_duration_sec=10.0)
        values = {"mode": "sim (I2RT MuJoCo SimRobot)" if self.p.sim else f"CAN {self.p.channel}",
                  "loop_rate_hz": f"{stats['rate_hz']:.2f}", "jitter_ms_p99": f"{stats['jitter_ms_p99']:.3f}",
                  "jitter_ms_max": f"{stats['jitter_ms_max']:.3f}", "sdk_call_ms_p99": f"{stats['sdk_call_ms_p99']:.3f}",
                  "overruns": self.overruns, "rejected_commands": self.rejected,
                  **{f"rejected_{k}": v for k, v in sorted(self.rejected_kinds.items())},
                  "last_rejection": self.last_rejection,
                  "cmd_timeouts": self.timeouts, **self.estop.values(),
                  "sdk_errors": self.sdk_errors, "last_sdk_error": self.last_sdk_error}
        status = DiagnosticStatus(level=level, name="yam_driver: I2RT YAM", message=message,
                                  hardware_id=self.hardware_id,
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    # ---- shutdown: hold, then close the SDK ----
    def destroy_node(self):
        self.close()
        super().destroy_node()

    def close(self) -> None:
        if not self.running:
            return
        self.running = False
        self.loop_thread.join(timeout=2.0)
        with self.lock:
            q = self.setpoint.copy()
        try:
            self.robot.command_joint_pos(self.conv.command_to_sdk(q))
            time.sleep(self.p.hold_before_close_s)
        finally:
            self.robot.close()
        # Not the node's logger: rclpy may be shut down already (SIGINT), and its /rosout with it.
        rclpy.logging.get_logger(f"{self.get_name()}.close").info(
            f"held {np.round(q, 4).tolist()} for {self.p.hold_before_close_s:g} s; I2RT SDK closed")


def main(args=None) -> int:
    return rosnode.run(YamDriver, "yam_driver", args, startup_errors=rosnode.STARTUP_ERRORS + (SdkStartError,))


if __name__ == "__main__":
    sys.exit(main())
