"""The motion planner core (skipvla_ros.core.planning): each pipeline stage alone, then whole plans."""

import numpy as np
import pytest

from skipvla_ros.core import planning as pl
from skipvla_ros.core import robot_model
from skipvla_ros.core.kinematics import quat_angle, top_down_quat
from skipvla_ros.standins.yam_sim import HOME_Q

OPEN = robot_model.GRIPPER_MAX_OPENING
BLOCK = [0.30, -0.15, 0.02, 0.04, 0.04, 0.04]
TRAY = [0.30, 0.10, 0.025, 0.16, 0.16, 0.05]
FAR_TRAY = [0.20, 0.25, 0.025, 0.16, 0.16, 0.05]


@pytest.fixture(scope="module")
def planner():
    planner = pl.Planner()
    yield planner
    planner.close()


def home(opening=OPEN):
    return np.array(list(HOME_Q) + [opening])


def top_down_at(planner, pos, yaw=0.0):
    q = planner.kin.ik(pos, top_down_quat(yaw), seeds=[np.array(HOME_Q)])
    assert q is not None
    return q


def context(planner, q_start, boxes, target, stages=(), **request):
    """A context after running ``stages`` (names from PIPELINE) in order (``request``: more PlanRequest fields)."""
    ctx = pl.PlanningContext(pl.PlanRequest(np.asarray(q_start, float), np.asarray(boxes, float), target, **request),
                             planner.config, planner)
    for name, stage in pl.PIPELINE:
        if name in stages:
            stage(ctx)
    return ctx


def failure(stage, ctx) -> pl.PlanningError:
    with pytest.raises(pl.PlanningError) as info:
        stage(ctx)
    return info.value


# ---- hover pose ----
def test_hover_pose_is_top_down_at_the_clearance():
    pos, quat = pl.hover_pose(BLOCK, 0.08, yaw=0.3)
    assert np.allclose(pos, [0.30, -0.15, 0.04 + 0.08])
    z_axis = np.array(robot_model_matrix(quat))[:, 2]
    assert np.allclose(z_axis, [0, 0, -1], atol=1e-9)
    assert pl.tcp_yaw(quat) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="0.08"):
        pl.PlannerConfig(clearance=0.05)
    with pytest.raises(ValueError, match="planning hulls"):     # the motion between checks alone: not enough
        pl.PlannerConfig(box_margin=pl.PlannerConfig().check_resolution / 4)


def robot_model_matrix(quat):
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(quat).as_matrix()


def test_hover_yaws_follow_the_box_axes_nearest_the_wrist_first():
    square = pl.hover_yaws([0, 0, 0, 0.04, 0.045, 0.04], current_yaw=1.4)
    assert len(square) == 4 and square[0] == pytest.approx(np.pi / 2)
    long_in_y = pl.hover_yaws([0, 0, 0, 0.04, 0.12, 0.04], current_yaw=3.0)   # close across x
    assert [round(abs(y), 6) for y in long_in_y] == [round(np.pi, 6), 0.0]
    turned = pl.hover_yaws([0, 0, 0, 0.04, 0.045, 0.04], current_yaw=1.4, box_yaw=0.3)  # the block's faces
    assert np.allclose(sorted(turned), sorted(pl._wrap(np.array([0.3, 0.3 + np.pi / 2, 0.3 + np.pi, 0.3 - np.pi / 2]))))
    assert turned[0] == pytest.approx(0.3 + np.pi / 2)


def test_hover_yaws_of_a_turned_rectangle_close_across_its_narrow_side():
    """A 2 x 6 cm footprint turned 40 deg: its axis-aligned bounds (5.4 x 5.9 cm) are square within 1 cm, and
    all four yaws were offered (the planner chose one closing across the 6 cm side); its sides are not."""
    box, yaw = [0, 0, 0, 0.0539, 0.0588, 0.04], np.radians(40) - np.pi / 2      # the detector's yaw convention
    assert len(pl.hover_yaws(box, 0.0, box_yaw=yaw)) == 4
    yaws = pl.hover_yaws(box, 0.0, box_yaw=yaw, sides=[0.02, 0.06])             # 2 cm along the yaw
    assert np.allclose(sorted(np.abs(pl._wrap(np.array(yaws) - yaw))), [0.0, np.pi])   # the fingers on its 2 cm width
    assert len(pl.hover_yaws(box, 0.0, box_yaw=yaw, sides=[np.nan, np.nan])) == 4   # unknown: the bounds


def test_the_hover_pose_lines_up_with_the_target_footprint(planner):
    request = pl.PlanRequest(np.append(top_down_at(planner, [0.25, -0.1, 0.15]), 0.07), np.array([BLOCK]), 0,
                             yaws=[0.4])
    response = planner.plan(request)
    assert response.result is pl.Result.SUCCESS, response.message
    _, quat = planner.kin.fk(response.context.trajectory.positions[-1])
    off = (pl.tcp_yaw(quat) - 0.4) % (np.pi / 2)      # a square's sides repeat every quarter turn
    assert min(off, np.pi / 2 - off) < 1e-2


def test_the_goal_is_the_hover_solution_the_arm_reaches_soonest(planner):
    """Bench planner scene 4 (a random start, joint6 at 87 deg, the blue block the target): the solution of
    the hover yaw nearest the TCP's yaw lay a wrist turn away, 204 deg and a 2.76 s transit."""
    q_start = np.array([-1.6537, 2.2506, 1.9314, -1.0373, -0.5469, 1.5271, OPEN])
    boxes = np.array([[0.2204, 0.152, 0.0201, 0.0545, 0.0545, 0.04], [0.2448, 0.2833, 0.0201, 0.0544, 0.0544, 0.04],
                      [0.2725, -0.1365, 0.0201, 0.0562, 0.0562, 0.04], [0.3342, 0.0076, 0.0251, 0.2261, 0.2261, 0.05]])
    response = planner.plan(pl.PlanRequest(q_start, boxes, 2))
    assert response.result is pl.Result.SUCCESS, response.message
    goal = response.context.q_goal
    assert np.degrees(abs(goal[5] - q_start[5])) < 60
    assert response.context.trajectory.duration < 1.5
    seconds = planner.kin.seconds_between(q_start, goal, planner.vmax)
    for pos, quat, _ in response.context.hover_poses:        # no other yaw's solution from the same seed is sooner
        q = planner.kin.ik(pos, quat, seeds=[q_start[:6]], n_seeds=1, pos_tol=pl.IK_POS_TOL, rot_tol=pl.IK_ROT_TOL)
        if q is not None and planner.world.valid(q):
            assert planner.kin.seconds_between(q_start, q, planner.vmax) >= seconds - 1e-6


def test_nan_huge_and_far_boxes_are_dropped():
    # A huge box poisons the scene: PyBullet misses contacts with one of 1e16 m, a parked one of 400 m still
    # encloses the arm, and taken for the held object it makes the collision checks' step count explode.
    boxes = np.array([BLOCK, [np.nan] * 6, TRAY, [0.3, 0, 0.02, 0.04, 0.0, 0.04], [0.3, 0, 0.02, 400.0, 400.0, 400.0],
                      [0.3, 0, 0.02, 0.04, 0.04, 1e16], [60.0, 0, 0.02, 0.04, 0.04, 0.04]])
    kept, index = pl.finite_boxes(boxes)
    assert index.tolist() == [0, 2] and np.allclose(kept, [BLOCK, TRAY])


def test_a_box_does_not_inherit_a_removed_held_objects_pass_through_the_fingers():
    """The pool of cuboid bodies evicts unused ones; PyBullet keeps a removed body's collision filter pairs and
    gives its id to the next body: a box that got a held object's id passed through the gripper unseen."""
    planner = pl.Planner(pl.PlannerConfig())
    world = planner.world
    world.POOL_SIZE = 2                                       # evict soon
    try:
        q = np.array([0.0, 1.0, 1.0, -np.pi / 2, 0.0, -np.pi / 2])      # TCP top-down at (0.12, 0, 0.15)
        tcp = planner.kin.fk(q)[0]
        world.set_scene(np.zeros((0, 6)), 0.0, 0.04, pl.Attached(np.full(3, 0.04), np.eye(4), "opening"))
        held = world._attached
        ids = []
        for k in range(3):                                    # new sizes: the held object's body is evicted
            world.set_scene(np.array([[*tcp, 0.02 + 0.005 * k, 0.02, 0.02]]), 0.0, 0.0)   # fingers closed on it
            ids.append(world._boxes[0])
            assert not world.valid(q), f"box {k} (body {ids[-1]}) between the closed fingers not seen"
        assert held in ids                                    # the case: one box got the held object's id
    finally:
        planner.close()


# ---- request checks ----
def test_check_request(planner):
    ctx = context(planner, home(), [BLOCK], 0)
    pl.check_request(ctx)
    assert ctx.q_start.shape == (6,) and ctx.opening == pytest.approx(OPEN)
    over = home()
    over[1] = planner.limits.lower[1] - 0.005            # within the tolerance: clipped
    ctx = context(planner, over, [BLOCK], 0)
    pl.check_request(ctx)
    assert ctx.q_start[1] == pytest.approx(planner.limits.lower[1])
    over[1] = planner.limits.lower[1] - 0.2
    assert failure(pl.check_request, context(planner, over, [BLOCK], 0)).result is pl.Result.INVALID_START
    nan = home()
    nan[3] = np.nan
    assert failure(pl.check_request, context(planner, nan, [BLOCK], 0)).result is pl.Result.INVALID_START
    e = failure(pl.check_request, context(planner, home(), np.zeros((0, 6)), 0))
    assert e.result is pl.Result.NO_TARGET and "no boxes" in str(e)
    assert failure(pl.check_request, context(planner, home(), [BLOCK], None)).result is pl.Result.NO_TARGET
    assert failure(pl.check_request, context(planner, home(), [BLOCK], 3)).result is pl.Result.NO_TARGET
    for yaws in ([np.nan], [0.1, 0.2]):                       # one finite yaw per box
        ctx = context(planner, home(), [BLOCK], 0)
        ctx.request.yaws = yaws
        assert failure(pl.check_request, ctx).result is pl.Result.NO_TARGET
    for grasped in ([np.nan] * 6, BLOCK[:5], [0.3, -0.15, 0.02, 0.04, 0.04, 0.0]):   # one usable box, or None
        e = failure(pl.check_request, context(planner, home(), [BLOCK], 0, grasped=grasped))
        assert e.result is pl.Result.INVALID_START and "grasped" in str(e)
    ctx = context(planner, home(), [BLOCK], 0, grasped=BLOCK)
    pl.check_request(ctx)
    assert np.allclose(ctx.grasped, BLOCK)


def test_load_scene_attaches_a_held_block_and_keeps_the_target_free_above(planner):
    q = top_down_at(planner, [0.30, -0.15, 0.024])          # closed on the block, as after a grasp
    ctx = context(planner, np.append(q, 0.04), [BLOCK, TRAY], 1, ("check_request", "load_scene"))
    assert ctx.held == [0] and ctx.attached is not None and ctx.attached.source == "box 0"
    ctx = context(planner, np.append(q, 0.04), [TRAY], 0, ("check_request", "load_scene"))
    assert ctx.attached.source == "opening" and np.allclose(ctx.attached.extents, 0.04)  # not seen: a cube
    e = failure(pl.load_scene, context(planner, np.append(q, 0.04), [BLOCK, TRAY], 0, ("check_request",)))
    assert e.result is pl.Result.NO_TARGET and "held" in str(e)
    # the target's margin is on its sides, not above its top: a TCP pose just above it is free
    ctx = context(planner, home(), [BLOCK], 0, ("check_request", "load_scene"))
    assert not ctx.held and ctx.attached is None
    just_above = top_down_at(planner, [0.30, -0.15, 0.04 + robot_model.FINGERTIP_LENGTH + 0.005 + 0.01])
    assert planner.world.valid(just_above)
    beside = top_down_at(planner, [0.30, -0.15 + 0.02 + 0.01, 0.04])   # 1 cm beside it: in the margin
    assert not planner.world.valid(beside)


def test_an_object_wider_than_held_max_opening_is_held_where_the_fingers_squeeze_it(planner):
    """A 7 cm wide box grasped: the fingers stop at 72 mm, above held_max_opening (60 mm). From the opening
    alone it is no grasp (an open gripper, the box an obstacle around the fingers, a post-place retreat);
    with the set-point the arbiter commanded (0: the hand-over after a grasp closes to the lower limit) the
    fingers squeeze it: it is held. A gripper open at its set-point (after a release) holds nothing."""
    wide = [0.30, -0.15, 0.03, 0.07, 0.05, 0.06]
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.045]), 0.072)
    stages = ("check_request", "load_scene")
    ctx = context(planner, q, [wide, TRAY], 1, stages)
    assert not ctx.closed and not ctx.held and ctx.attached is None
    assert pl._post_place_retreat(ctx) > 0.0
    ctx = context(planner, q, [wide, TRAY], 1)
    ctx.request.setpoint = 0.0
    for name in stages:
        dict(pl.PIPELINE)[name](ctx)
    assert ctx.closed and ctx.held == [0] and ctx.attached.source == "box 0"
    assert pl._post_place_retreat(ctx) == 0.0
    for setpoint in (0.072, 0.07):                     # at the set-point, or within held_squeeze_m of it
        ctx = context(planner, q, [wide, TRAY], 1)
        ctx.request.setpoint = setpoint
        pl.check_request(ctx)
        assert not ctx.closed
    ctx = context(planner, q, [wide, TRAY], 1)
    ctx.request.setpoint = float("nan")
    assert failure(pl.check_request, ctx).result is pl.Result.INVALID_START


def test_a_block_grasped_at_the_tray_rim_is_held_and_the_tray_stays_the_target(planner):
    """The TCP of a block grasped 2.5 cm from the tray lies inside the tray's box grown by held_tolerance too.
    The largest such box was attached and every one left the obstacles, so the carry to the tray was a
    NO_TARGET (the target held) and a carry elsewhere had a 22 cm tray riding on the gripper (`bench planner
    --starts toggles`, stack seed 2008: no hover free of it), also where the detector had cut the block out."""
    rim_block = [0.30, 0.003, 0.02, 0.04, 0.04, 0.04]           # the tray spans y 0.02 .. 0.18
    q = np.append(top_down_at(planner, [0.30, 0.003, 0.024]), 0.04)
    ctx = context(planner, q, [rim_block, TRAY], 1, ("check_request", "load_scene"))
    assert ctx.held == [0] and ctx.attached.source == "box 0"
    response = planner.plan(pl.PlanRequest(q, np.array([rim_block, TRAY]), 1))
    assert response.success, response.message
    assert "box 1" in response.message            # the tray stays an obstacle: the retreat clears it
    # the detector cut the block out with the gripper: the tray alone contains the TCP, and is too wide to hold
    ctx = context(planner, q, [TRAY], 0, ("check_request", "load_scene"))
    assert not ctx.held and ctx.attached.source == "opening"
    assert planner.plan(pl.PlanRequest(q, np.array([TRAY]), 0)).success


def test_goals_are_solved_within_the_limits_the_planner_is_given():
    """Narrower position limits than the model's: IK (its seeds and wrapping) keeps to them, or every goal
    outside them failed late, in validation or as OMPL planning failures."""
    import dataclasses

    full = robot_model.joint_limits()
    upper = full.upper.copy()
    upper[5] = -0.3                                  # the wrist: -2.09 .. -0.3 rad (its home -pi/2), not to 2.09
    narrow = pl.Planner(limits=dataclasses.replace(full, upper=upper))
    try:
        assert narrow.kin.upper[5] == pytest.approx(-0.3)
        for target in (0, 1):
            response = narrow.plan(pl.PlanRequest(home(), np.array([BLOCK, TRAY]), target, yaws=[0.7, -0.3]))
            assert response.success, response.message
            assert np.all(response.context.trajectory.positions[:, 5] <= -0.3 + 1e-6)
    finally:
        narrow.close()


def test_a_tall_held_object_raises_the_hover_above_the_target(planner):
    """A 12 cm block grasped 1 cm under its top hangs 11 cm below the TCP: at the 8 cm clearance every goal
    put it into the tray (IK_FAILURE, blocked); the hover rises until it clears the tray."""
    tall = [0.30, -0.15, 0.06, 0.04, 0.04, 0.12]
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.11]), 0.04)
    response = planner.plan(pl.PlanRequest(q, np.array([tall, TRAY]), 1))
    assert response.success, response.message
    hover = response.context.hover[0]
    tray_top = TRAY[2] + TRAY[5] / 2
    assert hover[2] - 0.11 >= tray_top + planner.config.box_margin, hover   # its bottom above the tray
    ctx = context(planner, home(), [BLOCK, TRAY], 1, ("check_request", "load_scene", "target_pose"))
    assert ctx.hover_poses[0][0][2] == pytest.approx(tray_top + planner.config.clearance)   # nothing held: as before


def test_the_block_under_the_one_held_is_not_held(planner):
    """A block taken off another, the detector having cut the held one out: the one beneath contains the TCP
    grown by held_tolerance, but its top is below the fingertips; it stays an obstacle, the held one a cube."""
    under = [0.30, -0.15, 0.02, 0.04, 0.04, 0.04]
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.055]), 0.043)   # closed on a block resting on it
    ctx = context(planner, q, [under, TRAY], 1, ("check_request", "load_scene"))
    assert not ctx.held and ctx.attached.source == "opening"


def test_a_tall_object_cut_by_the_detector_is_held_whole_as_the_box_the_last_transit_went_to(planner):
    """The live detector cuts the points around the fingers out (arm_margin, 2 cm): of a 12 cm block grasped
    1 cm under its top it leaves the part below as a box whose top is below the fingertips, which the held test
    takes for a block under the one held. Without more, that part stays an obstacle, a cube as wide as the
    opening is attached and the hover is not raised: the block's bottom would hang into the tray. With the box
    the last transit went to (as the planner node passes it), the block is held whole, that part with it."""
    tall = np.array([0.30, -0.15, 0.06, 0.04, 0.04, 0.12])
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.11]), 0.04)
    cut = 0.11 - robot_model.FINGERTIP_LENGTH - 0.02
    below = [0.30, -0.15, cut / 2, 0.04, 0.04, cut]
    stages = ("check_request", "load_scene")
    ctx = context(planner, q, [below, TRAY], 1, stages)
    assert not ctx.held and ctx.attached.source == "opening"                  # as before: not raised
    tray_top = TRAY[2] + TRAY[5] / 2
    response = planner.plan(pl.PlanRequest(q, np.array([below, TRAY]), 1, grasped=tall))
    assert response.success, response.message
    ctx = response.context
    assert ctx.held == [0] and ctx.attached.source == "grasped" and np.allclose(ctx.attached.extents, tall[3:])
    assert "held: the box the last transit went to (boxes [0]" in response.message
    assert ctx.hover[0][2] - 0.11 >= tray_top + planner.config.box_margin, ctx.hover   # its bottom above the tray
    # a block taken off another: the one beneath is not inside the box grasped, and stays an obstacle
    under, held = [0.30, -0.15, 0.02, 0.04, 0.04, 0.04], np.array([0.30, -0.15, 0.06, 0.04, 0.04, 0.04])
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.064]), 0.04)
    ctx = context(planner, q, [under, TRAY], 1, stages, grasped=held)
    assert not ctx.held and ctx.attached.source == "grasped" and np.allclose(ctx.attached.extents, 0.04)
    # a block grasped beside the one the last transit went to (the VLA took its neighbour): the opening's cube
    ctx = context(planner, q, [under, TRAY], 1, stages, grasped=held + [0.04, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert ctx.attached.source == "opening"
    # the tall block on a plate: its part below the fingers is held with it, the plate under it is not
    on_plate, plate = tall + [0, 0, 0.01, 0, 0, 0], [0.30, -0.15, 0.005, 0.06, 0.06, 0.01]
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.12]), 0.04)
    cut = 0.12 - robot_model.FINGERTIP_LENGTH - 0.02
    part = [0.30, -0.15, (0.01 + cut) / 2, 0.04, 0.04, cut - 0.01]
    ctx = context(planner, q, [part, plate, TRAY], 2, stages, grasped=on_plate)
    assert ctx.held == [0] and ctx.attached.source == "grasped"


def test_stack_top_is_the_box_resting_on_the_target_and_on_it_in_turn():
    tower = [[0.30, 0.10, 0.02, 0.04, 0.04, 0.04], [0.305, 0.10, 0.06, 0.04, 0.04, 0.04], [0.30, 0.10, 0.10, 0.04, 0.04, 0.04]]
    assert [pl.stack_top(tower, k) for k in range(3)] == [2, 2, 2]
    assert pl.stack_top(tower, 0, exclude=[1]) == 0           # the held block: nothing rests on the base then
    assert pl.stack_top([TRAY, [0.30, 0.10, 0.025, 0.04, 0.04, 0.04]], 0) == 0   # in the tray, not on it
    assert pl.stack_top([BLOCK, [0.36, -0.15, 0.06, 0.04, 0.04, 0.04]], 0) == 0  # beside its footprint


def test_a_place_on_a_tower_seen_as_two_boxes_hovers_above_its_top(planner):
    """The detector saw the tower as two boxes, the base's top cut short by the block on it, and the scorer
    picked the base: every hover over the base put the held block into the one on it (IK_FAILURE, the transit
    handed to the VLA: `stack`, seed 2001, 6 s slower)."""
    base, on_it = [0.32, -0.05, 0.0155, 0.04, 0.04, 0.031], [0.32, -0.05, 0.06, 0.04, 0.04, 0.04]
    q = np.append(top_down_at(planner, [0.30, -0.15, 0.024]), 0.04)    # closed on BLOCK, after its grasp
    response = planner.plan(pl.PlanRequest(q, np.array([BLOCK, base, on_it]), 1))
    assert response.success, response.message
    assert "box 1 has box 2 on it" in response.message
    assert response.hover[0][2] == pytest.approx(0.08 + 0.08)         # the clearance above the top block
    dense_check(planner, response)


def test_check_start_retreats_out_of_the_tray_after_a_release(planner):
    q = top_down_at(planner, [0.30, 0.10, 0.038])           # open fingers inside the tray
    ctx = context(planner, np.append(q, 0.07), [TRAY, BLOCK], 1, ("check_request", "load_scene"))
    pl.check_start(ctx)
    assert ctx.q_retreat is not None and ctx.retreat_allowed
    assert planner.kin.fk(ctx.q_retreat)[0][2] > 0.038 + 0.03
    assert planner.world.valid(ctx.q_retreat)


def sweeps(p: pl.Planner, response, unseen, rising_at=None) -> bool:
    """The trajectory touches (the margins of) ``unseen``, boxes the planner was not given, beside BLOCK and
    FAR_TRAY; with ``rising_at`` (xy), not counted while the TCP is still straight above it (the retreat, allowed
    to rise through them)."""
    p.world.set_scene(np.array([BLOCK, FAR_TRAY, *unseen]), p.config.table_height, 0.065, None,
                      names=["block", "tray"] + [f"unseen_{k}" for k in range(len(unseen))])
    traj = response.trajectory
    qs = [traj.at(t)[0] for t in np.arange(0.0, traj.duration, 0.005)]
    if rising_at is not None:
        qs = [q for q in qs if np.linalg.norm(p.kin.fk(q[:6])[0][:2] - np.asarray(rising_at)) > 3e-3]
    return any(not p.world.valid(q) for q in qs)


def test_a_transit_after_a_release_first_rises_clear_of_what_the_fingers_let_go(planner):
    """The height ablation ends a place once the TCP rose a little above the block let go; the block is cut out
    of the detection between the fingers, and the transit straight from there sweeps it away (one of two causes
    a `multi` failure's logs leave open). An open gripper that low first retreats straight up to
    release_clearance above the surface under it."""
    cfg = planner.config
    unseen = [[0.30, 0.10, 0.02, 0.04, 0.04, 0.04]]         # the block just put down, not among the boxes
    request = pl.PlanRequest(np.append(top_down_at(planner, [0.30, 0.10, 0.04]), 0.065),
                             np.array([BLOCK, FAR_TRAY]), 0)
    blind = pl.Planner(pl.PlannerConfig(release_clearance=0.0))
    try:
        without = blind.plan(request)
        assert without.success and without.context.q_retreat is None and sweeps(blind, without, unseen)
    finally:
        blind.close()
    response = planner.plan(request)
    assert response.success, response.message
    ctx = response.context
    assert ctx.q_retreat is not None and "release_clearance" in response.message
    start, end = planner.kin.fk(ctx.path[0])[0], planner.kin.fk(ctx.path[1])[0]
    assert np.linalg.norm(end[:2] - start[:2]) < 3e-3                      # straight up
    assert end[2] >= cfg.table_height + cfg.release_clearance - 1e-3
    dense_check(planner, response)
    assert not sweeps(planner, response, unseen)
    # closed on a block, or open high above the surface: no retreat for it
    grasped = planner.plan(pl.PlanRequest(np.append(top_down_at(planner, [0.30, 0.10, 0.04]), 0.04),
                                          np.array([BLOCK, FAR_TRAY]), 0))
    assert grasped.success and "release_clearance" not in grasped.message, grasped.message
    assert planner.plan(pl.PlanRequest(home(), np.array([BLOCK, TRAY]), 0)).context.q_retreat is None


def test_a_transit_after_a_release_on_a_tower_hidden_from_the_detector_rises_release_rise(planner):
    """On `stack` the arm hides the tower's base as well as the block let go of on it: the surface read is the
    table, the open fingers only 2 mm below release_clearance, and a 1 cm retreat left them around the block,
    which the transit took off the tower. The retreat is release_rise long at least."""
    cfg = planner.config
    tower = [[0.30, 0.10, 0.02, 0.04, 0.04, 0.04], [0.30, 0.10, 0.06, 0.04, 0.04, 0.04]]   # neither detected
    request = pl.PlanRequest(np.append(top_down_at(planner, [0.30, 0.10, 0.068]), 0.065),
                             np.array([BLOCK, FAR_TRAY]), 0)
    short = pl.Planner(pl.PlannerConfig(release_rise=0.0))
    try:
        without = short.plan(request)
        assert without.success and without.context.retreat_length < 0.02
        assert sweeps(short, without, tower, rising_at=[0.30, 0.10])
    finally:
        short.close()
    response = planner.plan(request)
    assert response.success, response.message
    assert response.context.retreat_length >= cfg.release_rise - 1e-9, response.message
    dense_check(planner, response)
    assert not sweeps(planner, response, tower, rising_at=[0.30, 0.10])


def test_check_start_refuses_self_collision_and_an_inescapable_start(planner):
    folded = home()
    folded[:6] = [-1.7, 1.61, 0.42, -1.69, 0.17, -1.15]     # the gripper folded back onto link2
    ctx = context(planner, folded, [BLOCK], 0, ("check_request", "load_scene"))
    assert planner.world.contacts(ctx.q_start), "this pose must be in self-collision for the test"
    e = failure(pl.check_start, ctx)
    assert e.result is pl.Result.INVALID_START and "self-collision" in str(e)
    buried = [0.25, 0.0, 0.3, 0.6, 0.6, 0.6]                # a box around the whole gripper
    ctx = context(planner, home(), [BLOCK, buried], 0, ("check_request", "load_scene"))
    e = failure(pl.check_start, ctx)
    assert e.result is pl.Result.INVALID_START and "box 1" in str(e)


# ---- goal ----
def test_target_pose_and_goal_ik(planner):
    ctx = context(planner, home(), [BLOCK, TRAY], 0, ("check_request", "load_scene", "check_start", "target_pose"))
    assert len(ctx.hover_poses) == 4
    pl.goal_ik(ctx)
    pos, quat = planner.kin.fk(ctx.q_goal)
    assert np.linalg.norm(pos - ctx.hover[0]) < 2e-3 and quat_angle(quat, ctx.hover[1]) < 0.02
    assert np.all(ctx.q_goal >= planner.kin.lower) and np.all(ctx.q_goal <= planner.kin.upper)


def test_goal_ik_unreachable_and_blocked(planner):
    far = [[1.5, 0.0, 0.02, 0.04, 0.04, 0.04]]
    ctx = context(planner, home(), far, 0, ("check_request", "load_scene", "check_start", "target_pose"))
    e = failure(pl.goal_ik, ctx)
    assert e.result is pl.Result.IK_FAILURE and "unreachable" in str(e)
    lid = [0.30, -0.15, 0.14, 0.10, 0.10, 0.04]              # something where the hover pose would be
    ctx = context(planner, home(), [BLOCK, lid], 0, ("check_request", "load_scene", "check_start", "target_pose"))
    e = failure(pl.goal_ik, ctx)
    assert e.result is pl.Result.IK_FAILURE and "blocked" in str(e) and "box 1" in str(e)


# ---- planner and response steps ----
WALL = [0.30, 0.0, 0.14, 0.30, 0.03, 0.28]


def wall_context(planner, stages):
    q = top_down_at(planner, [0.28, 0.22, 0.12])
    return context(planner, np.append(q, OPEN), [[0.28, -0.22, 0.02, 0.04, 0.04, 0.04], WALL], 0, stages)


def test_plan_direct_when_free_rrtconnect_around_a_wall(planner):
    ctx = context(planner, home(), [BLOCK], 0, ("check_request", "load_scene", "check_start", "target_pose",
                                                "goal_ik", "plan"))
    assert ctx.planner_used == "direct" and len(ctx.path) == 2
    ctx = wall_context(planner, ("check_request", "load_scene", "check_start", "target_pose", "goal_ik", "plan"))
    assert ctx.planner_used == "rrtconnect" and len(ctx.path) >= 3
    for a, b in zip(ctx.path[:-1], ctx.path[1:]):
        assert planner.world.segment_valid(a, b, 0.02)


def test_simplify_keeps_a_valid_shorter_path(planner):
    ctx = wall_context(planner, ("check_request", "load_scene", "check_start", "target_pose", "goal_ik", "plan"))
    dense = [ctx.path[0]]
    for a, b in zip(ctx.path[:-1], ctx.path[1:]):       # the same path with many redundant waypoints
        dense += [a + u * (b - a) for u in np.linspace(0, 1, 8)[1:]]
    ctx.path = np.array(dense)
    pl.simplify(ctx)
    assert len(ctx.path) < len(dense) and np.allclose(ctx.path[0], dense[0]) and np.allclose(ctx.path[-1], dense[-1])
    for a, b in zip(ctx.path[:-1], ctx.path[1:]):
        assert planner.world.segment_valid(a, b, 0.02)


def test_time_parameterize_rests_at_waypoints_within_limits(planner):
    path = np.array([HOME_Q, [0.5, 1.2, 0.8, -1.2, 0.3, -0.5], [-0.4, 1.0, 1.1, -1.5, 0.0, 0.2]])
    traj = pl.time_parameterize_path(path, planner.vmax, planner.amax, planner.jmax, 0.02)
    assert traj.times[0] == 0 and np.all(np.diff(traj.times) > 0) and np.max(np.diff(traj.times)) <= 0.02 + 1e-9
    assert np.allclose(traj.positions[0], path[0]) and np.allclose(traj.positions[-1], path[-1])
    for t, q in zip(traj.waypoint_times, path):
        pos, vel, acc = traj.at(t)
        assert np.allclose(pos, q, atol=1e-6) and np.allclose(vel, 0, atol=1e-6)
    assert np.all(np.abs(traj.velocities) <= planner.vmax + 1e-6)
    assert np.all(np.abs(traj.accelerations) <= planner.amax + 1e-6)
    assert np.max(np.abs(traj.velocities)) > 0.9 * np.min(planner.vmax)   # it does use the limits


def test_validate_catches_a_trajectory_through_an_obstacle(planner):
    ctx = context(planner, home(), [BLOCK, TRAY], 0, ("check_request", "load_scene", "check_start", "target_pose",
                                                      "goal_ik"))
    into_tray = top_down_at(planner, [0.30, 0.10, 0.03])
    ctx.path = np.array([ctx.q_start, into_tray, ctx.q_goal])      # a path that was never checked
    pl.time_parameterize(ctx)
    e = failure(pl.validate, ctx)
    assert e.result is pl.Result.PLANNING_FAILURE and "box 1" in str(e)
    ctx.path = np.array([ctx.q_start, ctx.q_goal])
    pl.time_parameterize(ctx)
    ctx.trajectory.velocities[3, 2] = 2 * planner.vmax[2]          # a tampered sample
    e = failure(pl.validate, ctx)
    assert "velocity" in str(e)



def test_validation_checks_every_segment_at_half_the_resolution(planner, monkeypatch):
    """RRTConnect's edges are checked on OMPL's own grid, whose gaps the midpoints of the planner's grid do not
    fill (a point up to 3 cm from a checked pose, the margins 1.5 cm): validation checks every segment of the
    timed trajectory at most half ``check_resolution`` of motion apart by itself."""
    ctx = wall_context(planner, ("check_request", "load_scene", "check_start", "target_pose", "goal_ik", "plan",
                                 "simplify", "time_parameterize"))
    assert ctx.planner_used == "rrtconnect"
    checked = []
    monkeypatch.setattr(planner.world, "valid", lambda q, allowed=frozenset(): checked.append(np.asarray(q)) or True)
    pl.validate(ctx)
    res, i = planner.config.check_resolution, 0
    for a, b in zip(ctx.path[:-1], ctx.path[1:]):
        n = 2 * planner.world.steps(a, b, res)
        on_line = [a] + checked[i:i + n]
        i += n
        assert np.allclose(on_line[-1], b, atol=1e-6)
        assert max(planner.world.sweep(u, v) for u, v in zip(on_line[:-1], on_line[1:])) <= res / 2 + 1e-6

# ---- whole plans ----
def dense_check(planner, response, period=0.005):
    """Independent re-check: positions every ``period`` s collision-free and within the limits, velocities
    and accelerations within the scaled limits, the end at the hover pose."""
    traj = response.trajectory
    lo, hi = planner.limits.lower[:6], planner.limits.upper[:6]
    for t in np.arange(0.0, traj.duration + period, period):
        q, v, a = traj.at(t)
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
        assert np.all(np.abs(v) <= planner.vmax * (1 + 1e-6)) and np.all(np.abs(a) <= planner.amax * (1 + 1e-6))
        allowed = response.context.retreat_allowed if t <= traj.waypoint_times[1] else frozenset()
        assert planner.world.valid(q, allowed), f"collision at t={t:.3f}: {planner.world.describe(q)}"
    pos, quat = planner.kin.fk(traj.positions[-1])
    assert np.linalg.norm(pos - response.hover[0]) < 2e-3 and quat_angle(quat, response.hover[1]) < 0.02


@pytest.mark.parametrize("case", ["free", "wall", "after_grasp", "after_release"])
def test_plan_success_is_collision_free_and_within_limits(planner, case):
    if case == "free":
        request = pl.PlanRequest(home(), np.array([BLOCK, TRAY]), 0)
    elif case == "wall":
        ctx = wall_context(planner, ())
        request = ctx.request
    elif case == "after_grasp":
        q = top_down_at(planner, [0.30, -0.15, 0.024])
        request = pl.PlanRequest(np.append(q, 0.04), np.array([BLOCK, TRAY]), 1)
    else:
        q = top_down_at(planner, [0.30, 0.10, 0.038])
        request = pl.PlanRequest(np.append(q, 0.07), np.array([TRAY, BLOCK]), 1)
    response = planner.plan(request)
    assert response.success, response.message
    assert list(response.stage_ms) == [name for name, _ in pl.PIPELINE]
    if case.startswith("after"):
        assert "retreat" in response.message
    dense_check(planner, response)


def test_a_straight_line_is_checked_at_the_states_validation_checks(planner):
    """A carry to the tower (`bench planner --starts toggles`, stack seed 2015, the full limits of the sim
    profile): the line from the first retreat grazes the tower's top block between the planner's checks.
    Checked at half the resolution, whose states were not validation's midpoints, it passed there and failed
    validation (a planning failure: the transit went to the VLA); now the retreat is lengthened instead."""
    full = pl.Planner(pl.PlannerConfig(velocity_scale=1.0, acceleration_scale=1.0))
    q = np.array([0.06544942743363304, 1.8889171262135238, 1.2474741513294694, -0.929423142336275,
                  -1.4183504494287062e-05, -0.9618502394837232, 0.0456126423850888])     # a graze: exact values
    boxes = np.array([
        [0.21455590652626436, 0.06237117832968484, 0.019989753864559548, 0.05529883745964634, 0.05529882780901634,
         0.040000745773681096],
        [0.21547681996965182, 0.06141117984221429, 0.05997942624351386, 0.05544755359817372, 0.055448520132586034,
         0.04000168668972587],
        [0.33404991225562625, 0.0218980273958498, 0.019989999999999956, 0.05492325175025295, 0.05492325175025289,
         0.04000000000000011],
        [0.24678514001311, -0.1530798264844809, 0.024989999999999984, 0.21184570700240127, 0.2118457070024013,
         0.050000000000000024]])
    try:
        response = full.plan(pl.PlanRequest(q, boxes, 1, [0.0, 0.5859691156499731, 0.0, 0.0]))
        assert response.success, response.message
        assert response.context.planner_used == "direct" and "lengthened" in response.message
    finally:
        full.close()


def test_a_line_check_with_midpoints_covers_every_state_validation_checks(planner, monkeypatch):
    a, b = home()[:6], top_down_at(planner, [0.3, 0.1, 0.15])
    res = planner.config.check_resolution
    n = planner.world.steps(a, b, res)
    checked = []
    monkeypatch.setattr(planner.world, "valid", lambda q, allowed=frozenset(): checked.append(np.asarray(q)) or True)
    assert planner.world.segment_valid(a, b, res, midpoints=True)
    for frac in np.arange(1, 2 * n + 1) / (2 * n):     # validate's states
        assert min(np.abs(c - (a + frac * (b - a))).max() for c in checked) < 1e-12


def test_plan_lengthens_the_retreat_after_a_grasp_rather_than_go_round(planner):
    """After a grasp the shortest retreat leaves the held block just above the table's margin, and the line
    from there to the hover dips into it: the retreat is lengthened straight up until the line is free, not
    RRTConnect's way round (which took twice as long on the stand-in). A stand-in layout, seed 2000."""
    q = np.array([0.923, 1.583, 0.875, -0.863, 0.0, -0.507, 0.043])
    boxes = np.array([[0.15, 0.198, 0.02, 0.04, 0.04, 0.04], [0.19, -0.228, 0.02, 0.04, 0.04, 0.04],
                      [0.259, -0.146, 0.02, 0.04, 0.04, 0.04], [0.283, 0.092, 0.025, 0.16, 0.16, 0.05]])
    first = context(planner, q, boxes, 3, ("check_request", "load_scene", "check_start", "target_pose", "goal_ik"))
    assert first.retreat_length == pytest.approx(0.02)
    assert not planner.world.segment_valid(first.q_retreat, first.q_goal, planner.config.check_resolution, midpoints=True)
    response = planner.plan(pl.PlanRequest(q, boxes, 3))
    assert response.success, response.message
    ctx = response.context
    assert ctx.planner_used == "direct" and len(ctx.path) == 3 and "lengthened" in response.message
    assert 0.02 < ctx.retreat_length <= planner.config.retreat_distance
    start, end = planner.kin.fk(ctx.path[0])[0], planner.kin.fk(ctx.path[1])[0]
    assert np.linalg.norm(end[:2] - start[:2]) < 3e-3
    assert end[2] - start[2] == pytest.approx(ctx.retreat_length, abs=3e-3)
    dense_check(planner, response)


def test_plan_failures_have_a_clear_status(planner):
    far = planner.plan(pl.PlanRequest(home(), np.array([[1.5, 0.0, 0.02, 0.04, 0.04, 0.04]]), 0))
    assert far.result is pl.Result.IK_FAILURE and "unreachable" in far.message and far.trajectory is None
    blocked = planner.plan(pl.PlanRequest(home(), np.array([BLOCK, [0.30, -0.15, 0.14, 0.10, 0.10, 0.04]]), 0))
    assert blocked.result is pl.Result.IK_FAILURE and "blocked" in blocked.message
    assert list(blocked.stage_ms)[-1] == "goal_ik"
    none = planner.plan(pl.PlanRequest(home(), np.zeros((0, 6)), None))
    assert none.result is pl.Result.NO_TARGET
