"""STAND-IN: a scripted sim expert (a demonstrator for recorded datasets, and the actions behind the VLA
node's ``scripted`` backend), no rclpy.

It reads privileged state only (the stand-in's ground-truth objects and the 7 joint positions) and
returns joint-position action chunks ``[k, 7]`` (6 arm joints [rad] + gripper opening [m]) at the control
rate. Internally a phase machine per job (a block to a place):

    to_block (transit to the hover pose, top-down, ``clearance`` above the block's top face; the
    gripper opens on the way) -> descend -> close -> lift -> to_place (transit above the box slot or
    the tower top) -> lower -> open -> retreat

Each phase is a smooth (minimum-jerk) reference at the control rate, in joint space for transits and
along a vertical TCP line (IK per sample) for descend / lift / lower / retreat. The plan of all the
jobs left is one sequence of samples; each call finds where the real arm is on it (the nearest sample
ahead of the last one, preferring the latest of equals, so a gripper blocked by the block does not stall
it) and returns the next ``k`` samples, so it can be called chunk by chunk with the real (lagging) joint
state, with any part of each chunk executed. It replans from the state when the arm is off the plan
(e.g. another controller moved it), when the block moved before the grasp, slipped out of the grasp,
or did not end up at its place, when the block it stacks on is more than STACK_TOLERANCE from where the
place was planned (knocked), when the gripper closed on nothing, and when the arm makes no progress
along it for STALL_CHUNKS calls (blocked by something). A block turned onto an edge in the grasp stops the
fingers wider than the release opening: it is held all the same, and let go fully open (also when it rises
with the fingers after a release). A block to be moved that has another block resting on it is uncovered
first: the block on top is put down on a free spot of the table.

Speed: teleoperation-like, one pick-and-place in about 8 s at ``speed=1`` (the paper's pi0.5 baseline
takes 8.3 s on LIBERO-object); ``speed`` scales every velocity.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import Kinematics
from skipvla_ros.core.trajectory import JointLimits
from skipvla_ros.standins.yam_sim import (BLOCK_RADIUS, BLOCK_SIZE, BOX_WALL, LAYOUT_ANGLE, MIN_BLOCK_BOX_GAP,
                                          MIN_BLOCK_DISTANCE, MULTI_COLOURS, TASKS, SimObject, box_gap,
                                          stacked)

log = logging.getLogger(__name__)
# Fingers at most this far apart, with a block between them, hold it: across its faces (40 mm) or, turned in
# the grasp, its diagonal (56.6 mm, seen on `stack` after a transit); below the release opening (65 mm).
HELD_OPENING = BLOCK_SIZE * np.sqrt(2) + 0.004
# Turned onto an edge or a corner in the grasp, a block stops the fingers at up to its body diagonal (69.3 mm),
# wider than the release opening: with its centre within WEDGED_DISTANCE of the TCP it is held as well, and let
# go fully open (seen on `multi` and `stack`, 10 mm from the TCP at 66 mm, and on `multi`, VLA-only at 1.0 s,
# seed 2005, 25-27 mm from it at 67 mm, carried up by the retreat: taken for "not held", the expert planned to
# go for it from above, out of reach, and held until the timeout). A block let go at its place is 4 mm from the
# TCP, and any other block at least a block's width from it.
WEDGED_OPENING = BLOCK_SIZE * np.sqrt(3) + 0.004
WEDGED_DISTANCE = 0.035
SQUEEZE_CONTACT = BLOCK_SIZE + 0.008  # a squeezing reference is reached once the fingers are this close (or a
#                                     held block's job, turned or wedged: where they stopped on it, when planned)
RELEASE_OPENING = min(BLOCK_SIZE + 0.025, robot_model.GRIPPER_MAX_OPENING)
# `stack`: the demonstrator's order, bottom to top, fixed as `multi`'s is (the sim takes any order). The order
# used to be the most central block first, then the nearest: a rule of the scene's geometry that the scorer
# learnt poorly (0.52-0.60 top-1 at segment starts) and that sent held blocks to the wrong block's hover.
STACK_ORDER = ("red_block", "green_block", "blue_block")
# An arm that advanced less than STALL_SAMPLES along the plan over the last STALL_CHUNKS calls (chunks) is blocked
# (seen: `stack`, going down through a block resting on the one to pick): the plan is made again from the state.
STALL_CHUNKS = 3
STALL_SAMPLES = 3
# `stack`: a block is carried to where the block below it was planned to end; one that landed further off than
# this is gone for where it is (seen: green pushed 11 mm along red, blue placed over its edge tipped off the tower)
STACK_TOLERANCE = 0.005


@dataclass
class _Job:
    block: str                 # name of the block to move, e.g. "red_block"
    place: str                 # "box", "stack" or "table" (a free spot: a block moved off another, not a task's job)
    level: int = 0             # stack: how many blocks are below it


def _yaw(quat) -> float:
    x = Rotation.from_quat(quat).as_matrix()[:, 0]
    return float(np.arctan2(x[1], x[0]))


def _min_jerk(n: int) -> np.ndarray:
    """n samples of the minimum-jerk time law s(tau) in (0, 1], ending at 1."""
    tau = np.arange(1, n + 1) / n
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


class ScriptedExpert:
    """STAND-IN scripted expert; see the module docstring.

    ``task``: ``single`` | ``multi`` | ``stack``; ``colour``: the block of ``single``;
    ``control_rate_hz``: rate of the chunk samples; ``speed``: scales all velocities (1 = about 8 s per
    pick-and-place); ``clearance``: hover height of the TCP above the target's top face [m] (>= 0.08);
    ``transit_speed``, ``vertical_speed``: peak TCP speeds [m/s] at ``speed=1``; ``gripper_speed``:
    opening rate [m/s]; ``pregrasp_opening``: opening before the grasp [m]; ``seed``: of the random IK
    restarts; ``limits``: the joint limits the commands are checked against (default: the model's): arm
    references peak at 45 % of their velocities (the gripper at 75 %), and no action is more than 90 % of
    them away from the state it starts from.
    """

    def __init__(self, task: str, colour: str = "red", control_rate_hz: float = 30.0, speed: float = 1.0,
                 clearance: float = 0.08, transit_speed: float = 0.35, vertical_speed: float = 0.14,
                 gripper_speed: float = 0.15, pregrasp_opening: float = 0.075, seed: int = 0,
                 limits: JointLimits | None = None):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; one of {TASKS}")
        if clearance < 0.08:
            raise ValueError("clearance must be >= 0.08 m above the target's top face")
        if speed <= 0 or control_rate_hz <= 0:
            raise ValueError("speed and control_rate_hz must be > 0")
        self.task, self.colour = task, colour
        self._all_jobs = self._task_jobs()        # every job of the task, in order (fixed for the task)
        self.rate, self.speed, self.clearance = float(control_rate_hz), float(speed), float(clearance)
        self.transit_speed, self.vertical_speed = transit_speed * speed, vertical_speed * speed
        limits = limits or robot_model.joint_limits()
        self.joint_speed = 0.45 * limits.velocity[:6]                  # peak joint speed of a reference
        self.max_velocity = 0.9 * limits.velocity                      # bound of any action from the state
        self.gripper_speed = min(gripper_speed * speed, 0.75 * limits.velocity[6])
        self.pregrasp_opening = pregrasp_opening
        self.kin = Kinematics(seed=seed)
        self._plan: np.ndarray | None = None      # [N, 7] samples
        self._tags: list[tuple[int, str]] = []    # (job index, phase) per sample
        self._jobs: list[_Job] = []
        self._planned_block_pos: dict[int, np.ndarray] = {}
        self._planned_block_goal: dict[int, np.ndarray] = {}    # where each job's block is let go [m]
        self._contact: dict[int, float] = {}                    # jobs of a block held turned or wedged: SQUEEZE_CONTACT
        self._i = 0
        self._track = [0]                # where the arm was on the plan at each call since it was made
        self._done = False
        self.replans = 0
        self.last_replan_reason = ""
        self._hold_reason = ""           # why the first job is out of reach, as last warned
        self.plan_time_s = 0.0

    # ----------------------------------------------------------------- public
    @property
    def done(self) -> bool:
        """True once every job is satisfied (from the objects of the last call) and the arm retreated."""
        return self._done

    def close(self) -> None:
        self.kin.close()

    def chunk(self, joint_positions, objects: list[SimObject], k: int) -> np.ndarray:
        """The next ``k`` actions [k, 7] at the control rate from the real joint state [7] and objects."""
        q = np.asarray(joint_positions, float).reshape(7)
        objs = {o.name: o for o in objects}
        if self._plan is None:
            if not (self._done and all(self._satisfied(j, objs) for j in self._all_jobs)):
                self.last_replan_reason = "a job came undone" if self._done else "no plan"
                self._replan(q, objs)
        elif self._needs_replan(q, objs):
            self._replan(q, objs)
        if self._plan is None:                 # nothing left to do, or out of reach: hold
            out = np.repeat(q[None, :], k, axis=0)
            # squeezing a block in the grasp: a set-point at the measured opening holds it with no force
            if any(self._held(o, q) for o in objects if o.kind == "block"):
                out[:, 6] = 0.0
        else:
            start = self._i + 1
            out = self._plan[start:start + k]
            if len(out) < k:
                out = np.concatenate([out, np.repeat(self._plan[-1:], k - len(out), axis=0)])
        # reachable from the real state within the velocity limits (a blocked gripper lags its reference)
        reach = self.max_velocity[None, :] * (np.arange(1, k + 1)[:, None] / self.rate)
        return np.clip(out, q - reach, q + reach)

    # ----------------------------------------------------------------- jobs and predicates
    def _task_jobs(self) -> list[_Job]:
        if self.task == "single":
            return [_Job(f"{self.colour}_block", "box")]
        if self.task == "multi":
            return [_Job(f"{c}_block", "box") for c in MULTI_COLOURS]
        return [_Job(name, "stack", level) for level, name in enumerate(STACK_ORDER) if level > 0]

    @staticmethod
    def _in_box(block: SimObject, box: SimObject) -> bool:
        local = Rotation.from_quat(box.quat_xyzw).inv().apply(block.position - box.position)
        inner = box.size[:2] / 2 - BOX_WALL
        return bool(np.all(np.abs(local[:2]) < inner) and local[2] < box.size[2] / 2)

    def _satisfied(self, job: _Job, objs) -> bool:
        if job.place == "box":
            return self._in_box(objs[job.block], objs["box"])
        # the job's block and each one below it in STACK_ORDER: stacked as the sim's success predicate has it
        return stacked([objs[name].position for name in STACK_ORDER[:job.level + 1]])

    @staticmethod
    def _where(job: _Job, objs) -> str:
        """Where a job's block is, for a log line."""
        where = f"at {np.round(objs[job.block].position, 3).tolist()}"
        if job.place == "stack":
            return f"{where}, the base at {np.round(objs[STACK_ORDER[0]].position, 3).tolist()}, level {job.level}"
        return f"{where}, the box at {np.round(objs['box'].position, 3).tolist()}"

    @staticmethod
    def _covering(name: str, objs) -> str | None:
        """The block resting on block ``name`` (its centre within a block's width in the table plane and half
        to one and a half blocks higher), if any."""
        pos = objs[name].position
        for other in objs.values():
            d = other.position - pos
            if other.kind == "block" and other.name != name and np.linalg.norm(d[:2]) < BLOCK_SIZE \
                    and 0.5 * BLOCK_SIZE < d[2] < 1.5 * BLOCK_SIZE:
                return other.name
        return None

    @staticmethod
    def _table_spot(name: str, objs) -> np.ndarray:
        """A free spot [x, y] on the table for block ``name``: the nearest to it of a grid over the layout
        region that is as far from the other blocks and the box as the layouts keep them."""
        box = objs["box"]
        others = [o.position[:2] for o in objs.values() if o.kind == "block" and o.name != name]
        spots = [np.array([r * np.cos(a), r * np.sin(a)]) for r in np.linspace(*BLOCK_RADIUS, 5)
                 for a in np.linspace(*LAYOUT_ANGLE, 11)]
        free = [xy for xy in spots if box_gap(xy, box.position[:2], _yaw(box.quat_xyzw)) >= MIN_BLOCK_BOX_GAP
                and all(np.linalg.norm(xy - o) >= MIN_BLOCK_DISTANCE for o in others)]
        if not free:
            raise _Unreachable("no free spot on the table")
        return min(free, key=lambda xy: float(np.linalg.norm(xy - objs[name].position[:2])))

    def _from_tcp(self, block: SimObject, q: np.ndarray) -> float:
        """Distance [m] of the block's centre from the TCP at ``q``."""
        tcp, _ = self.kin.fk(q[:6])
        return float(np.linalg.norm(block.position - tcp))

    def _held(self, block: SimObject, q: np.ndarray) -> bool:
        d = self._from_tcp(block, q)
        return (d < 0.03 and q[6] < HELD_OPENING) or (d < WEDGED_DISTANCE and q[6] < WEDGED_OPENING)

    # ----------------------------------------------------------------- progress and replanning
    def _match(self, q: np.ndarray, window: int) -> tuple[int, float]:
        """Index of the plan sample where the real arm is (searched ahead of the last one; the latest of
        near-equal ones) and the distance to it: joint distance plus the opening error, which counts only
        one way where the reference squeezes (a block between the fingers stops them short of it)."""
        ref = self._plan[self._i:min(len(self._plan), self._i + window)]
        d = np.linalg.norm(ref[:, :6] - q[:6], axis=1)
        tags = self._tags[self._i:self._i + len(ref)]
        contact = np.array([self._contact.get(job, SQUEEZE_CONTACT) for job, _ in tags])
        g = np.where(ref[:, 6] < contact, np.maximum(0.0, q[6] - contact), np.abs(ref[:, 6] - q[6]))
        d = d + 10.0 * g                       # 1 cm of opening weighs like 0.1 rad
        best = float(d.min())
        j = int(np.nonzero(d <= best + 0.004)[0].max())
        return self._i + j, best

    def _needs_replan(self, q: np.ndarray, objs) -> bool:
        reason = self._replan_reason(q, objs)
        if reason:
            self.last_replan_reason = reason
        return bool(reason)

    def _replan_reason(self, q: np.ndarray, objs) -> str:
        """Why the plan must be made again from the state ("" if it need not)."""
        i, dist = self._match(q, window=int(3 * self.rate))
        if dist > 0.08:
            return f"off the plan by {dist:.3f} (another controller moved the arm?)"
        at_end = i >= len(self._plan) - 1
        self._track = [*self._track[-STALL_CHUNKS:], i]
        stalled = not at_end and len(self._track) > STALL_CHUNKS and i - self._track[0] < STALL_SAMPLES
        self._i = i
        job_index, phase = self._tags[i]
        if job_index < 0:                      # releasing after the last job
            self._done = at_end
            return ""
        job = self._jobs[job_index]
        block = objs[job.block]
        if stalled:
            return f"no progress along the plan in {STALL_CHUNKS} chunks ({job.block} -> {job.place}, {phase}:" \
                   " blocked?)"
        for earlier in self._jobs[:job_index]:
            if earlier.place != "table" and not self._satisfied(earlier, objs):
                return f"{earlier.block} is no longer at its place ({self._where(earlier, objs)})"
        if phase in ("to_block", "descend"):
            if np.linalg.norm(block.position - self._planned_block_pos[job_index]) > 0.01:
                return f"{job.block} moved before the grasp"
        elif phase in ("lift", "to_place", "lower"):
            if not self._held(block, q):
                return (f"{job.block} is not in the grasp ({phase}, {self._from_tcp(block, q):.3f} m"
                        f" from the TCP, opening {q[6]:.3f})")
            if job.place == "stack" and phase != "lift":
                below = objs[STACK_ORDER[job.level - 1]]
                off = float(np.linalg.norm(below.position[:2] - self._planned_block_goal[job_index][:2]))
                if off > STACK_TOLERANCE:
                    return f"{below.name} is {off * 1000:.0f} mm from where {job.block} was planned to go on it"
        elif phase == "retreat":
            above = block.position[2] - self._planned_block_goal[job_index][2]
            if above > 0.02:                   # let go, it rises with the fingers: wedged between them
                return f"{job.block} still between the fingers after the release ({above:.3f} m above its place)"
        if at_end:
            if all(self._satisfied(j, objs) for j in self._all_jobs):
                self._done = True
                return ""
            undone = next(j for j in self._all_jobs if not self._satisfied(j, objs))
            return f"the plan ended with {undone.block} not at its place ({self._where(undone, objs)})"
        return ""

    def _replan(self, q: np.ndarray, objs) -> None:
        t0 = time.perf_counter()
        self.replans += 1
        self._jobs = []
        for job in (j for j in self._all_jobs if not self._satisfied(j, objs)):
            cover = self._covering(job.block, objs)
            if cover and cover not in {j.block for j in self._jobs}:
                self._jobs.append(_Job(cover, "table"))     # uncovered first, put down beside
            self._jobs.append(job)
        if self._plan is not None or self.replans == 1:   # a hold tries again every chunk: it warns once instead
            log.info("scripted expert (stand-in) replans: %s; jobs left: %s", self.last_replan_reason,
                     ", ".join(f"{j.block} -> {j.place}" for j in self._jobs) or "none")
        self._i, self._track = 0, [0]
        self._plan, self._tags, self._planned_block_pos, self._planned_block_goal = None, [], {}, {}
        self._contact = {}
        segments = self._jobs_plan(q, objs) if self._jobs else self._release_plan(q)
        if segments:
            self._plan = np.concatenate([q[None, :]] + [seg for _, _, seg in segments])
            self._tags = [(segments[0][0], "start")] + [(i, ph) for i, ph, seg in segments for _ in range(len(seg))]
        # nothing left to do and the gripper open: done; a first job out of reach: hold (not done)
        self._done = not self._jobs and self._plan is None
        self.plan_time_s += time.perf_counter() - t0

    def _jobs_plan(self, q: np.ndarray, objs) -> list[tuple[int, str, np.ndarray]]:
        """(job index, phase, samples) of every job left, each planned from where the one before ends
        (the blocks moved so far assumed at their places); stops at the first job out of reach."""
        out = []
        state = q.copy()
        virtual = {n: SimObject(o.name, o.kind, o.colour, o.position.copy(), o.quat_xyzw.copy(), o.size.copy())
                   for n, o in objs.items()}
        for index, job in enumerate(self._jobs):
            self._planned_block_pos[index] = virtual[job.block].position.copy()
            held = index == 0 and self._held(virtual[job.block], state)
            wedged = held and state[6] >= HELD_OPENING
            release = robot_model.GRIPPER_MAX_OPENING if wedged else RELEASE_OPENING
            if held and state[6] + 0.004 > SQUEEZE_CONTACT:
                # The squeeze stops where it is (a block turned in the grasp, or wedged): else the plan is never
                # found reached. Seen: a block held on its diagonal (58 mm) read 0.1 off the plan on every call,
                # and the expert lifted, lowered and replanned it over the box until the timeout.
                self._contact[index] = float(state[6]) + 0.004
            try:
                segments, block_goal = self._job_plan(state, job, virtual, held, release)
            except _Unreachable as e:
                if index == 0:                  # nothing to do from here: the arm holds (warned once per reason)
                    reason = f"job {job.block} -> {job.place} out of reach: {e}"
                    if reason != self._hold_reason:
                        log.warning("scripted expert (stand-in) holds: %s (replanned: %s; %s %.3f m from the TCP,"
                                    " opening %.3f m: %s)", reason, self.last_replan_reason, job.block,
                                    self._from_tcp(virtual[job.block], state), state[6],
                                    "held" if held else "not held")
                    self._hold_reason = reason
                break
            if index == 0:
                self._hold_reason = ""
            out.extend((index, phase, seg) for phase, seg in segments)
            state = segments[-1][1][-1].copy()
            virtual[job.block].position = self._planned_block_goal[index] = block_goal
        return out

    def _release_plan(self, q: np.ndarray) -> list[tuple[int, str, np.ndarray]]:
        """All jobs done but the gripper still closed (e.g. replanned while placing): open, move up."""
        if q[6] >= RELEASE_OPENING - 0.005:
            return []
        tcp, quat = self.kin.fk(q[:6])
        opened = self._hold(q, RELEASE_OPENING, 0.1)
        segments = [(-1, "release", opened)]
        try:
            segments.append((-1, "release", self._vertical(opened[-1], tcp[2] + 0.06, _yaw(quat))))
        except _Unreachable:
            pass
        return segments

    # ----------------------------------------------------------------- references
    def _n(self, seconds: float) -> int:
        return max(2, int(np.ceil(seconds * self.rate)))

    def _joint_move(self, q0: np.ndarray, q_goal6: np.ndarray, g_goal: float, tcp_dist: float, peak: float):
        """Minimum-jerk joint-space move of the arm (and a gripper ramp at its speed alongside)."""
        dq = np.abs(q_goal6 - q0[:6])
        seconds = max(1.875 * tcp_dist / peak, float(np.max(1.875 * dq / self.joint_speed)),
                      abs(g_goal - q0[6]) / self.gripper_speed, 0.2)
        n = self._n(seconds)
        s = _min_jerk(n)[:, None]
        arm = q0[:6] + s * (q_goal6 - q0[:6])
        steps = np.arange(1, n + 1) * self.gripper_speed / self.rate
        grip = q0[6] + np.sign(g_goal - q0[6]) * np.minimum(steps, abs(g_goal - q0[6]))
        return np.column_stack([arm, grip])

    def _vertical(self, q0: np.ndarray, z_goal: float, yaw: float):
        """Minimum-jerk vertical TCP line from the pose of ``q0`` to height ``z_goal``: IK every
        centimetre or so, joint positions interpolated between."""
        start, _ = self.kin.fk(q0[:6])
        dist = abs(z_goal - start[2])
        n_ik = max(1, int(np.ceil(dist / 0.012)))
        knots = [q0[:6]]
        for u in np.arange(1, n_ik + 1) / n_ik:
            target = np.array([start[0], start[1], start[2] + u * (z_goal - start[2])])
            found = self.kin.ik_top_down(target, yaw, seeds=[knots[-1]], symmetry=1, n_seeds=4)
            if found is None:
                raise _Unreachable(f"vertical line to {target}")
            knots.append(found[0])
        knots = np.array(knots)
        n = self._n(max(1.875 * dist / self.vertical_speed, 0.2))
        u = _min_jerk(n) * n_ik
        out = np.repeat(q0[None, :], n, axis=0)
        for j in range(6):
            out[:, j] = np.interp(u, np.arange(n_ik + 1), knots[:, j])
        return out

    def _hold(self, q0: np.ndarray, g_goal: float, settle: float):
        """Arm still while the gripper ramps to ``g_goal``, then ``settle`` seconds more."""
        n_ramp = int(np.ceil(abs(g_goal - q0[6]) / self.gripper_speed * self.rate))
        n = max(1, n_ramp) + self._n(settle)
        steps = np.arange(1, n + 1) * self.gripper_speed / self.rate
        out = np.repeat(q0[None, :], n, axis=0)
        out[:, 6] = q0[6] + np.sign(g_goal - q0[6]) * np.minimum(steps, abs(g_goal - q0[6]))
        return out

    def _top_down(self, pos, yaw, seed, symmetry):
        found = self.kin.ik_top_down(pos, yaw, seeds=[seed], symmetry=symmetry, speed=self.joint_speed)
        if found is None:
            raise _Unreachable(f"top-down pose at {pos}")
        return found

    def _place_target(self, job: _Job, objs, yaw_now: float):
        """(TCP xy of the block's goal, block-centre z at release, hover z, yaw and symmetry of the grasp);
        ``yaw_now``: the TCP's yaw where the job starts."""
        if job.place == "table":
            spot = self._table_spot(job.block, objs)
            return spot, BLOCK_SIZE / 2 + 0.004, BLOCK_SIZE + self.clearance, _yaw(objs[job.block].quat_xyzw), 4
        if job.place == "stack":          # on the block below it (planned at its place, or where it is), as the base
            below = objs[STACK_ORDER[job.level - 1]].position   # is turned (a planned place keeps the quaternion)
            z_block = below[2] + BLOCK_SIZE + 0.004
            hover = below[2] + BLOCK_SIZE / 2 + self.clearance
            return below[:2].copy(), z_block, hover, _yaw(objs[STACK_ORDER[0]].quat_xyzw), 4
        box = objs["box"]
        box_yaw = _yaw(box.quat_xyzw)
        floor = box.position[2] - box.size[2] / 2 + BOX_WALL
        z_block = floor + 0.008 + BLOCK_SIZE / 2
        hover = box.position[2] + box.size[2] / 2 + self.clearance
        if self.task == "single":
            return box.position[:2].copy(), z_block, hover, box_yaw, 4
        # two slots side by side: offset along one box axis, the fingers closing along the other
        axes = Rotation.from_quat(box.quat_xyzw).as_matrix()[:2, :2]
        others = [o.position[:2] for n, o in objs.items() if o.kind == "block" and n != job.block
                  and self._in_box(o, box)]
        options = []
        for a in (0, 1):
            for sign in (1, -1):
                slot = box.position[:2] + sign * 0.035 * axes[:, a]
                room = min([np.linalg.norm(slot - o) for o in others], default=1.0)
                options.append((room, slot, box_yaw + (np.pi / 2 if a == 0 else 0.0)))
        # the most room; of equal room (an empty box) the slot whose yaw the wrist is nearest: until 2026-12-23
        # the first, which after a carry to the box from a hover at the other yaw (the planner's, lined up with
        # the box's faces) turned the wrist 90 deg there, about 3 s (8 of 20 `multi` episodes in SkipVLA mode)
        def turn(yaw: float) -> float:
            return abs((yaw - yaw_now + np.pi / 2) % np.pi - np.pi / 2)

        best = min(options, key=lambda o: (-round(o[0], 6), turn(o[2])))
        return best[1], z_block, hover, best[2], 2

    def _job_plan(self, q: np.ndarray, job: _Job, objs, held: bool, release: float = RELEASE_OPENING):
        """Segments [(phase, samples [n, 7])] of one job from state ``q``, and where the block ends; the
        gripper opens to ``release`` [m] at the place."""
        segs = []
        block = objs[job.block]
        top = block.position[2] + BLOCK_SIZE / 2
        tcp, tcp_quat = self.kin.fk(q[:6])
        place_xy, z_block, place_hover, place_yaw, place_sym = self._place_target(job, objs, _yaw(tcp_quat))
        carry = place_hover if held else max(place_hover, top + self.clearance)
        if not held:
            hover_z = top + self.clearance
            if tcp[2] < hover_z - 0.01:           # low (e.g. after a failed grasp): open and go up first
                if q[6] < self.pregrasp_opening - 1e-3:
                    segs.append(("to_block", self._hold(q, self.pregrasp_opening, 0.1)))
                segs.append(("to_block", self._vertical(segs[-1][1][-1] if segs else q, hover_z, _yaw(tcp_quat))))
            q_now = segs[-1][1][-1] if segs else q
            hover_pos = np.array([*block.position[:2], hover_z])
            q_hover, yaw = self._top_down(hover_pos, _yaw(block.quat_xyzw), q_now[:6], 4)
            tcp_now, _ = self.kin.fk(q_now[:6])
            segs.append(("to_block", self._joint_move(q_now, q_hover, self.pregrasp_opening,
                                                      float(np.linalg.norm(hover_pos - tcp_now)), self.transit_speed)))
            segs.append(("descend", self._vertical(segs[-1][1][-1], block.position[2] + 0.004, yaw)))
            segs.append(("close", self._hold(segs[-1][1][-1], 0.0, 0.2)))
            grasp_offset = np.array([0.0, 0.0, -0.004])     # block centre relative to the TCP
            segs.append(("lift", self._vertical(segs[-1][1][-1], carry, yaw)))
        else:
            grasp_offset = block.position - tcp
            grasp_offset[2] = min(grasp_offset[2], 0.0)
            # Keep squeezing (the close phase's reference): one at the measured opening, where the
            # fingers meet the block, holds it with no force and it slips out.
            q = np.append(q[:6], 0.0)
            if tcp[2] < carry - 0.01:
                segs.append(("lift", self._vertical(q, carry, _yaw(tcp_quat))))
        q_now = segs[-1][1][-1] if segs else q
        tcp_now, _ = self.kin.fk(q_now[:6])
        place_tcp_xy = place_xy - grasp_offset[:2]
        place_pos = np.array([*place_tcp_xy, place_hover])
        q_place, yaw = self._top_down(place_pos, place_yaw, q_now[:6], place_sym)
        segs.append(("to_place", self._joint_move(q_now, q_place, q_now[6],
                                                  float(np.linalg.norm(place_pos - tcp_now)), self.transit_speed)))
        segs.append(("lower", self._vertical(segs[-1][1][-1], z_block - grasp_offset[2], yaw)))
        segs.append(("open", self._hold(segs[-1][1][-1], release, 0.1)))
        segs.append(("retreat", self._vertical(segs[-1][1][-1], place_hover, yaw)))
        goal = np.array([*place_xy, z_block - 0.004])
        return segs, goal


class _Unreachable(RuntimeError):
    pass


def run_episode(sim, expert: ScriptedExpert, timeout_s: float = 60.0, chunk_size: int = 50,
                n_action_steps: int = 25, on_action=None, stop_at_success: bool = True) -> dict:
    """Drive ``sim`` (a :class:`~skipvla_ros.standins.yam_sim.YamSim`) with ``expert`` in-process: each
    chunk's first ``n_action_steps`` actions are executed, each for 1 / control rate of physics, the
    targets interpolated linearly between actions (as a JointTrajectoryController does). Stops at the
    first physics state where the task succeeds, or at ``timeout_s`` of sim time; with
    ``stop_at_success`` False, once the expert is done instead (a demonstration: the last release and
    the retreat included), judged then. ``on_action(action)``, if given, is called with each action [7]
    just before it is executed (the sim in the state it starts from: a recorder reads its observation
    there).

    Returns ``success``, ``sim_time_s`` (sim time to success or the timeout), ``chunks``, ``replans``,
    ``expert_done``, ``wall_s`` and ``expert_s`` (wall time spent in the expert)."""
    steps_per_action = max(1, int(round(1.0 / (expert.rate * sim.time_step))))
    t_start, wall0 = sim.time, time.perf_counter()
    chunks, expert_s, success = 0, 0.0, False
    while sim.time - t_start < timeout_s and not (success and stop_at_success):
        t0 = time.perf_counter()
        q = sim.joint_positions()
        actions = expert.chunk(q, sim.objects(), chunk_size)[:n_action_steps]
        expert_s += time.perf_counter() - t0
        chunks += 1
        previous = q
        for action in actions:
            if on_action is not None:
                on_action(action)
            for s in range(1, steps_per_action + 1):
                target = previous + (action - previous) * s / steps_per_action
                sim.set_arm_target(target[:6])
                sim.set_gripper_target(float(target[6]))
                sim.step()
            previous = action
            if stop_at_success and sim.task_success():
                success = True
                break
        if expert.done and not success:
            sim.step(int(0.5 / sim.time_step))     # let things settle, then judge
            success = sim.task_success()
            break
    return {"success": bool(success), "sim_time_s": sim.time - t_start, "chunks": chunks,
            "replans": expert.replans, "expert_done": expert.done, "wall_s": time.perf_counter() - wall0,
            "expert_s": expert_s}
