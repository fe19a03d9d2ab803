"""Joint trajectory commands with ros2_control JointTrajectoryController semantics, without ROS.

Shared by every arm driver of the package (``sim_arm``, ``yam_driver``) so that they take commands the
same way: a new trajectory replaces the current one, starting from where the joints are; positions are
interpolated in time (linear between points, cubic Hermite where the command gives velocities); the
joints hold the last point at the end. A command is checked as a whole before it replaces anything:
unknown joint names, NaN or Inf, empty or non-increasing times, positions outside the limits or
implied velocities beyond them are rejected with the reason, and the joints keep what they were doing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class TrajectoryRejected(ValueError):
    """A command that must not be executed; ``str()`` is the reason, for the log, ``kind`` a short name of
    it for per-reason counters (unknown_joint, duplicate_joint, no_joints, empty, too_many_points, size,
    nan, time_order, position_limit, start_tolerance, velocity_limit; the drivers add estop)."""

    def __init__(self, reason: str, kind: str = "invalid"):
        super().__init__(reason)
        self.kind = kind


class Estop:
    """A driver's own e-stop, from ``/skipvla/estop``: while it is on, :meth:`check` refuses every command.
    ``count``: how often it went on."""

    REFUSAL = "the e-stop is on (/skipvla/estop true): commands are refused until it is false"
    ON = "e-stop: holding the arm where it is; commands refused until /skipvla/estop is false"
    OFF = "e-stop released: commands accepted again"

    def __init__(self):
        self.on, self.count = False, 0

    def set(self, on: bool) -> bool | None:
        """Take a message: True when it went on now (the caller holds the arm), False when it went off, None
        when nothing changed."""
        on = bool(on)
        change = None if on == self.on else on
        self.on = on
        self.count += change is True
        return change

    def check(self) -> None:
        if self.on:
            raise TrajectoryRejected(self.REFUSAL, "estop")

    def values(self) -> dict:
        """Its /diagnostics keys."""
        return {"estop": "on" if self.on else "off", "estops": self.count}


@dataclass(frozen=True)
class JointLimits:
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray  # [unit/s], > 0

    @classmethod
    def make(cls, names, lower, upper, velocity) -> "JointLimits":
        lower, upper, velocity = (np.asarray(v, dtype=float).reshape(-1) for v in (lower, upper, velocity))
        if not (len(names) == lower.size == upper.size == velocity.size):
            raise ValueError("joint limits: names, lower, upper and velocity must have one entry per joint")
        if np.any(lower > upper) or np.any(velocity <= 0):
            raise ValueError("joint limits: need lower <= upper and velocity > 0")
        return cls(tuple(names), lower, upper, velocity)

    def index(self, names) -> np.ndarray:
        unknown = [n for n in names if n not in self.names]
        if unknown:
            raise TrajectoryRejected(f"unknown joint names {unknown}; this controller has {list(self.names)}",
                                     "unknown_joint")
        if len(set(names)) != len(names):
            raise TrajectoryRejected(f"duplicate joint names in {list(names)}", "duplicate_joint")
        return np.array([self.names.index(n) for n in names], dtype=int)

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)

    def subset(self, names) -> "JointLimits":
        """The limits of some of the joints, in the order of ``names`` (e.g. one controller's joints)."""
        index = [self.names.index(n) for n in names]
        return JointLimits.make(tuple(names), self.lower[index], self.upper[index], self.velocity[index])


@dataclass(frozen=True)
class Trajectory:
    """A validated command over all joints of a controller (joints the command did not name hold)."""
    start_time: float          # [s] on the caller's clock; the first segment starts here
    times: np.ndarray          # [P] time_from_start of each point [s], strictly increasing, > 0 or == 0
    positions: np.ndarray      # [P + 1, J] with row 0 the start state
    velocities: np.ndarray | None  # [P + 1, J] or None for linear interpolation

    @property
    def end_time(self) -> float:
        return self.start_time + float(self.times[-1])

    def sample(self, t: float) -> np.ndarray:
        """Positions at time ``t`` (held at the start before it and at the last point after it)."""
        knots = np.concatenate([[0.0], self.times])
        s = t - self.start_time
        if s <= 0.0:
            return self.positions[0].copy()
        if s >= knots[-1]:
            return self.positions[-1].copy()
        k = int(np.searchsorted(knots, s, side="right")) - 1
        h = knots[k + 1] - knots[k]
        u = (s - knots[k]) / h
        q0, q1 = self.positions[k], self.positions[k + 1]
        if self.velocities is None:
            return q0 + u * (q1 - q0)
        v0, v1 = self.velocities[k] * h, self.velocities[k + 1] * h
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        return h00 * q0 + h10 * v0 + h01 * q1 + h11 * v1


def start_time(stamp: float, ros_now: float, now: float) -> float:
    """When a command starts, as JTC reads ``header.stamp``: at the stamp, or on receipt when it is zero; on
    the driver's own clock ``now`` (monotonic) by the offset from ROS time (``ros_now``) at receipt. The
    drivers run their trajectories on the monotonic clock: a step of the system clock (NTP, a manual set)
    moves ROS time, and it moved the set-point of a running trajectory by as much."""
    return stamp - ros_now + now if stamp > 0.0 else now


def commanded(command: tuple | None, t: float) -> float | np.ndarray | None:
    """Where a command sent (start [s], times [P] from it, positions [P] or [P, J]) has the joints at ``t``:
    linear between its points, at its first before it and at its last after it (a sender's estimate of the
    set-point, not the driver's: that continues from its own); None for no command."""
    if command is None:
        return None
    start, times, values = command
    values = np.asarray(values, dtype=float)
    if values.ndim == 1:
        return float(np.interp(t - start, times, values))
    return np.array([np.interp(t - start, times, values[:, j]) for j in range(values.shape[1])])


def hold(start_time: float, q: np.ndarray) -> Trajectory:
    """A trajectory that stays at ``q``."""
    q = np.asarray(q, dtype=float)
    return Trajectory(start_time, np.array([1e-3]), np.stack([q, q]), None)


def rate_limit(start: np.ndarray, positions: np.ndarray, max_step: np.ndarray,
               first_step: np.ndarray | None = None) -> np.ndarray:
    """``positions`` [P, J] moved no more than ``max_step`` [J] from ``start`` [J] and from each other, point by
    point: what a position-controlled gripper does with a step in its set-point (a VLA's open / close
    command), made explicit. ``first_step``: the bound of the move from ``start`` where it is smaller (a start
    read a while ago, from which the joint may have moved since). NaN stays NaN (a later check rejects it)."""
    out = np.empty_like(np.asarray(positions, dtype=float))
    prev = np.asarray(start, dtype=float)
    for i, p in enumerate(np.asarray(positions, dtype=float)):
        step = max_step if i or first_step is None else first_step
        prev = np.clip(p, prev - step, prev + step)
        out[i] = prev
    return out


def build(limits: JointLimits, current: np.ndarray, start_time: float, joint_names, times, positions,
          velocities=None, *, velocity_tolerance: float = 0.02, start_tolerance: float = 1e-3,
          position_tolerance: float = 1e-3, max_points: int = 10_000,
          measured: np.ndarray | None = None, now: float | None = None) -> Trajectory:
    """Check a command and turn it into a :class:`Trajectory` starting from ``current`` at ``start_time``.

    ``joint_names``: a subset of the controller's joints; ``times``: [P] time_from_start [s];
    ``positions``: [P, len(joint_names)]; ``velocities``: same shape, or None / empty.
    A first point at time 0 must be within ``start_tolerance`` of the current position (as JTC).
    ``velocity_tolerance``: the fraction by which an implied velocity may exceed its limit;
    ``position_tolerance``: how far [rad or m] a point may lie outside its limits (it is clipped to them).
    ``measured``: where the joints physically are, if that is not ``current`` (the set-point); the first
    segment's velocity is then checked from it. A gripper squeezing a block has its set-point at 0 but its
    fingers at the block's width, and an arm pressing on an obstacle has its set-point inside it: a command
    from where they are moves them from there (checked from the set-point, every command a sender makes
    from the measured joints was rejected, and the held set-point kept the arm pinned: seen on `multi`). A
    joint whose first point lies on the other side of it from its set-point (the squeeze let go of, the
    obstacle left) starts from where it is measured; one whose first point is on the set-point's side (a
    squeeze kept) from the set-point.
    ``now``: the receipt time on the caller's clock; a command that ends before it is rejected (as JTC: a
    stamp on another clock, or one delayed past its end, would jump the set-point to its last point), and one
    stamped before it starts at it, whole (unlike JTC, which skips the part already elapsed: a jump).
    ``max_points``: 10 000 (100 s at 100 Hz; a planner trajectory has hundreds, a chunk tens): building one
    runs under the driver's lock, which its control loop needs.
    Raises :class:`TrajectoryRejected` with the reason.
    """
    index = limits.index(list(joint_names))
    if len(index) == 0:
        raise TrajectoryRejected("no joint names", "no_joints")
    times = np.asarray(times, dtype=float).reshape(-1)
    if times.size == 0:
        raise TrajectoryRejected("no trajectory points", "empty")
    if times.size > max_points:
        raise TrajectoryRejected(f"{times.size} points: more than the {max_points} accepted", "too_many_points")
    try:
        pos = np.asarray(positions, dtype=float).reshape(times.size, len(index))
    except ValueError:
        raise TrajectoryRejected(
            f"positions do not match: {times.size} points of {len(index)} joints expected", "size") from None
    vel = None
    if velocities is not None and np.size(velocities) > 0:
        try:
            vel = np.asarray(velocities, dtype=float).reshape(times.size, len(index))
        except ValueError:
            raise TrajectoryRejected("velocities do not match the positions in size", "size") from None
    for label, arr in (("time_from_start", times), ("positions", pos), ("velocities", vel)):
        if arr is not None and not np.all(np.isfinite(arr)):
            raise TrajectoryRejected(f"NaN or Inf in {label}", "nan")
    if times[0] < 0 or np.any(np.diff(times) <= 0):
        raise TrajectoryRejected("time_from_start must be >= 0 and strictly increasing (time runs backwards)",
                                 "time_order")
    if now is not None and start_time + times[-1] < now:
        raise TrajectoryRejected(f"the command ended {now - start_time - times[-1]:.3f} s before it was received"
                                 " (header.stamp on another clock, or a delayed command)", "in_the_past")
    if now is not None:
        # One stamped in the past but not over starts on receipt: JTC samples it at the stamp's time and so skips
        # its elapsed part, a jump of the set-point (on the real arm, as fast as the motors' PD loop goes).
        start_time = max(start_time, now)
    lo, hi = limits.lower[index], limits.upper[index]
    bad = np.argwhere((pos < lo - position_tolerance) | (pos > hi + position_tolerance))
    if bad.size:
        p, j = bad[0]
        raise TrajectoryRejected(
            f"point {p}: {joint_names[j]}={pos[p, j]:.4f} outside its limits [{lo[j]:.4f}, {hi[j]:.4f}]",
            "position_limit")
    pos = np.clip(pos, lo, hi)  # within the tolerance: a reading a hair outside, as joint states give them
    current = np.asarray(current, dtype=float).reshape(len(limits.names))
    full = np.repeat(current[None, :], times.size + 1, axis=0)
    full[1:, index] = pos
    if times[0] == 0.0:
        jump = np.abs(full[1] - full[0])
        if np.any(jump > start_tolerance):
            j = int(np.argmax(jump))
            raise TrajectoryRejected(
                f"first point at time 0 is {jump[j]:.4f} away from the current {limits.names[j]}"
                f" (start tolerance {start_tolerance})", "start_tolerance")
        full[0] = full[1]
        times = times.copy()
        times[0] = min(1e-3, times[1] / 2) if times.size > 1 else 1e-3
    if measured is not None:
        measured = np.asarray(measured, dtype=float).reshape(len(limits.names))
        # A joint whose set-point lies beyond where it is, on the side away from the first point, starts where it
        # is: from the set-point its first segment swept the set-point through the joint at that segment's
        # speed, and the joint followed it (a squeeze opened at 0.36 m/s against the gripper's 0.2).
        behind = (measured - full[0]) * (full[1] - measured) > 0.0
        full[0, behind] = measured[behind]
    vmax = limits.velocity * (1.0 + velocity_tolerance)
    moves = np.diff(full, axis=0)
    if measured is not None:
        moves[0] = full[1] - measured
    implied = np.abs(moves) / np.diff(np.concatenate([[0.0], times]))[:, None]
    over = np.argwhere(implied > vmax[None, :])
    if over.size:
        p, j = over[0]
        raise TrajectoryRejected(
            f"segment to point {p}: {limits.names[j]} at {implied[p, j]:.3f}/s beyond its velocity limit"
            f" {limits.velocity[j]:.3f}/s", "velocity_limit")
    full_vel = None
    if vel is not None:
        if np.any(np.abs(vel) > vmax[index][None, :]):
            raise TrajectoryRejected("a commanded velocity is beyond its limit", "velocity_limit")
        full_vel = np.zeros_like(full)
        full_vel[1:, index] = vel
        _check_between_points(limits, times, full, full_vel, position_tolerance)
    return Trajectory(float(start_time), times, full, full_vel)


def _check_between_points(limits: JointLimits, times, positions, velocities, position_tolerance) -> None:
    """The cubic Hermite segments between the points (:meth:`Trajectory.sample`) within the position limits:
    points at a limit with velocities pointing out of it, or velocities that disagree with the points, swing
    past it between them (points at the upper limit with 3.1 rad/s passed it by 0.23 rad). Not their speed, as
    JTC does not: a rest-to-rest segment peaks at 1.5 times its average (the arbiter's holds are such), and
    rejecting those dropped blocks in the graph (the hand-over's close of the gripper was refused)."""
    h = np.diff(np.concatenate([[0.0], times]))[:, None]
    a, c = positions[:-1], positions[1:]
    b, d = velocities[:-1] * h, velocities[1:] * h
    a3, a2 = 2 * a + b - 2 * c + d, -3 * a - 2 * b + 3 * c - d      # p(u) = a3 u^3 + a2 u^2 + b u + a
    with np.errstate(divide="ignore", invalid="ignore"):
        disc = np.sqrt(np.maximum(a2 ** 2 - 3 * a3 * b, 0.0))
        roots = [(-a2 + disc) / (3 * a3), (-a2 - disc) / (3 * a3), -b / (2 * a2)]   # p'(u) = 0 (a3 = 0: linear)
    for u in roots:
        u = np.where(np.isfinite(u), np.clip(u, 0.0, 1.0), 0.0)
        q = ((a3 * u + a2) * u + b) * u + a
        out = np.argwhere((q < limits.lower - position_tolerance) | (q > limits.upper + position_tolerance))
        if out.size:
            p, j = out[0]
            raise TrajectoryRejected(f"segment to point {p}: {limits.names[j]} swings to {q[p, j]:.4f} between the"
                                     f" points, outside its limits [{limits.lower[j]:.4f}, {limits.upper[j]:.4f}]"
                                     " (velocities that disagree with the positions)", "position_limit")
