"""The scripted sim expert (stand-in) completes the tasks in-process, chunk by chunk, and recovers."""

import numpy as np
import pytest

from skipvla_ros.core import robot_model
from skipvla_ros.standins.expert import ScriptedExpert, run_episode
from skipvla_ros.standins.yam_sim import YamSim


@pytest.fixture
def make():
    made = []

    def _make(task, seed, **kwargs):
        sim, expert = YamSim(task=task, seed=seed), ScriptedExpert(task, **kwargs)
        made.append((sim, expert))
        return sim, expert

    yield _make
    for sim, expert in made:
        sim.close()
        expert.close()


@pytest.mark.parametrize("task,seed", [("single", 0), ("single", 1), ("multi", 2), ("stack", 4)])
def test_expert_completes_task(make, task, seed):
    sim, expert = make(task, seed)
    result = run_episode(sim, expert, timeout_s=40.0)
    assert result["success"], result
    per_place = result["sim_time_s"] / {"single": 1, "multi": 2, "stack": 2}[task]
    assert 4.0 < per_place < 12.0      # teleoperation-like: about 8 s per pick-and-place


def test_chunks_respect_limits_and_rate(make):
    sim, expert = make("single", 4)
    limits = robot_model.joint_limits()
    q = sim.joint_positions()
    for _ in range(6):
        actions = expert.chunk(q, sim.objects(), 50)
        assert actions.shape == (50, 7) and np.all(np.isfinite(actions))
        assert np.all(actions >= limits.lower - 1e-9) and np.all(actions <= limits.upper + 1e-9)
        steps = np.abs(np.diff(np.vstack([q, actions]), axis=0)) * 30.0
        assert np.all(steps <= limits.velocity * 1.02)
        for a in actions[:25]:          # execute half of it, like the topic driver
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
        q = sim.joint_positions()


def test_short_executions_and_whole_chunks(make):
    """Any part of each chunk may be executed: a few actions, or all of them."""
    for n, seed in ((6, 5), (50, 6)):
        sim, expert = make("single", seed)
        assert run_episode(sim, expert, timeout_s=30.0, n_action_steps=n)["success"]


def test_replans_when_block_slips_and_when_moved_elsewhere(make):
    sim, expert = make("single", 7)
    dropped = moved = False
    for _ in range(200):
        objs = {o.name: o for o in sim.objects()}
        tcp, _ = sim.tcp_pose()
        if not dropped and objs["red_block"].position[2] > 0.08:     # lifted: make it slip out
            sim.set_object_pose("red_block", objs["red_block"].position * [1.0, 1.0, 0.0] + [0.03, 0.0, 0.02])
            dropped = True
        elif dropped and not moved and expert._tags and expert._tags[expert._i][1] == "descend":
            # another controller takes the arm back home mid-approach (as the planner would)
            for _ in range(120):
                sim.set_arm_target(np.array([0.0, 1.0, 1.0, -np.pi / 2, 0.0, -np.pi / 2]))
                sim.step()
            moved = True
            continue
        actions = expert.chunk(sim.joint_positions(), sim.objects(), 50)[:10]
        for a in actions:
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
        if sim.task_success():
            break
    assert dropped and moved and sim.task_success()
    assert expert.replans >= 3


def test_done_after_success(make):
    sim, expert = make("single", 8)
    assert not expert.done
    result = run_episode(sim, expert, timeout_s=30.0)
    assert result["success"]
    for _ in range(3):
        actions = expert.chunk(sim.joint_positions(), sim.objects(), 30)
        for a in actions:
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
    assert expert.done and sim.task_success()
    held = expert.chunk(sim.joint_positions(), sim.objects(), 5)
    assert np.allclose(held, held[0])


def test_a_carried_block_stays_in_the_grasp_when_taking_over_from_another_controller(make):
    """The graph's hand-over: the planner carries the grasped block to a hover pose, then the expert plans
    anew from there. Its references must keep squeezing the block (a reference at the measured opening
    lets it slip out)."""
    sim, expert = make("single", 9)
    for _ in range(100):                                           # the expert's own grasp and lift
        if sim.objects()[0].position[2] > 0.06:
            break
        for a in expert.chunk(sim.joint_positions(), sim.objects(), 50)[:10]:
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
    block = next(o for o in sim.objects() if o.name == "red_block")
    assert block.position[2] > 0.06, "lifted"
    q0 = sim.joint_positions()[:6]
    for s in np.linspace(0.0, 1.0, 240):                          # another controller turns the base
        sim.set_arm_target(q0 + s * np.array([0.3, 0, 0, 0, 0, 0]))
        sim.step()
    taken_over = ScriptedExpert("single")
    for _ in range(60):
        for a in taken_over.chunk(sim.joint_positions(), sim.objects(), 50)[:10]:
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
        block = next(o for o in sim.objects() if o.name == "red_block")
        tcp, _ = sim.tcp_pose()
        if sim.task_success():
            break
        assert np.linalg.norm(block.position - tcp) < 0.03, "the block slipped out of the grasp"
    assert sim.task_success()
    taken_over.close()


def assert_carried_on(expert, objects, opening, offset):
    """Followed with the fingers still stopped on the block at ``opening`` (the red block at ``offset`` from the
    TCP) every 12 samples of the carry (lift, to_place, lower), the plan is found reached: no replan, no stall."""
    import dataclasses

    replans = expert.replans
    carry = [k for k, (job, phase) in enumerate(expert._tags) if job == 0 and phase in ("lift", "to_place", "lower")]
    assert len(carry) > 24
    for k in carry[12::12]:
        q_k = np.r_[expert._plan[k, :6], opening]
        tcp_k, _ = expert.kin.fk(q_k[:6])
        expert.chunk(q_k, [dataclasses.replace(o, position=tcp_k + offset) if o.name == "red_block" else o
                           for o in objects], 10)
        assert expert.replans == replans and expert._i >= k - 1, (expert.last_replan_reason, expert._i)


def test_a_block_turned_in_the_grasp_is_carried_on_and_a_hold_keeps_squeezing_it(make, caplog):
    """Fingers 56.6 mm apart on a 40 mm block turned 45 degrees in the grasp (seen on `stack` after a transit)
    hold it: the expert carries it on instead of going for it again, and while it holds, it squeezes."""
    import dataclasses
    import logging

    from scipy.spatial.transform import Rotation

    sim, expert = make("single", 0)
    q = sim.joint_positions()
    q[6] = 0.04 * np.sqrt(2)
    tcp, _ = sim.tcp_pose()
    turned = Rotation.from_euler("z", 45, degrees=True).as_quat()
    in_hand = [dataclasses.replace(o, position=tcp + [0.0, 0.0, -0.004], quat_xyzw=turned)
               if o.name == "red_block" else o for o in sim.objects()]
    expert.chunk(q, in_hand, 10)
    phases = {phase for _, phase in expert._tags}
    assert "to_place" in phases and not phases & {"to_block", "descend", "close"}, phases
    # 58 mm on its diagonal read 0.1 off the plan at every call (48 mm counted as reached): lifted, lowered and
    # planned again over the box until the timeout (`single`, VLA-only at 1.0 s, seed 2005)
    assert_carried_on(expert, in_hand, q[6], [0.0, 0.0, -0.004])

    held = ScriptedExpert("single")
    far = [dataclasses.replace(o, position=np.array([2.0, 0.0, 0.025])) if o.name == "box" else o for o in in_hand]
    with caplog.at_level(logging.WARNING, logger="skipvla_ros.standins.expert"):
        actions = held.chunk(q, far, 10)
    held.close()
    warnings = [r.getMessage() for r in caplog.records if "holds" in r.getMessage()]
    assert len(warnings) == 1 and ": held)" in warnings[0], warnings
    np.testing.assert_allclose(actions[:, :6], np.repeat(q[None, :6], 10, axis=0))
    assert np.all(np.diff(np.r_[q[6], actions[:, 6]]) < 0) and actions[-1, 6] < q[6] - 0.01  # closing, in limits
    steps = np.abs(np.diff(np.r_[q[6], actions[:, 6]])) * 30.0
    assert np.all(steps <= robot_model.joint_limits().velocity[6] * 1.02)


def test_a_block_wedged_on_its_corners_is_carried_on_and_let_go_fully_open(make):
    """Squeezing fingers stop on a block turned onto a corner at up to its 69 mm body diagonal, wider than the
    65 mm release (seen on `multi`, 10 mm from the TCP at 66 mm: taken for "not held", then a plan to go for it
    from above, out of reach, held until the timeout): it is held, carried on, and let go fully open."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    sim, expert = make("multi", 0)
    q = sim.joint_positions()
    q[6] = 0.066
    tcp, _ = sim.tcp_pose()
    on_corner = Rotation.from_euler("xy", [45, 35], degrees=True).as_quat()
    wedged = [dataclasses.replace(o, position=tcp + [0.0, 0.004, -0.008], quat_xyzw=on_corner)
              if o.name == "red_block" else o for o in sim.objects()]
    actions = expert.chunk(q, wedged, 10)
    phases = [phase for job, phase in expert._tags if job == 0]           # the red block's job
    assert "to_place" in phases and not {"to_block", "descend", "close"} & set(phases), phases
    assert np.all(actions[:, 6] < q[6])                     # squeezing it on the way
    opening = expert._plan[[k for k, tag in enumerate(expert._tags) if tag == (0, "open")], 6]
    assert opening.max() == pytest.approx(robot_model.GRIPPER_MAX_OPENING)
    assert_carried_on(expert, wedged, 0.066, [0.0, 0.004, -0.008])
    block = next(o for o in wedged if o.name == "red_block")
    assert expert._held(dataclasses.replace(block, position=block.position + [0.0, 0.0, -0.019]), q)  # 27 mm off
    assert not expert._held(dataclasses.replace(block, position=block.position + [0.0, 0.0, -0.032]), q)  # 4 cm off
    assert not expert._held(block, np.r_[q[:6], robot_model.GRIPPER_MAX_OPENING])    # fully open


@pytest.mark.parametrize("below_tcp", [0.006, 0.026])
def test_a_block_that_rises_with_the_fingers_after_the_release_is_placed_again(make, below_tcp):
    """The 65 mm release is narrower than a block turned onto a corner (69 mm): one was carried up by the
    retreat (seen on `stack`, and on `multi` 25-27 mm below the TCP, then held until the timeout). Seen
    rising above its place, it is held, and placed again with the fingers let go fully open."""
    import dataclasses

    sim, expert = make("single", 0)
    for _ in range(400):
        job, phase = expert._tags[expert._i] if expert._tags else (None, "")
        if phase == "retreat" and sim.tcp_pose()[0][2] > expert._planned_block_goal[0][2] + 0.025 + below_tcp:
            break
        for a in expert.chunk(sim.joint_positions(), sim.objects(), 50)[:3]:
            sim.set_arm_target(a[:6])
            sim.set_gripper_target(a[6])
            sim.step(8)
    assert phase == "retreat", phase
    q = sim.joint_positions()
    tcp, _ = sim.tcp_pose()
    risen = [dataclasses.replace(o, position=tcp + [0.0, 0.0, -below_tcp]) if o.name == "red_block" else o
             for o in sim.objects()]
    expert.chunk(q, risen, 10)
    assert "still between the fingers after the release" in expert.last_replan_reason
    phases = [phase for job, phase in expert._tags if job == 0]
    assert "lower" in phases and not {"to_block", "descend", "close"} & set(phases), phases
    opening = expert._plan[[k for k, tag in enumerate(expert._tags) if tag == (0, "open")], 6]
    assert opening.max() == pytest.approx(robot_model.GRIPPER_MAX_OPENING)


def test_a_block_under_another_is_uncovered_first(make, caplog):
    """`stack` with the blue block resting on the green one, whose turn comes first (seen: the expert went
    down for the green block through the blue one, and stalled): the blue block is put down on the table
    first, then the tower is built."""
    import logging

    from skipvla_ros.standins.yam_sim import BLOCK_SIZE

    sim, expert = make("stack", 4)
    green = next(o for o in sim.objects() if o.name == "green_block")
    sim.set_object_pose("blue_block", green.position + [0.0, 0.0, BLOCK_SIZE + 0.001], green.quat_xyzw)
    sim.step(120)
    with caplog.at_level(logging.INFO, logger="skipvla_ros.standins.expert"):
        expert.chunk(sim.joint_positions(), sim.objects(), 10)
        assert [(j.block, j.place) for j in expert._jobs] == [
            ("blue_block", "table"), ("green_block", "stack"), ("blue_block", "stack")]
        result = run_episode(sim, expert, timeout_s=60.0)
    assert result["success"], result
    assert not [r for r in caplog.records if "no progress" in r.getMessage()]


@pytest.mark.parametrize("green_dx,blue_dx", [(0.015, 0.015), (0.019, -0.021), (0.0, 0.025), (-0.012, 0.0)])
def test_a_tower_is_done_as_the_sims_success_has_it(make, green_dx, blue_dx):
    """The expert's `stack` jobs are satisfied exactly when the sim's tower predicate holds: each block on the
    one below it (a blue block over the base but 21 mm off the green one is not; the expert took it for done
    and held, silent, while the task was not)."""
    from skipvla_ros.standins.expert import STACK_ORDER
    from skipvla_ros.standins.yam_sim import BLOCK_SIZE

    sim, expert = make("stack", 4)
    base = next(o for o in sim.objects() if o.name == "red_block").position
    for level, (name, dx) in enumerate(zip(STACK_ORDER[1:], (green_dx, green_dx + blue_dx)), start=1):
        sim.set_object_pose(name, base + [dx, 0.0, level * BLOCK_SIZE])
    objs = {o.name: o for o in sim.objects()}
    assert all(expert._satisfied(job, objs) for job in expert._all_jobs) == sim.tower()


def test_a_block_below_knocked_off_where_it_was_planned_is_gone_for_where_it_is(make):
    """Seen on `stack` seed 3 (before the transits took the grasp yaw nearest in joint space): the arm going down
    to the blue block behind the tower pushed the green block 11 mm along the red one; blue, carried to where
    green was planned to end, tipped over its edge, the tower was knocked over and the episode timed out. Found
    during the carry, the place is planned again on green as it is (seed 31 now: green 9 mm off)."""
    sim, expert = make("stack", 31)
    result = run_episode(sim, expert, timeout_s=40.0)
    assert result["success"], result
    assert "mm from where blue_block was planned to go on it" in expert.last_replan_reason, expert.last_replan_reason


@pytest.mark.parametrize("task,seed", [("multi", 12), ("stack", 2005)])
def test_a_transit_takes_the_grasp_yaw_nearest_in_joint_space(make, task, seed):
    """Of the symmetric grasp yaws a hover may take, the one the joints reach soonest: the yaw nearest the TCP's
    had its solution a wrist turn away in these layouts (the TCP turned 199 and 230 deg; on `stack`, seed
    2005, the block slipped in the grasp and tipped off the tower at the release). Each transit of the plan
    turns the wrist by at most a quarter turn."""
    sim, expert = make(task, seed)
    expert.chunk(sim.joint_positions(), sim.objects(), 10)
    turns = {}
    for k, (job, phase) in enumerate(expert._tags):
        if phase in ("to_block", "to_place"):
            first, _ = turns.get((job, phase), (k, k))
            turns[(job, phase)] = (first, k)
    assert len(turns) >= 3
    for (job, phase), (first, last) in turns.items():
        wrist = abs(expert._plan[last, 5] - expert._plan[first - 1, 5])
        assert wrist <= np.pi / 2, (job, phase, np.degrees(wrist))


def test_no_progress_along_the_plan_replans(make, caplog):
    """An arm that stays where it is (blocked by something) while its chunks lead on: the plan is made again
    from the state after STALL_CHUNKS chunks, with the reason logged."""
    import logging

    from skipvla_ros.standins.expert import STALL_CHUNKS

    sim, expert = make("single", 0)
    q, objects = sim.joint_positions(), sim.objects()
    with caplog.at_level(logging.INFO, logger="skipvla_ros.standins.expert"):
        for _ in range(STALL_CHUNKS + 3):
            expert.chunk(q, objects, 25)
    stalls = [r.getMessage() for r in caplog.records if "no progress along the plan" in r.getMessage()]
    assert stalls and "(red_block -> box, start: blocked?)" in stalls[0], stalls
    assert expert.replans >= 2


def test_a_job_out_of_reach_holds_the_arm_with_one_warning(make, caplog):
    import dataclasses
    import logging

    sim, expert = make("single", 0)
    q = sim.joint_positions()
    far = [dataclasses.replace(o, position=np.array([2.0, 0.0, 0.02])) if o.name == "red_block" else o
           for o in sim.objects()]
    with caplog.at_level(logging.WARNING, logger="skipvla_ros.standins.expert"):
        chunks = [expert.chunk(q, far, 10) for _ in range(3)]
    for actions in chunks:
        np.testing.assert_allclose(actions, np.repeat(q[None, :], 10, axis=0))
    warnings = [r.getMessage() for r in caplog.records if "holds" in r.getMessage()]
    assert len(warnings) == 1 and "red_block -> box out of reach" in warnings[0], warnings
    assert "opening" in warnings[0] and "not held" in warnings[0], warnings


def test_of_equal_room_the_box_slot_is_the_one_the_wrist_is_nearest(make):
    """`multi`: the first block goes to one of the empty box's four slots, two of each yaw a quarter turn apart.
    The first of them was taken: after the planner's carry to a hover at the other yaw (lined up with the box's
    faces) the wrist turned 90 deg there, about 3 s. Of equal room, the slot whose yaw the wrist is nearest."""
    from skipvla_ros.standins.expert import _Job, _yaw

    sim, expert = make("multi", 2)
    objs = {o.name: o for o in sim.objects()}
    box_yaw = _yaw(objs["box"].quat_xyzw)
    for yaw_now in (box_yaw, box_yaw + np.pi / 2, box_yaw - np.pi + 0.1):
        yaw = expert._place_target(_Job("red_block", "box"), objs, yaw_now)[3]
        assert abs((yaw - yaw_now + np.pi / 2) % np.pi - np.pi / 2) < 0.2, (np.degrees(yaw_now), np.degrees(yaw))
