"""The policy indicator I_s of SkipVLA (Eq. 10) and its ablation, without ROS.

``I = 1``: the fast module (planner) drives a reach-and-place transit; ``I = 0``: the VLA drives the
contact-rich skill. Starting from ``I_0 = 1``:

    I_s = 1        if g_s != g_{s-1}                              (the gripper toggled: the skill is done)
    I_s = 0        if I_{s-1} = 1 and d(p_s^ee, p_s^tgt) < eps_d  (the end-effector reached the target)
    I_s = I_{s-1}  otherwise

g_s is the binary gripper state read from the opening with hysteresis (closed below
``close_below``, open above ``open_above``, unchanged between), so that noise around one threshold
does not toggle it. Kinds (the arbiter's ``mode`` parameter):

- ``skipvla``: Eq. 10 as above.
- ``vla_only``: the baseline, I = 0 throughout.
- ``height``: the paper's ablation. The arrival rule is the same; the skill ends when the height of the
  object under manipulation changed by more than ``height_threshold`` since the skill began (a block
  lifted off the table, or lowered into the box), instead of at a gripper toggle.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

KINDS = ("skipvla", "vla_only", "height")


class Source(Enum):
    PLANNER = 1   # I = 1
    VLA = 0       # I = 0


@dataclass
class Switch:
    source: Source
    reason: str


class GripperState:
    """Binary gripper state g_s from the opening [m], with hysteresis."""

    def __init__(self, close_below: float, open_above: float):
        if not close_below < open_above:
            raise ValueError("gripper hysteresis: close_below must be < open_above")
        self.close_below, self.open_above = close_below, open_above
        self.closed: bool | None = None

    def update(self, opening: float) -> bool:
        """The state after this reading; the first reading sets it (closed unless above the midpoint)."""
        if self.closed is None:
            self.closed = opening < (self.close_below + self.open_above) / 2
        elif self.closed and opening > self.open_above:
            self.closed = False
        elif not self.closed and opening < self.close_below:
            self.closed = True
        return self.closed


class Indicator:
    def __init__(self, kind: str = "skipvla", eps_d: float = 0.02, close_below: float = 0.05,
                 open_above: float = 0.07, height_threshold: float = 0.03):
        if kind not in KINDS:
            raise ValueError(f"indicator kind {kind!r}: one of {KINDS}")
        self.kind, self.eps_d, self.height_threshold = kind, eps_d, height_threshold
        self.gripper = GripperState(close_below, open_above)
        self.source = Source.VLA if kind == "vla_only" else Source.PLANNER
        self._height_at_skill_start: float | None = None

    def force(self, source: Source) -> None:
        """Set I from outside (a planner failure hands the transit to the VLA: the fallback)."""
        self.source = source
        self._height_at_skill_start = None

    def resync(self) -> None:
        """Forget the last gripper reading (after a fault: a gripper that moved meanwhile is no toggle)."""
        self.gripper.closed = None

    def update(self, ee_position, target_position, gripper_opening: float,
               object_height: float | None = None) -> Switch | None:
        """One step s of Eq. 10. ``target_position`` is p^tgt (None while no target is set);
        ``object_height``: z of the object under manipulation (``height`` kind only). Returns the switch
        taken at this step, with its reason, or None."""
        was_closed = self.gripper.closed
        closed = self.gripper.update(gripper_opening)
        toggled = was_closed is not None and closed != was_closed
        if self.kind == "vla_only":
            return None
        if self.source == Source.VLA:
            if self.kind == "skipvla" and toggled:
                return self._switch(Source.PLANNER, f"gripper {'closed' if closed else 'opened'}"
                                                    f" (opening {gripper_opening * 1000:.0f} mm)")
            if self.kind == "height" and object_height is not None:
                if self._height_at_skill_start is None:
                    self._height_at_skill_start = object_height
                change = object_height - self._height_at_skill_start
                if abs(change) > self.height_threshold:
                    return self._switch(Source.PLANNER, f"object height changed by {change * 1000:+.0f} mm")
            return None
        if target_position is None:
            return None
        distance = float(np.linalg.norm(np.asarray(ee_position, float) - np.asarray(target_position, float)))
        if distance < self.eps_d:
            return self._switch(Source.VLA, f"end-effector {distance * 1000:.1f} mm from the target"
                                            f" (eps_d {self.eps_d * 1000:.0f} mm)")
        return None

    def _switch(self, source: Source, reason: str) -> Switch:
        self.source = source
        self._height_at_skill_start = None
        return Switch(source, reason)
