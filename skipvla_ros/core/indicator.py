"""The policy indicator I_s of SkipVLA (Eq. 10) and its ablation, without ROS.

``I = 1``: the fast module (planner) drives a reach-and-place transit; ``I = 0``: the VLA drives the
contact-rich skill. Starting from ``I_0 = 1``:

    I_s = 1        if g_s != g_{s-1}                              (the gripper toggled: the skill is done)
    I_s = 0        if I_{s-1} = 1 and d(p_s^ee, p_s^tgt) < eps_d  (the end-effector reached the target)
    I_s = I_{s-1}  otherwise

The rules apply in this order: a toggle on the step the end-effector arrives keeps I = 1 (that step's
arrival is taken at the next step).

g_s is the binary gripper state read from the opening with hysteresis (closed below
``close_below``, open above ``open_above``, unchanged between), so that noise around one threshold
does not toggle it; and closed while the gripper squeezes (the caller's reading: fingers stopped short of
their set-point, on an object wider than ``close_below`` or one turned onto an edge in the grasp), open
above ``open_above`` only once it no longer does. Kinds (the arbiter's ``mode`` parameter):

- ``skipvla``: Eq. 10 as above.
- ``vla_only``: the baseline, I = 0 throughout.
- ``height``: the paper's ablation. The arrival rule is the same; a skill ends on a change of object height
  beyond ``height_threshold`` instead of at a gripper toggle. When the skill begins, the object nearest the
  end-effector is held if the end-effector is within the threshold above it (a place); else none is (a
  grasp). A grasp ends once any object has been lifted by more than the threshold (not only the one
  under the hover: the VLA may pick another). A place ends once the end-effector has risen more than the
  threshold above the held object since the skill began: the object was put down and left. A rule on the
  held object's own height would end a place while the object is still being lowered in the grasp.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

KINDS = ("skipvla", "vla_only", "height")
# How the gripper's state is read, by default, in one place for the arbiter (its gripper_* parameters), the
# labeller (skipvla label) and the planner's held test: closed below CLOSE_BELOW (a 4 cm block stops the fingers
# at 40 mm), open above OPEN_ABOVE (the stand-in expert releases to 65 mm), and squeezing while the fingers rest
# SQUEEZE_M short of the opening commanded (an object wider than CLOSE_BELOW) [m].
CLOSE_BELOW = 0.05
OPEN_ABOVE = 0.06
SQUEEZE_M = 0.005


class Source(Enum):
    PLANNER = 1   # I = 1
    VLA = 0       # I = 0


@dataclass
class Switch:
    source: Source
    reason: str
    grasped: bool = False  # the skill that ended was a grasp: the gripper now holds an object


@dataclass
class _HeightSkill:
    z0: dict[str, float]   # every object's height when the skill began [m]
    held: str | None       # a place: the object held then; None: a grasp
    gap0: float            # a place: the end-effector's height above the held object then [m]


GRIPPER_STILL_M = 0.001  # the fingers rest while the opening stays within this of one value [m]
# The gripper squeezes (reads closed) once its fingers rested this long with the set-point the squeeze margin
# below them all the while [s]: longer than a gripper's response to a new set-point.
GRIPPER_SQUEEZE_S = 0.2
TIME_EPS = 1e-9   # [s] durations compared with this slack: readings at k / fps come out a hair short of one


@dataclass
class FingerRest:
    """Whether the fingers rest, from the openings read: the readings stayed within GRIPPER_STILL_M of
    ``opening`` since ``since`` [s]. The squeeze rule reads it; so does the arbiter's hand-over after a place
    and bench planner's release requests."""
    opening: float = 0.0
    since: float = 0.0

    def update(self, opening: float, now: float) -> None:
        if abs(opening - self.opening) > GRIPPER_STILL_M:
            self.opening, self.since = opening, now

    def at_rest(self, now: float, still_s: float) -> bool:
        return now - self.since >= still_s - TIME_EPS


@dataclass
class Squeeze:
    """Whether the gripper squeezes an object (``GripperState`` then reads it closed, whatever its opening):
    from when the set-point commanded has stayed ``margin`` [m] below the fingers at every reading for
    GRIPPER_SQUEEZE_S, the fingers at rest (not the first steps of a close, which they have not followed
    yet), until the set-point is no longer below them (a release commanded; a new chunk's first step toward
    closed, half a step below, is not one). The fingers moving meanwhile (a block turning in the grasp)
    change nothing. ``margin`` <= 0: never. The arbiter reads it from /joint_states and its own commands,
    the labeller from a demonstration's state and action."""
    margin: float
    squeezing: bool = False
    since: float | None = None

    def update(self, opening: float, setpoint: float | None, now: float, fingers: FingerRest) -> bool:
        """The reading at ``now`` [s] from the opening [m] and the set-point commanded (None: none yet)."""
        if self.margin <= 0 or setpoint is None:
            return False
        below = opening - setpoint
        if self.squeezing:
            self.squeezing = below > GRIPPER_STILL_M
            self.since = now if self.squeezing else None
        elif below <= self.margin:
            self.since = None
        elif self.since is None:
            self.since = now
        elif now - self.since >= GRIPPER_SQUEEZE_S - TIME_EPS and fingers.at_rest(now, GRIPPER_SQUEEZE_S):
            self.squeezing = True
        return self.squeezing


class GripperState:
    """Binary gripper state g_s from the opening [m], with hysteresis."""

    def __init__(self, close_below: float, open_above: float):
        if not close_below < open_above:
            raise ValueError("gripper hysteresis: close_below must be < open_above")
        self.close_below, self.open_above = close_below, open_above
        self.closed: bool | None = None

    def update(self, opening: float, squeezing: bool = False) -> bool:
        """The state after this reading; the first reading sets it (closed unless above the midpoint and
        not squeezing)."""
        if self.closed is None:
            self.closed = squeezing or opening < (self.close_below + self.open_above) / 2
        elif self.closed and opening > self.open_above and not squeezing:
            self.closed = False
        elif not self.closed and (opening < self.close_below or squeezing):
            self.closed = True
        return self.closed


class Indicator:
    def __init__(self, kind: str = "skipvla", eps_d: float = 0.02, close_below: float = CLOSE_BELOW,
                 open_above: float = OPEN_ABOVE, height_threshold: float = 0.03):
        if kind not in KINDS:
            raise ValueError(f"indicator kind {kind!r}: one of {KINDS}")
        self.kind, self.eps_d, self.height_threshold = kind, eps_d, height_threshold
        self.gripper = GripperState(close_below, open_above)
        self.source = Source.VLA if kind == "vla_only" else Source.PLANNER
        self._skill: _HeightSkill | None = None

    def force(self, source: Source) -> None:
        """Set I from outside (a planner failure hands the transit to the VLA: the fallback)."""
        self.source = source
        self._skill = None

    def resync(self) -> None:
        """Forget the last gripper reading (after a fault: a gripper that moved meanwhile is no toggle)."""
        self.gripper.closed = None

    def update(self, ee_position, target_position, gripper_opening: float,
               objects: Mapping[str, Sequence[float]] | None = None, squeezing: bool = False) -> Switch | None:
        """One step s of Eq. 10. ``target_position`` is p^tgt (None while no target is set);
        ``objects``: positions of the objects by name (``height`` kind only); ``squeezing``: the gripper
        squeezes (:class:`GripperState`). Returns the switch taken at this step, with its reason, or None."""
        was_closed = self.gripper.closed
        closed = self.gripper.update(gripper_opening, squeezing)
        toggled = was_closed is not None and closed != was_closed
        if self.kind == "vla_only":
            return None
        if self.source == Source.VLA:
            if self.kind == "skipvla" and toggled:
                held = ", squeezing" if closed and squeezing and gripper_opening >= self.gripper.close_below else ""
                return self._switch(Source.PLANNER, f"gripper {'closed' if closed else 'opened'}"
                                                    f" (opening {gripper_opening * 1000:.0f} mm{held})", grasped=closed)
            if self.kind == "height" and objects:
                return self._height_rule(np.asarray(ee_position, float), objects)
            return None
        if target_position is None or (self.kind == "skipvla" and toggled):   # Eq. 10: a toggle keeps I = 1
            return None
        distance = float(np.linalg.norm(np.asarray(ee_position, float) - np.asarray(target_position, float)))
        if distance < self.eps_d:
            return self._switch(Source.VLA, f"end-effector {distance * 1000:.1f} mm from the target"
                                            f" (eps_d {self.eps_d * 1000:.0f} mm)")
        return None

    def _height_rule(self, ee: np.ndarray, objects: Mapping[str, Sequence[float]]) -> Switch | None:
        if self._skill is None:
            nearest = min(objects, key=lambda n: float(np.linalg.norm(np.asarray(objects[n], float) - ee)))
            gap = float(ee[2]) - float(objects[nearest][2])
            held = gap <= self.height_threshold
            self._skill = _HeightSkill({n: float(p[2]) for n, p in objects.items()}, nearest if held else None, gap)
        skill = self._skill
        if skill.held is None:
            lifted = {n: float(objects[n][2]) - z0 for n, z0 in skill.z0.items() if n in objects}
            name = max(lifted, key=lifted.get, default=None)
            if name is not None and lifted[name] > self.height_threshold:
                return self._switch(Source.PLANNER, f"{name} lifted by {lifted[name] * 1000:.0f} mm", grasped=True)
        elif skill.held in objects:            # not seen this step (e.g. a detector track lost): no decision
            rise = float(ee[2]) - float(objects[skill.held][2]) - skill.gap0
            if rise > self.height_threshold:
                return self._switch(Source.PLANNER, f"{skill.held} put down and left: the end-effector"
                                                    f" {rise * 1000:.0f} mm further above it than at the skill's start")
        return None

    def _switch(self, source: Source, reason: str, grasped: bool = False) -> Switch:
        self.source = source
        self._skill = None
        return Switch(source, reason, grasped)
