"""The arbiter's state machine, without ROS: the SkipVLA indicator (Eq. 10) driving the arm, the fallback, the
watchdogs, the e-stop and the episode book-keeping. ``nodes/arbiter.py`` is its ROS shell: it converts the
messages, calls these methods under one lock, and publishes what they emit through ``Outputs``. Times are
seconds on the clock given (the node's ROS clock); joint vectors are in ``robot_model.ALL_JOINTS`` order.

Planner mode (I = 1): request a plan, forward the planner's trajectory to the arm, and switch to VLA mode once
the end-effector (forward kinematics of the joint states) is within ``eps_d`` of the target (the hover pose:
the forward kinematics of the trajectory's last point). VLA mode (I = 0): request action chunks and execute
``n_action_steps`` of each at the control rate (the arm part to the arm, the gripper part to the gripper),
asking for the next chunk after them, once the arm has settled (``settle_speed``), for an observation taken
then (an observation of the arm in motion would start the chunk behind it, and the start check would reject
it); a gripper toggle (with hysteresis) switches back to planner mode. A hand-over to the planner with the
gripper closed (a toggle to closed; in ``height`` mode, a lift) drives it to its lower limit first (the VLA's
close finished: a chunk may end it short of the object). One after a place (a toggle to open; in ``height``
mode, put down and left) waits, the chunk running on, until the fingers rest (``release_still_s``, at most
``release_wait_s``): the plan then starts from their final opening, and a last place's success is read first.
Fallback (beyond the paper): a planner that reports no target, an IK or planning failure, or does not answer
in time hands that transit to the VLA, which is counted; the arbiter never stalls.

An episode starts on a task and ends with the task's success, the operator's end, the timeout, a fault that
does not clear, or the e-stop. The modes are idle | planner | vla | fault | estop | done; every switch is
logged with its reason.

Safety (JTC- and MoveIt-style execution monitoring; nothing here stops a healthy episode):

- A hold: the arm at its measured position, zero velocity; the gripper at its measured opening, or at its
  set-point where that is smaller (squeezing a grasped object: holding at the measured opening would release
  the grip and drop it).
- Watchdogs, each a hold and mode ``fault`` with the reason: joint states measured (header stamp) longer ago
  than ``joint_state_timeout_s``; a VLA chunk that does not come (``chunk_timeout_s``, an error status or a
  rejected chunk) after ``chunk_retries`` further requests. A fault clears on its own: fresh joint states
  again, or a valid chunk answering a probe request (one each ``fault_probe_period_s``); the arbiter then
  resumes the activity it was in (a new plan, or the chunk), from where the arm is, with the gripper state
  read afresh. A fault that has not cleared after ``fault_timeout_s`` ends the episode (result ``fault``). A
  planner that does not answer within ``planner_timeout_s`` hands the transit to the VLA (no fault). A
  planner trajectory still short of its target after its duration times ``duration_scale`` (and at least
  OVERDUE_MIN_S past its end) is stopped (hold) and the transit handed to the VLA.
- Nothing is commanded that a driver must reject (``checked``: names, NaN/Inf, joint limits, velocity limits
  between the points and from the measured joints to the first point; positions clipped into the limits). A
  chunk's gripper part is clipped into the gripper's range and rate-limited from the measured opening instead
  of rejected for its speed (a VLA's
  open / close step becomes a ramp at the gripper's speed).
- E-stop (``estop``, after the caller's ``hold``): every outstanding request dropped, a running episode ended
  (result ``estop``), mode ``estop``; tasks are refused until ``estop_reset``.
- Bad input is logged with the reason and counted per kind (``reject``); it never moves the arm.
"""

from __future__ import annotations

import itertools
import secrets
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from skipvla_ros.core import indicator as ind
from skipvla_ros.core import robot_model
from skipvla_ros.core import trajectory as traj
from skipvla_ros.core.episode import DONE, ESTOP, FAULT, IDLE, PLANNER, VLA, Episode
from skipvla_ros.core.kinematics import Kinematics

PLANNER_FAILURES = ("no_target", "ik_failure", "planning_failure", "invalid_start", "superseded")
HOLD_S = 0.1  # a hold command reaches the held position after this [s]
# A planner trajectory is overdue duration_scale times its duration after its start, and not before this
# long after its end [s]: a short one's 20 % is a tick or two of transport and tracking lag.
OVERDUE_MIN_S = 0.3
MAX_CHUNK_POINTS = 1000  # an action chunk longer than this is malformed (policies give tens)
GRIPPER_RATE_MARGIN = 0.95  # gripper commands move at most this fraction of its velocity limit per step
# The first step of a chunk's gripper part, as a fraction of the others: the opening it starts from was read a
# joint-state period and a transport ago, and the drivers check the step from where the fingers are on
# receipt (fingers reversing their motion made it 0.204 m/s against 0.200 m/s, +2 % allowed, in sim_arm).
GRIPPER_FIRST_STEP = 0.5
RELEASE_STILL_S, RELEASE_WAIT_S = 0.1, 1.0   # the defaults of release_still_s and release_wait_s [s]


@dataclass
class Trajectory:
    """A plan or an action chunk as it came: joint names, times [P] (from its start) [s], positions per point,
    velocities per point (or None)."""
    names: list[str]
    times: np.ndarray
    positions: list
    velocities: list | None = None


class Outputs(Protocol):
    """What the state machine emits; the node publishes it."""

    def publish_mode(self, mode: str) -> None: ...
    def command_arm(self, names, times, positions, velocities=None) -> None: ...
    def command_gripper(self, times, openings, velocities=None) -> None: ...
    def request_plan(self, plan_id: str, gripper_setpoint: float | None) -> None:
        """``gripper_setpoint``: the opening the gripper is commanded to now [m] (None: none commanded yet)."""
    def request_chunk(self, chunk_id: str, not_before: float) -> None:
        """``not_before``: the earliest observation time the VLA may use."""
    def episode_ended(self) -> None: ...
    def unheard(self) -> list[str]:
        """The request topics this mode uses that no reader subscribes to yet (DDS discovery after a start):
        a request published on one is lost."""
    def log(self, level: str, text: str, throttle_s: float = 0.0) -> None:
        """``level``: info | warn; ``throttle_s``: at most one such message that often (the rejections)."""


def duration(values: dict[str, str], key: str, default: str = "0") -> float:
    """A time from a status's key-values: a finite number >= 0, else ValueError (a NaN would poison the sums)."""
    value = float(values.get(key, default))
    if not np.isfinite(value) or value < 0.0:
        raise ValueError(f"{key} {value} is not a finite time >= 0")
    return value


def checked(limits: traj.JointLimits, names, times, positions, start, velocities=None) -> np.ndarray:
    """Never command what a driver must reject: names, NaN, limits, velocities between the points, and from
    ``start`` (where the controller's joints are now, in ``limits`` order) to the first point; the last is
    TrajectoryRejected of kind ``start``. Returns the positions [P, len(names)] clipped into the limits (a
    reading may sit a hair outside)."""
    index = limits.index(list(names))
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 2 or positions.shape[0] == 0 or positions.shape[1] != len(index):
        raise traj.TrajectoryRejected(f"positions of shape {list(positions.shape)} for {len(index)} joints", "size")
    try:
        result = traj.build(limits, start, 0.0, names, times, positions, velocities)
    except traj.TrajectoryRejected as exc:
        # Told apart only on a rejection: the points among themselves (raises their own reason), else the start.
        own = np.array(start, dtype=float)
        own[index] = positions[0]
        traj.build(limits, own, 0.0, names, times, positions, velocities)
        raise traj.TrajectoryRejected(f"first point out of reach from the measured joints: {exc}", "start") \
            from None
    return result.positions[1:][:, index]


class Arbitration:
    """The state machine; ``p`` is the arbiter node's ``ArbiterParams``. Not thread-safe: the caller serialises
    the calls (``hold`` alone may run beside another: it reads the last joint state and gripper command,
    publishes, and records the gripper command it sent; ``estop``, under the lock, holds again in an episode)."""

    def __init__(self, p: Any, out: Outputs, clock: Callable[[], float]):
        if p.gripper_close_below >= p.gripper_open_above:
            raise ValueError("gripper_close_below must be < gripper_open_above")
        self.p, self.out, self.now = p, out, clock
        limits = robot_model.joint_limits(p.limit_overrides())
        self.arm_limits = limits.subset(robot_model.ARM_JOINTS)
        self.grip_limits = limits.subset((robot_model.GRIPPER_JOINT,))
        self.kinematics = Kinematics()
        self.ids = itertools.count(1)
        # Request ids are plan-<episode>-<n>-<tag>: a restarted arbiter numbers from 1 again, and an answer to its
        # predecessor's request still queued at the planner or the VLA must not pass for one to its own.
        self.tag = secrets.token_hex(2)
        self.mode = IDLE
        self.episode: Episode | None = None
        self.episodes = 0
        self.q: np.ndarray | None = None
        self.q_stamp = 0.0          # when the last joint state was measured: its header stamp, at most its receipt
        self.q_received = 0.0
        self.js_backwards = -1.0    # when a state last came stamped before the last accepted one
        self.js_stamp = 0.0         # header stamp of the last accepted joint state
        self.js_order = 0.0         # ... at most its receipt: a later state must not be older (one from ahead of
                                    # this clock would otherwise reject the good ones after it)
        self.grip_command: tuple[float, np.ndarray, np.ndarray] | None = None  # last sent: (start, times, openings)
        self.squeeze = ind.Squeeze(self.p.gripper_squeeze_m)   # the gripper squeezes an object
        self.arm_command: tuple[float, np.ndarray, np.ndarray] | None = None   # last sent: (start, times, [P+1, 6])
        self.speed = 0.0            # fastest arm joint [rad/s], from the last joint state
        self.settle_since: float | None = None   # VLA mode: waiting for the arm to settle before a request
        self.fingers = ind.FingerRest()   # from /joint_states
        self.release: tuple[float, str] | None = None  # VLA mode: a place ended (when, why), the fingers to rest
        self.success = False
        self.success_since: float | None = None
        self.objects: dict[str, tuple[float, float, float]] | None = None   # height mode
        self.indicator: ind.Indicator | None = None
        # planner mode
        self.plan_id: str | None = None
        self.plan_sent = 0.0
        self.plan_end: float | None = None
        self.plan_duration = 0.0
        self.target: np.ndarray | None = None
        # vla mode
        self.chunk_id: str | None = None
        self.chunk_from = 0.0       # when the outstanding request's observation could first be taken
        self.chunk_retry = 0
        self.next_chunk_at = 0.0
        self.chunk_error: str | None = None  # why the outstanding request failed (the VLA's error status)
        self.early_chunk: tuple[str, Trajectory | Exception] | None = None  # latency hiding: came in planner mode
        self.vla_latency_s = self.p.vla_latency_prior_s  # measured on each chunk
        # safety
        self.last_tick = 0.0
        self.stale_deferred = False
        self.fault_cause: str | None = None    # "joint_states" | "vla" while the mode is fault
        self.fault_from = PLANNER              # the activity a cleared fault resumes
        self.fault_since = 0.0
        self.estopped = False
        self.estops = 0
        self.estop_hold_ms: float | None = None  # e-stop published -> hold published, last e-stop
        self.pending: tuple[str, float] | None = None  # a task that came before the first joint state, and when
        self.rejected: Counter = Counter()
        self.last_rejection = ""
        self._reported = 0
        self._set_mode(IDLE, "started")

    @property
    def running(self) -> bool:
        return self.episode is not None and self.episode.end is None

    # ---- inputs ----
    def reject(self, kind: str, reason: str) -> None:
        """Bad input: logged with the reason, counted per kind (``diagnostics``); nothing else happens."""
        self.rejected[kind] += 1
        self.last_rejection = f"{kind}: {reason}"
        self.out.log("warn", f"ignored {kind}: {reason}", throttle_s=1.0)

    def joint_state(self, q: np.ndarray, stamp: float, arm_velocity: np.ndarray | None = None) -> None:
        """A joint state: positions ``q``, its header stamp (0: none), the arm's velocities if the driver gives
        them (encoder noise makes differences of positions 10 ms apart a poor measure of rest)."""
        # Older than the last one: out of order. A jump back of more than a second is a restarted source, if the
        # state is fresh (a simulator restarted turns this clock back with it); an old one is a late delivery
        # or a second publisher, and taking it would hold the arm at where it was then.
        now = self.now()
        if 0.0 < stamp < self.js_order and (self.js_order - stamp < 1.0
                                            or now - stamp > self.p.joint_state_timeout_s):
            self.reject("joint_state_out_of_order", f"stamp {stamp:.3f} before the last {self.js_order:.3f}")
            self.js_backwards = now
            return
        if arm_velocity is not None:
            self.speed = float(np.max(np.abs(arm_velocity)))
        elif self.q is not None:     # from the stamps, or the receipts where there are none
            dt = stamp - self.js_stamp if stamp > 0.0 and self.js_stamp > 0.0 else now - self.q_received
            if dt > 1e-3:
                self.speed = float(np.max(np.abs(q[:6] - self.q[:6]))) / dt
        # Freshness from the header stamp (as MoveIt's CurrentStateMonitor), not the receipt: a backlog of
        # states worked off late on a loaded machine (seen: the last states of a killed driver, 0.5 s after)
        # is no evidence of a live driver. A stamp ahead of this clock, or none, counts as the receipt.
        self.fingers.update(float(q[6]), now)
        self.q, self.q_received, self.js_stamp = q, now, stamp
        self.q_stamp = min(stamp, now) if stamp > 0.0 else now
        self.js_order = self.q_stamp if stamp > 0.0 else self.js_order

    def set_objects(self, objects: dict[str, tuple[float, float, float]], stamp: float) -> None:
        """The height mode's objects by name, of a frame taken at ``stamp`` [s] (0: unstamped, taken now); those
        of a frame before the running episode's start are the last layout's (a reset moved the objects since):
        dropped, with a warning once the episode is a second old (a camera clock behind the arbiter's)."""
        if self.running and 0 < stamp < self.episode.start:
            if self.now() - self.episode.start > 1.0:
                self.out.log("warn", f"height mode: objects of a frame {self.episode.start - stamp:.2f} s before the"
                                     " episode's start dropped (is the camera's clock behind this one?)", 5.0)
            return
        self.objects = objects

    def set_success(self, success: bool) -> None:
        """The task's success; the settle time counts from the first of a run of successes (a source may
        publish it again and again)."""
        if success and not self.success:
            self.success_since = self.now()
        elif not success:
            self.success_since = None
        self.success = success

    # ---- episodes ----
    def start_episode(self, task: str, waited: bool = False) -> int | None:
        """A new episode (its number); None if e-stopped. Before the first joint state, or while a request
        topic has no reader yet, the task waits (the tick starts it once they are there, or after
        ``start_wait_s`` all the same: a first phase without joint states faults, a lost plan request falls
        back to the VLA after ``planner_timeout_s``, a lost chunk request is made again)."""
        if self.estopped:
            self.out.log("warn", f"task {task!r} refused: e-stopped (call /skipvla/estop/reset)")
            return None
        missing = self._missing()
        if missing and not waited:
            self.pending = (task, self.now())
            self.out.log("info", f"task {task!r}: waiting up to {self.p.start_wait_s:.1f} s for {'; '.join(missing)}")
            return self.episodes + 1
        if missing:
            self.out.log("warn", f"task {task!r}: started without {'; '.join(missing)} after"
                                 f" {self.p.start_wait_s:.1f} s")
        self.pending = None
        if self.running:
            self._finish("aborted", "a new task arrived")
        self.episodes += 1
        self.episode = Episode(self.episodes, task, self.now(), mode=self.mode)
        self.success, self.success_since, self.release = False, None, None
        self.chunk_retry, self.chunk_error = 0, None
        # The last gripper command belongs to the episode before, whose end (a success while the block was
        # still held) may have left it squeezing; the scene has been reset since (the sim's /sim/reset opens
        # the fingers). A hold must not close an open gripper to it: that reads as a grasp (seen in the graph).
        self.grip_command = None
        self.squeeze = ind.Squeeze(self.p.gripper_squeeze_m)   # (the last episode's squeeze is not this one's)
        self.arm_command = None                            # so is the arm's (a reset has moved it since)
        self.objects = None                                # and the height mode's objects (set_objects)
        self.indicator = ind.Indicator(self.p.mode, self.p.eps_d, self.p.gripper_close_below,
                                       self.p.gripper_open_above, self.p.height_threshold)
        self.out.log("info", f"episode {self.episodes}: {task!r} in {self.p.mode} mode")
        if self.indicator.source == ind.Source.VLA:
            self._enter_vla("vla_only: the VLA drives the whole task")
        else:
            self._enter_planner("episode start (I_0 = 1)")
        return self.episodes

    def end_by_operator(self, success: bool) -> bool:
        """The operator ends the running episode; False if none runs."""
        if not self.running:
            return False
        self._finish("success" if success else "failure", "ended by the operator")
        return True

    def _finish(self, result: str, reason: str, mode: str = DONE) -> None:
        ep = self.episode
        now = self.now()
        ep.finish(result, reason, now)
        self.plan_id = self.chunk_id = None
        self.fault_cause = None
        self.hold()
        self._set_mode(mode, f"{result}: {reason}")
        self.out.log("info", f"episode {ep.number} {result} ({reason}) in {now - ep.start:.2f} s: {ep.chunk_queries}"
                             f" chunk + {ep.feature_queries} features queries, {ep.planner_calls} plans"
                             f" ({ep.planner_fallbacks} fell back), planner share {ep.planner_share(now):.2f}")
        self.out.episode_ended()

    # ---- e-stop ----
    def estop(self, held_ms: float) -> None:
        """The e-stop, after the caller's ``hold`` (``held_ms``: from its publication to that hold)."""
        if self.estopped:
            return
        self.estopped = True
        self.estops += 1
        self.pending = None
        self.estop_hold_ms = held_ms
        self.out.log("warn", f"e-stop: hold sent {held_ms:.1f} ms after the e-stop was published")
        self.plan_id = self.chunk_id = None
        self.fault_cause = None
        reason = "e-stop on /skipvla/estop: holding; call /skipvla/estop/reset to clear"
        if self.running:
            self._finish("estop", reason, mode=ESTOP)
        else:
            self._set_mode(ESTOP, reason)

    def estop_reset(self) -> bool:
        """Clear the e-stop, back to idle; False if not e-stopped."""
        if not self.estopped:
            return False
        self.estopped = False
        self._set_mode(IDLE, "e-stop reset by the operator")
        return True

    # ---- modes ----
    def _set_mode(self, mode: str, reason: str) -> None:
        if self.episode is not None:
            self.episode.switch(mode, reason, self.now())
        self.out.log("info", f"mode {self.mode} -> {mode}: {reason}")
        self.mode = mode
        self.out.publish_mode(mode)

    def _enter_planner(self, reason: str) -> None:
        self.chunk_id, self.settle_since, self.release = None, None, None
        self._hold_arm()
        self._set_mode(PLANNER, reason)
        self.target, self.plan_end = None, None
        self.plan_id = f"plan-{self.episode.number}-{next(self.ids)}-{self.tag}"
        self.plan_sent = self.now()
        self.episode.planner_calls += 1
        self.out.request_plan(self.plan_id, self._grip_setpoint(self.plan_sent))

    def _enter_vla(self, reason: str, fallback: bool = False) -> None:
        """To VLA mode; the chunk is asked for once the planner trajectory, which still runs (the indicator
        switches within eps_d of its end), has ended and the arm has settled (see _tick_vla)."""
        self.plan_id, self.settle_since = None, None
        if fallback:
            self.episode.planner_fallbacks += 1
            self.indicator.force(ind.Source.VLA)
        self._set_mode(VLA, reason)
        early, self.early_chunk = self.early_chunk, None
        if early is not None and early[0] == self.chunk_id:
            self._execute_chunk(early[1])
        elif self.chunk_id is None:
            self.next_chunk_at = self.now()

    def _hide_latency(self, now: float) -> None:
        """Latency hiding: a skill's first chunk asked for while the planner trajectory has the measured VLA
        latency to go, for an observation at its end: one of the arm still in transit would start the chunk
        where the arm no longer is (the start check rejects it). The request waits at the VLA instead."""
        if (self.p.latency_hiding and self.vla_latency_s > 0 and self.chunk_id is None
                and self.plan_end - now < self.vla_latency_s):
            self._request_chunk(not_before=self.plan_end)

    def _request_chunk(self, not_before: float) -> None:
        self.chunk_id = f"chunk-{self.episode.number}-{next(self.ids)}-{self.tag}"
        self.chunk_error = None
        # A request made early (latency hiding) is answered no sooner than for an observation at not_before: its
        # latency and its timeout count from then.
        self.chunk_from = max(self.now(), not_before)
        self.episode.chunk_queries += 1
        self.out.request_chunk(self.chunk_id, not_before)

    # ---- planner results ----
    def plan_status(self, plan_id: str, values: dict[str, str], error: bool, message: str) -> None:
        """The planner's status of a request (``values``: its key-values; ``error``: level ERROR)."""
        own = self.running and plan_id.startswith(f"plan-{self.episode.number}-") \
            and plan_id.endswith(f"-{self.tag}")                        # this episode's, of this arbiter
        if own and "total_ms" in values:
            try:
                self.episode.planner_compute_ms += duration(values, "total_ms")
            except ValueError:
                self.reject("planner_status", f"total_ms {values['total_ms']!r} is not a finite time >= 0")
        if plan_id != self.plan_id or self.mode != PLANNER:
            return
        result = values.get("result", "")
        if result in PLANNER_FAILURES or error:
            self._enter_vla(f"planner {result or 'error'}: {message}; the VLA takes this transit", fallback=True)

    def plan(self, plan_id: str, plan: Trajectory | Exception) -> None:
        """The planner's trajectory for ``plan_id`` (an exception: one that could not be read, and why)."""
        if plan_id != self.plan_id or self.mode != PLANNER or self.q is None:
            return
        try:
            if isinstance(plan, Exception):
                raise plan
            positions = checked(self.arm_limits, plan.names, plan.times, plan.positions, self.q[:6], plan.velocities)
            q_goal = self.q[:6].copy()
            q_goal[self.arm_limits.index(list(plan.names))] = positions[-1]
        except (ValueError, IndexError) as exc:
            self.reject("plan", str(exc))
            self._enter_vla(f"planner trajectory rejected: {exc}; the VLA takes this transit", fallback=True)
            return
        self.target = self.kinematics.fk(q_goal)[0]
        self.plan_duration = float(plan.times[-1])
        self.plan_end = self.now() + self.plan_duration
        self._command_arm(plan.names, plan.times, positions, plan.velocities)
        self.out.log("info", f"{self.plan_id}: forwarding a {self.plan_duration:.2f} s trajectory to the hover pose"
                             f" {np.round(self.target, 3).tolist()}")

    # ---- VLA results ----
    def vla_status(self, request_id: str, ok: bool, message: str, values: dict[str, str]) -> None:
        """The VLA's status of a request (``ok``: level OK; ``values``: its key-values)."""
        ep = self.episode
        if ep is None or ep.end is not None or not ok:
            if request_id == self.chunk_id and not ok:
                self.out.log("warn", f"VLA request {request_id}: {message}")
                self.chunk_error = message or "VLA error status"
            return
        if values.get("kind") == "features":
            ep.feature_queries += 1
        try:
            compute, wait = duration(values, "compute_ms") / 1e3, duration(values, "emulated_wait_ms") / 1e3
        except ValueError:
            self.reject("vla_status", f"compute_ms / emulated_wait_ms not finite times >= 0 in {values}")
            return
        ep.vla_compute_s += compute
        ep.vla_wait_s += wait

    def chunk(self, chunk_id: str, chunk: Trajectory | Exception) -> None:
        """The VLA's action chunk for ``chunk_id`` (an exception: one that could not be read, and why)."""
        probing = self.mode == FAULT and self.fault_cause == "vla"
        if chunk_id != self.chunk_id or self.q is None:
            return
        self.vla_latency_s = max(self.now() - self.chunk_from, 0.0)
        if self.running:
            self.episode.chunk_latency_s += self.vla_latency_s
            self.episode.chunks_received += 1
        if self.mode == PLANNER:  # latency hiding: asked for before the arrival, executed on it (_enter_vla)
            self.early_chunk = (chunk_id, chunk)
        elif self.mode == VLA or probing:
            self._execute_chunk(chunk, probing)

    def _execute_chunk(self, chunk: Trajectory | Exception, probing: bool = False) -> None:
        """The requested chunk, validated: its first ``n_action_steps`` actions to the controllers."""
        now = self.now()
        try:
            if isinstance(chunk, Exception):
                raise chunk
            if not 0 < len(chunk.positions) <= MAX_CHUNK_POINTS:
                raise ValueError(f"{len(chunk.positions)} points: 1 to {MAX_CHUNK_POINTS} expected")
            if set(chunk.names) != set(robot_model.ALL_JOINTS):
                raise ValueError(f"chunk joints {chunk.names}, expected {list(robot_model.ALL_JOINTS)}")
            period = float(np.median(np.diff(chunk.times)) if len(chunk.times) > 1 else chunk.times[0])
            if abs(period * self.p.control_rate_hz - 1) > 0.1:   # executed at this rate: faster or slower
                raise ValueError(f"chunk actions {period * 1e3:.1f} ms apart, the control period here"
                                 f" {1e3 / self.p.control_rate_hz:.1f} ms: set the vla node's control_rate_hz"
                                 " to the arbiter's")
            actions = np.asarray(chunk.positions, dtype=float)[: self.p.n_action_steps]
            actions = actions[:, [chunk.names.index(n) for n in robot_model.ALL_JOINTS]]
            steps = (np.arange(len(actions)) + 1) / self.p.control_rate_hz
            arm = checked(self.arm_limits, robot_model.ARM_JOINTS, steps, actions[:, :6], self.q[:6])
            # The gripper part is rate-limited from the measured opening, not rejected for its speed: a VLA
            # may step it (open / close), and a gripper squeezing a block drifts between the observation and
            # now while its fingers meet the block; the drivers take it from where the fingers are.
            # Its targets are clipped into the gripper's range first: a policy's "closed" or "open" beyond the
            # fingers' travel (-5 mm, say) is that end of it, not a chunk outside the limits.
            max_step = GRIPPER_RATE_MARGIN * self.grip_limits.velocity / self.p.control_rate_hz
            grip = traj.rate_limit(self.q[6:], self.grip_limits.clip(actions[:, 6:]), max_step,
                                   GRIPPER_FIRST_STEP * max_step)
            grip = checked(self.grip_limits, (robot_model.GRIPPER_JOINT,), steps, grip, self.q[6:])
        except traj.TrajectoryRejected as exc:
            self.hold()
            if exc.kind != "start":
                self._chunk_rejected(exc)
                return
            # Sound in itself, but it starts where the arm was when the observation was taken, not where it
            # is: the arm is stopped and a new chunk requested (no VLA failure: not counted towards a fault).
            self.reject("chunk_start", f"{self.chunk_id}: {exc}")
            self.episode.chunks_out_of_reach += 1
            self.chunk_id, self.chunk_error = None, None
            self.next_chunk_at = now
            return
        except (ValueError, IndexError) as exc:
            self.hold()
            self._chunk_rejected(exc)
            return
        self.chunk_id = None
        self.chunk_retry = 0
        if probing:
            self._resume("the VLA answered again", have_chunk=True)
        self._command_arm(robot_model.ARM_JOINTS, steps, arm)
        self._command_gripper(now, steps, grip)
        self.next_chunk_at = now + len(actions) / self.p.control_rate_hz

    def _chunk_rejected(self, exc: Exception) -> None:
        """A malformed chunk: a failed request (the tick retries, then faults)."""
        self.reject("chunk", f"{self.chunk_id}: {exc}")
        self.chunk_error = f"chunk rejected: {exc}"

    # ---- the control loop: Eq. 10 at the control rate ----
    def _missing(self) -> list[str]:
        """What an episode start waits for."""
        missing = ["the first /joint_states"] if self.q is None else []
        return missing + [f"a reader of {topic}" for topic in self.out.unheard()]

    def tick(self) -> None:
        if self.pending is not None and (not self._missing() or self.now() - self.pending[1] > self.p.start_wait_s):
            self.start_episode(self.pending[0], waited=True)
        if not self.running or self.estopped:
            return
        ep = self.episode
        now = self.now()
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
        squeezing = self.squeeze.update(float(self.q[6]), self._grip_setpoint(now), now, self.fingers)
        switch = self.indicator.update(ee, self.target if self.mode == PLANNER else None, float(self.q[6]),
                                       self.objects if self.p.mode == "height" else None, squeezing)
        if self.mode == PLANNER:
            self._tick_planner(now, switch)
        elif self.mode == VLA:
            self._tick_vla(now, switch)

    def _stale_reason(self, age: float, received_age: float) -> str:
        reason = (f"/joint_states stale: the newest measured {age * 1000:.0f} ms ago (joint_state_timeout_s"
                  f" {self.p.joint_state_timeout_s:.2f})")
        if self.now() - self.js_backwards <= self.p.joint_state_timeout_s:
            reason += (", though states keep coming, stamped before the last one (ignored as out of order): the"
                       " driver's clock went back, or a second publisher")
        elif age - received_age > self.p.joint_state_timeout_s / 2:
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
        self._hide_latency(now)
        allowed = max(self.plan_duration * self.p.duration_scale, self.plan_duration + OVERDUE_MIN_S)
        if now - (self.plan_end - self.plan_duration) > allowed:
            distance = np.linalg.norm(self.kinematics.fk(self.q[:6])[0] - self.target)
            self._hold_arm()
            self._enter_vla(f"trajectory ran past {self.p.duration_scale:.1f}x its duration (at least"
                            f" {OVERDUE_MIN_S:.1f} s more)"
                            f" {distance * 1000:.0f} mm short of the target; stopped, the VLA takes over",
                            fallback=True)

    def _tick_vla(self, now: float, switch: ind.Switch | None) -> None:
        if switch is not None and switch.source == ind.Source.PLANNER:
            if switch.grasped:
                # A grasp ended (g_s = closed, or in height mode an object lifted), so close it: the fingers
                # read closed once below gripper_close_below, which a chunk that ends mid-close can leave them
                # at short of the block (a set-point of 45-48 mm above a 40 mm block, which the planner's
                # transit then leaves behind: seen in the graph, the same grasp over and over). The gripper
                # is driven to its lower limit; one squeezing an object stops on it (hold keeps that
                # set-point). Not after a place: the height rule ends one while the fingers open, still
                # "closed" by the hysteresis below gripper_open_above, and closing them there took the block
                # just put down on the tower along on the transit (seen on `stack`, seeds 2002, 2003).
                self._grip_to(now, float(self.grip_limits.lower[0]), float(self.q[6]))
                self._enter_planner(switch.reason)
                return
            self.release = (now, switch.reason)
        if self.release is not None:
            self._tick_release(now)
            return
        if self.chunk_id is None:
            if self.plan_end is not None and now < self.plan_end:
                # Arrived within eps_d before the trajectory ended (it started there: a hover above where the
                # arm is, at another wrist yaw): the arm at rest before the trajectory moves it is no
                # observation to start the chunk from. Asked for at its end (or latency hiding's time).
                self._hide_latency(now)
                return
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
        self.hold()
        if self.chunk_retry >= self.p.chunk_retries:
            self._fault("vla", f"VLA: {failure}, after {self.chunk_retry + 1} requests")
            self.next_chunk_at = now + self.p.fault_probe_period_s
            return
        self.chunk_retry += 1
        self.out.log("warn", f"VLA: {failure}; holding, retry {self.chunk_retry}/{self.p.chunk_retries} in"
                             f" {self.p.chunk_retry_delay_s:.2f} s")
        self.next_chunk_at = now + self.p.chunk_retry_delay_s

    def _tick_release(self, now: float) -> None:
        """A place ended: the hand-over waits for the fingers to rest, the VLA's chunk running on (no new one is
        asked for). The release is finished then: a plan from fingers still opening would start its transit
        narrower than they end, and the task's success comes with the release (the stand-in's last release of
        a `single` episode crossed 60 mm 36 ms before /sim/task_success, and the episode went on in planner
        mode)."""
        since, reason = self.release
        if self.fingers.at_rest(now, self.p.release_still_s):
            self._enter_planner(f"{reason}; fingers at rest at {self.fingers.opening * 1000:.0f} mm"
                                f" {now - since:.2f} s later")
        elif now - since >= self.p.release_wait_s:
            self._enter_planner(f"{reason}; fingers still moving after release_wait_s {self.p.release_wait_s:.1f} s")

    def _chunk_failure(self, now: float) -> str | None:
        """Why the outstanding chunk request failed (an error status, a rejected chunk, the timeout), or None."""
        if self.chunk_error:
            return self.chunk_error
        if now - self.chunk_from > self.p.chunk_timeout_s:
            return f"no chunk within {self.p.chunk_timeout_s:.1f} s"
        return None

    # ---- faults: hold, then resume once the cause has cleared ----
    def _fault(self, cause: str, reason: str) -> None:
        if self.mode != FAULT:
            # A place that had ended (its fingers still to rest) resumes with its transit.
            self.fault_from, self.fault_since = PLANNER if self.release else self.mode, self.now()
            self.episode.faults += 1
        self.fault_cause, self.release = cause, None
        self.episode.last_fault = reason
        self.plan_id, self.target, self.plan_end = None, None, None
        if cause != "vla":
            self.chunk_id = None
        self.hold()
        self._set_mode(FAULT, reason)

    def _tick_fault(self, now: float) -> None:
        if now - self.fault_since > self.p.fault_timeout_s:
            self._finish("fault", f"{self.episode.last_fault}; not cleared within {self.p.fault_timeout_s:.0f} s")
            return
        if self.fault_cause == "joint_states":
            if now - self.q_stamp <= self.p.joint_state_timeout_s:
                self._resume("/joint_states fresh again")
            return
        # VLA: one probe request at a time; a valid chunk answering it resumes (see chunk()), executed from where
        # the arm is held: of an observation at or after the probe, not the newest whatever its age.
        if self.chunk_id is None:
            if now >= self.next_chunk_at:
                self._request_chunk(not_before=now)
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
        reason = f"fault cleared ({reason}) after {self.now() - self.fault_since:.1f} s; resuming {self.fault_from}"
        if self.fault_from == PLANNER:
            self._enter_planner(reason)
        elif have_chunk:
            self._set_mode(VLA, reason)
        else:
            self._enter_vla(reason)

    # ---- commands ----
    def hold(self) -> None:
        """Hold the arm, and the gripper where it is; a gripper squeezing an object (its set-point below the
        measured opening) keeps its set-point, so that a grasped block does not slip out. With the joint
        states stale the arm is held where the last command has it now (the measured joints of
        ``joint_state_timeout_s`` ago or more would pull a moving arm back, faster than a driver accepts)."""
        now, q = self.now(), self.q
        stale = q is not None and now - self.q_stamp > self.p.joint_state_timeout_s
        self._hold_arm(self._arm_setpoint(now) if stale else None)
        if q is not None:
            setpoint = self._grip_setpoint(now)
            opening = float(q[6]) if setpoint is None else min(float(q[6]), setpoint)
            self._grip_to(now, opening, float(q[6]))

    def _grip_to(self, now: float, opening: float, measured: float) -> None:
        """The gripper to ``opening`` in one segment. The drivers check it from where the fingers are
        (``measured``): a set-point far below them is reached no faster than the gripper's velocity limit
        allows (fingers on a block stay on it)."""
        reach_s = abs(opening - measured) / (GRIPPER_RATE_MARGIN * float(self.grip_limits.velocity[0]))
        self._command_gripper(now, [max(HOLD_S, reach_s)], self.grip_limits.clip(np.array([[opening]])), [[0.0]])

    def _command_gripper(self, now: float, times, openings, velocities=None) -> None:
        openings = np.asarray(openings, dtype=float)
        self.out.command_gripper(times, openings, velocities)
        self.grip_command = (now, np.asarray(times, dtype=float), openings[:, 0])

    def _hold_arm(self, at: np.ndarray | None = None) -> None:
        """Stay where the joints are (or at ``at``), at zero velocity (clipped into the limits: a reading may
        sit a hair outside)."""
        q = self.q[:6] if at is None and self.q is not None else at
        if q is not None:
            self._command_arm(robot_model.ARM_JOINTS, [HOLD_S], [self.arm_limits.clip(q)], [np.zeros(6)])

    def _command_arm(self, names, times, positions, velocities=None) -> None:
        """To the arm controller, and kept for ``_arm_setpoint``: all six joints, from where the command before
        had them (the measured ones before the first)."""
        self.out.command_arm(names, times, positions, velocities)
        now = self.now()
        start = self._arm_setpoint(now)
        rows = np.tile(self.q[:6] if start is None else start, (len(times) + 1, 1))
        rows[1:, self.arm_limits.index(list(names))] = positions
        self.arm_command = (now, np.concatenate([[0.0], np.asarray(times, float)]), rows)

    def _grip_setpoint(self, now: float) -> float | None:
        """Where the last gripper command has the opening at ``now``, None if none."""
        return traj.commanded(self.grip_command, now)

    def _arm_setpoint(self, now: float) -> np.ndarray | None:
        """Where the last arm command has the joints at ``now``, None if none."""
        return traj.commanded(self.arm_command, now)

    # ---- reports ----
    def metrics(self) -> dict | None:
        """The episode's ``/skipvla/metrics`` values so far (None before the first episode)."""
        if self.episode is None:
            return None
        return {**self.episode.metrics(self.now()), "indicator": self.p.mode, "vla_latency_last_s": self.vla_latency_s}

    def diagnostics(self) -> tuple[str, str, dict]:
        """(level: ok | warn | error, message, values) of the arbiter's ``/diagnostics`` status since the last
        call: warn if inputs were rejected meanwhile."""
        total = sum(self.rejected.values())
        values = {"mode": self.mode, "estop": self.estopped, "estops": self.estops,
                  "estop_hold_ms": "" if self.estop_hold_ms is None else f"{self.estop_hold_ms:.1f}",
                  "fault_cause": self.fault_cause or "",
                  "joint_state_age_ms": f"{(self.now() - self.q_stamp) * 1e3:.1f}" if self.q is not None else "",
                  "episodes": self.episodes, "rejected_total": total,
                  **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())},
                  "last_rejection": self.last_rejection}
        if self.mode in (FAULT, ESTOP):
            level, message = "error", self.mode
        elif total > self._reported:  # bad input this period
            level, message = "warn", f"{total - self._reported} inputs ignored"
        else:
            level, message = "ok", self.mode
        self._reported = total
        return level, message, values
