"""Unit: one episode's book-keeping (skipvla_ros.core.episode): time per mode, hand-overs, the planner's share
and the metrics, frozen once the episode ends."""

from __future__ import annotations

import pytest

from skipvla_ros.core.episode import DONE, FAULT, IDLE, PLANNER, RUNNING, VLA, Episode


def test_time_is_charged_to_the_mode_it_was_spent_in():
    ep = Episode(1, "put the red block in the box", start=10.0)
    ep.switch(PLANNER, "episode start", 10.0)
    ep.switch(VLA, "at the hover", 13.0)
    ep.switch(FAULT, "/joint_states stale", 14.0)
    ep.switch(VLA, "fault cleared", 14.5)
    ep.switch(PLANNER, "gripper closed", 16.0)
    values = ep.metrics(18.0)
    assert values["time_planner_s"] == pytest.approx(5.0)
    assert values["time_vla_s"] == pytest.approx(2.5)
    assert values["time_fault_s"] == pytest.approx(0.5)
    assert values["wall_time_s"] == pytest.approx(8.0)
    assert values["planner_share"] == pytest.approx(5.0 / 8.0)
    assert values["mode"] == PLANNER and values["result"] == RUNNING
    # Hand-overs are planner <-> VLA only; a fault in between is none, its end not either.
    assert values["switches"] == 2
    assert values["last_switch"] == "vla -> planner: gripper closed"


def test_the_switch_from_before_the_episode_counts_no_time_and_no_hand_over():
    ep = Episode(2, "task", start=5.0, mode=DONE)
    ep.switch(VLA, "vla_only", 5.0)
    assert ep.metrics(6.0)["switches"] == 0
    assert ep.last_switch == "done -> vla: vla_only"
    ep.switch(VLA, "again", 6.0)                # no change of mode: nothing happens
    assert ep.last_switch == "done -> vla: vla_only" and ep.time_in[VLA] == pytest.approx(1.0)


def test_an_ended_episode_is_frozen():
    ep = Episode(3, "task", start=0.0, mode=IDLE)
    ep.switch(PLANNER, "start", 0.0)
    ep.switch(VLA, "hover", 2.0)
    ep.chunk_queries, ep.feature_queries = 4, 1
    ep.chunk_latency_s, ep.chunks_received = 1.5, 3
    ep.finish("success", "/sim/task_success", 5.0)
    ep.switch(DONE, "success", 5.0)
    later = ep.metrics(100.0)
    assert later["wall_time_s"] == pytest.approx(5.0)
    assert later["time_vla_s"] == pytest.approx(3.0) and later["time_planner_s"] == pytest.approx(2.0)
    assert later["planner_share"] == pytest.approx(0.4)
    assert later["result"] == "success" and later["mode"] == DONE
    assert later["vla_queries"] == 5 and later["vla_chunk_latency_mean_s"] == pytest.approx(0.5)
    assert ep.metrics(200.0) == later
