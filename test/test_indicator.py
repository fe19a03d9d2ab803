"""The indicator of Eq. 10 and its ablation (core/indicator.py)."""

import pytest

from skipvla_ros.core.indicator import GripperState, Indicator, Source

OPEN, HELD, CLOSED = 0.094, 0.040, 0.0


def test_gripper_state_has_hysteresis():
    g = GripperState(close_below=0.05, open_above=0.07)
    assert g.update(OPEN) is False
    assert g.update(0.055) is False      # between the thresholds: unchanged
    assert g.update(HELD) is True        # closed on a 4 cm block
    assert g.update(0.065) is True       # noise while holding does not toggle
    assert g.update(OPEN) is False


def test_gripper_state_reads_a_squeeze_above_close_below_as_closed():
    g = GripperState(close_below=0.05, open_above=0.06)
    assert g.update(OPEN) is False
    assert g.update(0.068) is False                       # a wide object: above both thresholds
    assert g.update(0.068, squeezing=True) is True        # the fingers squeeze it
    assert g.update(0.075, squeezing=True) is True        # above open_above, still squeezing
    assert g.update(0.075) is False                       # let go
    assert GripperState(0.05, 0.06).update(0.07, squeezing=True) is True   # the first reading too


def test_eq10_planner_until_arrival_then_vla_until_a_toggle():
    i = Indicator("skipvla", eps_d=0.02)
    assert i.source == Source.PLANNER                                     # I_0 = 1
    assert i.update([0, 0, 0.3], [0.3, 0, 0.15], OPEN) is None            # far away, gripper steady
    assert i.update([0.3, 0, 0.17], None, OPEN) is None                   # no target yet: stays
    s = i.update([0.29, 0.0, 0.152], [0.3, 0, 0.15], OPEN)                # within eps_d
    assert s.source == Source.VLA and "mm from the target" in s.reason
    assert i.update([0.3, 0, 0.05], [0.3, 0, 0.15], OPEN) is None         # VLA mode ignores the target
    s = i.update([0.3, 0, 0.05], None, HELD)                              # grasp: g_s != g_{s-1}
    assert s.source == Source.PLANNER and "closed" in s.reason and s.grasped
    assert i.update([0.3, 0, 0.05], None, HELD) is None


def test_a_toggle_in_planner_mode_does_not_switch():
    i = Indicator("skipvla")
    i.update([0, 0, 0.3], [1, 1, 1], OPEN)
    assert i.update([0, 0, 0.3], [1, 1, 1], CLOSED) is None
    assert i.source == Source.PLANNER


def test_eq10_a_toggle_on_the_arrival_step_keeps_the_planner_until_the_next_step():
    i = Indicator("skipvla", eps_d=0.02)
    i.update([0, 0, 0.3], [0.3, 0, 0.15], OPEN)
    assert i.update([0.3, 0, 0.15], [0.3, 0, 0.15], CLOSED) is None       # the first rule wins: I_s = 1
    assert i.source == Source.PLANNER
    assert i.update([0.3, 0, 0.15], [0.3, 0, 0.15], CLOSED).source == Source.VLA


def test_vla_only_never_switches():
    i = Indicator("vla_only")
    assert i.source == Source.VLA
    for opening in (OPEN, CLOSED, OPEN):
        assert i.update([0.3, 0, 0.15], [0.3, 0, 0.15], opening) is None


def height_indicator_in_vla_mode() -> Indicator:
    i = Indicator("height", eps_d=0.02, height_threshold=0.03)
    assert i.update([0.3, 0, 0.15], [0.3, 0, 0.15], OPEN).source == Source.VLA
    return i


def test_height_ablation_ends_a_grasp_once_the_object_is_lifted():
    i = height_indicator_in_vla_mode()
    other = (0.3, 0.2, 0.02)
    # hovering 10 cm above the red block: a grasp; the blue one is farther
    assert i.update([0.3, 0, 0.12], None, OPEN, {"red": (0.3, 0, 0.02), "blue": other}) is None
    assert i.update([0.3, 0, 0.02], None, HELD, {"red": (0.3, 0, 0.02), "blue": other}) is None  # no toggle rule
    assert i.update([0.3, 0, 0.04], None, HELD, {"red": (0.3, 0, 0.04), "blue": other}) is None
    s = i.update([0.3, 0, 0.06], None, HELD, {"red": (0.3, 0, 0.06), "blue": other})
    assert s.source == Source.PLANNER and s.reason == "red lifted by 40 mm" and s.grasped


def test_height_ablation_ends_a_grasp_of_another_object_than_the_one_under_the_hover():
    i = height_indicator_in_vla_mode()
    assert i.update([0.3, 0, 0.12], None, OPEN, {"red": (0.3, 0, 0.02), "blue": (0.3, 0.1, 0.02)}) is None
    s = i.update([0.3, 0.1, 0.06], None, HELD, {"red": (0.3, 0, 0.02), "blue": (0.3, 0.1, 0.06)})
    assert s.source == Source.PLANNER and s.reason == "blue lifted by 40 mm"


def test_height_ablation_ends_a_place_once_the_object_is_left_not_while_it_is_lowered():
    i = height_indicator_in_vla_mode()
    box_floor = 0.03
    assert i.update([0.3, 0, 0.20], None, HELD, {"red": (0.3, 0, 0.196)}) is None   # held at the hover: a place
    for z in (0.15, 0.10, box_floor):                                               # lowered in the grasp
        assert i.update([0.3, 0, z + 0.004], None, HELD, {"red": (0.3, 0, z)}) is None
    assert i.update([0.3, 0, box_floor + 0.02], None, OPEN, {"red": (0.3, 0, box_floor)}) is None  # released
    assert i.update([0.3, 0, box_floor], None, OPEN, {}) is None                     # not seen: no decision
    s = i.update([0.3, 0, box_floor + 0.04], None, OPEN, {"red": (0.3, 0, box_floor)})
    assert s.source == Source.PLANNER and s.reason.startswith("red put down and left: the end-effector 36 mm")
    assert not s.grasped                    # the fingers let go: the arbiter must not close them


def test_force_is_the_fallback():
    i = Indicator("skipvla")
    i.force(Source.VLA)
    assert i.source == Source.VLA
    assert i.update([0, 0, 0], None, OPEN) is None
    assert i.update([0, 0, 0], None, CLOSED).source == Source.PLANNER


def test_bad_configuration():
    with pytest.raises(ValueError, match="kind"):
        Indicator("learned")
    with pytest.raises(ValueError, match="hysteresis"):
        GripperState(0.07, 0.05)
