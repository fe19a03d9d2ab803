"""skipvla_ros.core.detection on synthetic depth: known boxes rendered analytically, then detected."""

import socket

import numpy as np
import pytest
from synthetic_scene import CAMERA_POSE, SyntheticScene, camera, colour, look_at, occluded, standard_scene

from skipvla_ros.core.detection import (
    Box, BoxTracker, CameraModel, DetectionError, Detector, FastSamSource, hidden, make_mask_source)

CAM = camera()


def match(boxes, scene):
    """(recall, centroid errors [m] of the matched objects, unmatched boxes)."""
    gt = scene.centers()
    errors, used = [], set()
    for k, c in enumerate(gt):
        d = [np.linalg.norm(b.center - c) if i not in used else np.inf for i, b in enumerate(boxes)]
        if d and min(d) < 0.02:
            used.add(int(np.argmin(d)))
            errors.append(min(d))
    return len(errors) / max(len(gt), 1), np.array(errors), len(boxes) - len(used)


@pytest.fixture(scope="module")
def scene():
    sc = standard_scene()
    depth, ids = sc.render(CAM)
    return sc, depth, ids


def test_standard_scene_found_with_small_centroid_error(scene):
    sc, depth, _ = scene
    boxes = Detector().detect(depth, CAM, CAMERA_POSE)
    recall, errors, phantoms = match(boxes, sc)
    assert recall == 1.0 and phantoms == 0
    assert np.max(errors) < 0.004, errors
    for box in boxes:
        k = int(np.argmin(np.linalg.norm(sc.centers() - box.center, axis=1)))
        lo, hi = sc.objects[k]
        assert np.allclose(box.extents, hi - lo, atol=0.008), (box.extents, hi - lo)
        assert box.on_table and box.center[2] == pytest.approx((hi[2] + lo[2]) / 2, abs=0.002)


def test_open_box_top_is_its_rim(scene):
    sc, depth, _ = scene
    boxes = Detector().detect(depth, CAM, CAMERA_POSE)
    big = max(boxes, key=lambda b: np.prod(b.extents))
    assert big.extents[2] == pytest.approx(0.06, abs=0.002) and big.center[2] == pytest.approx(0.03, abs=0.002)


def test_empty_table_has_no_phantom():
    depth, _ = SyntheticScene().render(CAM)
    assert Detector().detect(depth, CAM, CAMERA_POSE) == []


def test_noise_and_dropouts():
    sc = standard_scene()
    depth, _ = sc.render(CAM)
    rng = np.random.default_rng(0)
    noisy = depth + rng.normal(0, 0.001, depth.shape).astype(np.float32)
    noisy[rng.random(depth.shape) < 0.05] = 0.0
    noisy[rng.random(depth.shape) < 0.02] = np.nan
    recall, errors, phantoms = match(Detector().detect(noisy, CAM, CAMERA_POSE), sc)
    assert recall == 1.0 and phantoms == 0 and np.median(errors) < 0.005


@pytest.mark.parametrize("fill", [0.0, np.nan, np.inf])
def test_no_valid_depth_is_a_clear_error(fill):
    depth = np.full((CAM.height, CAM.width), fill, dtype=np.float32)
    with pytest.raises(DetectionError, match="no valid depth"):
        Detector().detect(depth, CAM, CAMERA_POSE)


@pytest.mark.parametrize("depth, reason", [
    (np.zeros((0, 0), np.float32), "non-empty"),
    (np.zeros((480, 640, 1), np.float32), "non-empty"),
    (np.ones((240, 320), np.float32), "camera_info"),
    (np.ones((480, 640), np.uint16), "float metres"),
])
def test_bad_depth_shapes_and_types(depth, reason):
    with pytest.raises(DetectionError, match=reason):
        Detector().detect(depth, CAM, CAMERA_POSE)


def test_bad_extrinsics_and_intrinsics(scene):
    _, depth, _ = scene
    for T in (np.eye(3), np.full((4, 4), np.nan), np.diag([2.0, 1, 1, 1])):
        with pytest.raises(DetectionError):
            Detector().detect(depth, CAM, T)
    with pytest.raises(DetectionError):
        CameraModel.from_k([0.0] * 9, 640, 480)


def test_no_table_in_view_is_a_clear_error():
    wall = SyntheticScene(table=False)
    wall.parts.append((np.array([0.6, -1.0, -0.2]), np.array([0.62, 1.0, 0.4])))  # a wall, no table
    wall.objects.append(wall.parts[0])
    T = look_at((0.1, 0.0, 0.1), (0.6, 0.0, 0.1))
    depth, _ = wall.render(CAM, T)
    with pytest.raises(DetectionError, match="no table"):
        Detector().detect(depth, CAM, T)


def test_objects_off_the_table():
    sc = (SyntheticScene()
          .add_block((0.40, 0.0, 0.12), (0.04, 0.04, 0.04))      # held above the table
          .add_block((0.40, 0.70, -0.73), (0.04, 0.04, 0.04))    # on the floor, outside the workspace
          .add_block((0.30, -0.2, 0.02), (0.04, 0.04, 0.04)))
    depth, _ = sc.render(CAM)
    boxes = Detector().detect(depth, CAM, CAMERA_POSE)
    assert len(boxes) == 2
    held = max(boxes, key=lambda b: b.center[2])
    assert not held.on_table and held.center[2] == pytest.approx(0.12, abs=0.004)
    assert held.extents[2] == pytest.approx(0.04, abs=0.006)


def test_touching_blocks_give_one_box_around_both():
    sc = SyntheticScene().add_block((0.40, 0.0, 0.02), (0.04, 0.04, 0.04)).add_block((0.40, 0.04, 0.02),
                                                                                      (0.04, 0.04, 0.04))
    depth, _ = sc.render(CAM)
    boxes = Detector().detect(depth, CAM, CAMERA_POSE)
    assert len(boxes) == 1 and all(boxes[0].contains(c) for c in sc.centers())


def test_a_neighbour_inside_an_objects_bounds_is_not_part_of_its_box():
    """A tall block in the empty corner of an L-shaped object, clear of it: the L's box is its own points'
    (its bounds, a voxel wider, once took in the block's points up to a voxel above the L's top)."""
    sc = SyntheticScene().add_block((0.48, 0.025, 0.035), (0.04, 0.04, 0.07))
    sc.objects.append((np.array([0.40, -0.06, 0.0]), np.array([0.52, 0.06, 0.03])))
    sc.parts += [(np.array([0.40, -0.06, 0.0]), np.array([0.52, -0.03, 0.03])),    # the L's two bars
                 (np.array([0.40, -0.06, 0.0]), np.array([0.43, 0.06, 0.03]))]
    depth, _ = sc.render(CAM)
    boxes = Detector().detect(depth, CAM, CAMERA_POSE)
    assert len(boxes) == 2
    block, ell = sorted(boxes, key=lambda b: -b.extents[2])
    assert block.extents[2] == pytest.approx(0.07, abs=0.003)
    assert ell.extents[2] == pytest.approx(0.03, abs=3e-4)       # exact surfaces: no point of the block
    assert np.allclose(ell.extents[:2], [0.12, 0.12], atol=0.008), ell.extents


def test_arm_points_are_removed_by_boxes_or_a_mask():
    sc = standard_scene()
    arm = (np.array([0.38, 0.24, 0.0]), np.array([0.44, 0.30, 0.30]))  # a link reaching down to the table
    sc.objects.append(arm)
    sc.parts.append(arm)
    depth, ids = sc.render(CAM)
    n = len(standard_scene().objects)
    assert len(Detector().detect(depth, CAM, CAMERA_POSE)) == n + 1
    margin = np.array([0.01, 0.01, 0.01])
    boxes = Detector().detect(depth, CAM, CAMERA_POSE, exclude_boxes=[(arm[0] - margin, arm[1] + margin)])
    assert len(boxes) == n
    boxes = Detector().detect(depth, CAM, CAMERA_POSE, exclude_mask=ids == n)
    assert len(boxes) == n
    with pytest.raises(DetectionError, match="exclude_mask"):
        Detector().detect(depth, CAM, CAMERA_POSE, exclude_mask=np.zeros((2, 2), bool))


def test_tracker_keeps_ids():
    def box(x, y):
        return Box(np.array([x, y, 0.02]), np.full(3, 0.04), 100, True)

    tracker = BoxTracker(max_distance=0.05)
    assert tracker.update([box(0.3, 0.0), box(0.5, 0.1)])[0] == [0, 1]
    assert tracker.update([box(0.51, 0.1), box(0.3, 0.01)])[0] == [1, 0]        # reordered, moved a little
    assert tracker.update([box(0.3, 0.0)])[0] == [0]                              # one hidden
    assert tracker.update([box(0.5, 0.1), box(0.3, 0.0), box(0.2, -0.2)])[0] == [1, 0, 2]
    tracker.reset()
    assert tracker.update([box(0.5, 0.1)])[0] == [0]


def test_a_block_hidden_behind_the_arm_is_remembered_until_its_place_is_seen():
    detector, tracker = Detector(), BoxTracker()

    def frame(scene, exclude=()):
        depth, _ = scene.render(CAM)
        boxes = detector.detect(depth, CAM, CAMERA_POSE, exclude_boxes=exclude)
        ids, boxes = tracker.update(boxes, lambda b: hidden(b, depth, CAM, CAMERA_POSE, exclude))
        return boxes, ids

    block = standard_scene().centers()[0]
    boxes, ids = frame(standard_scene())
    block_id = ids[int(np.argmin([np.linalg.norm(b.center - block) for b in boxes]))]
    sc = occluded(standard_scene())
    boxes, ids = frame(sc)
    assert len(boxes) == 4 and min(np.linalg.norm(b.center - block) for b in boxes) > 0.05   # not seen
    assert list(tracker.remembered) == [block_id]
    assert np.linalg.norm(tracker.remembered[block_id].center - block) < 0.004

    # Seen again: a box of this frame, the same id, no longer a memory.
    boxes, ids = frame(standard_scene())
    assert block_id in ids and tracker.remembered == {}

    # Taken away while hidden, then its place seen: forgotten.
    frame(sc)
    assert list(tracker.remembered) == [block_id]
    gone = standard_scene()
    del gone.parts[0], gone.objects[0]
    frame(gone)
    assert tracker.remembered == {}

    # Inside the arm's link boxes (the gripper closed on it): not remembered, though hidden.
    frame(standard_scene())
    grasp = (block - 0.03, block + 0.03)
    depth, _ = sc.render(CAM)
    remembered = hidden(Box(block, np.full(3, 0.04), 100, True), depth, CAM, CAMERA_POSE)
    assert remembered and not hidden(Box(block, np.full(3, 0.04), 100, True), depth, CAM, CAMERA_POSE, [grasp])
    frame(sc, [grasp])
    assert tracker.remembered == {}

    # Without the depth check (the tracker alone), nothing is remembered.
    plain = BoxTracker()
    plain.update(detector.detect(standard_scene().render(CAM)[0], CAM, CAMERA_POSE))
    plain.update(detector.detect(sc.render(CAM)[0], CAM, CAMERA_POSE))
    assert plain.remembered == {}


def test_a_remembered_box_overlapped_by_a_box_seen_is_dropped():
    def box(x, y):
        return Box(np.array([x, y, 0.02]), np.full(3, 0.04), 100, True)

    tracker = BoxTracker(max_distance=0.01)
    tracker.update([box(0.3, 0.0), box(0.5, 0.1)], lambda b: True)
    assert tracker.update([box(0.5, 0.1)], lambda b: True)[0] == [1] and list(tracker.remembered) == [0]
    tracker.update([box(0.5, 0.1), box(0.315, 0.0)], lambda b: True)    # moved 1.5 cm: a new id over it
    assert tracker.remembered == {}


def test_registry():
    assert make_mask_source("geometric").name == "geometric"
    with pytest.raises(ValueError, match="unknown mask source"):
        make_mask_source("sam2")


def test_fastsam_missing_weights_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        make_mask_source("fastsam", weights=tmp_path / "FastSAM-s.pt")


class GivenMasks(FastSamSource):
    """FastSAM's segment path with the renderer's exact masks instead of the network's."""

    def __init__(self, masks):
        self.given = masks

    def masks(self, rgb):
        return self.given


def test_masks_to_boxes_keep_main_cluster_and_suppress_duplicates(scene):
    sc, depth, ids = scene
    n = len(sc.objects)
    masks = [ids == k for k in range(n)]
    masks.append(ids >= -1)                                    # a mask of the whole table, as FastSAM gives
    masks.append((ids == 0) & (np.arange(CAM.width)[None] % 2 == 0))  # a part of an object
    bleed = (ids == 1).copy()
    bleed[np.roll(ids == 1, 6, axis=1)] = True                 # a mask bleeding onto the table behind
    masks[1] = bleed
    boxes = Detector(source=GivenMasks(np.array(masks))).detect(depth, CAM, CAMERA_POSE, rgb=colour(ids))
    recall, errors, phantoms = match(boxes, sc)
    assert recall == 1.0 and phantoms == 0 and np.max(errors) < 0.004


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the test tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_fastsam_random_weights_run_through_the_real_path(tmp_path, scene, no_network, monkeypatch):
    from skipvla_ros.bench.detector import random_fastsam_weights

    monkeypatch.setenv("YOLO_CONFIG_DIR", str(tmp_path))
    weights = random_fastsam_weights(tmp_path / "random-fastsam.pt", scale="n")
    source = make_mask_source("fastsam", weights=weights, imgsz=320, conf=0.0, max_det=8)  # random scores: low
    sc, depth, ids = scene
    rgb = colour(ids)
    masks = source.masks(rgb)
    assert masks.dtype == bool and masks.shape == (8, CAM.height, CAM.width)
    boxes = Detector(source=source).detect(depth, CAM, CAMERA_POSE, rgb=rgb)
    assert all(isinstance(b, Box) and np.all(b.extents > 0) for b in boxes)  # whatever random masks give
    with pytest.raises(DetectionError, match="rgb8"):
        Detector(source=source).detect(depth, CAM, CAMERA_POSE)


def test_arm_boxes_cover_the_links_at_the_joint_state():
    from skipvla_ros.core.arm_boxes import ArmBoxes
    from skipvla_ros.core.kinematics import Kinematics

    q = {"joint1": 0.3, "joint2": 1.0, "joint3": 1.0, "joint4": -np.pi / 2, "joint5": 0.0, "joint6": -np.pi / 2,
         "gripper": 0.05}
    boxes = ArmBoxes().at(q, margin=0.0)
    tcp, _ = Kinematics().fk([q[f"joint{i}"] for i in range(1, 7)])
    assert len(boxes) >= 7 and all(np.all(hi > lo) for lo, hi in boxes)
    assert any(np.all((tcp >= lo) & (tcp <= hi)) for lo, hi in boxes)
    assert not any(np.all((tcp + [0, 0, -0.1] >= lo) & (tcp + [0, 0, -0.1] <= hi)) for lo, hi in boxes)


def _side_angle(a: float, b: float) -> float:
    """Angle [rad] between two yaws of a rectangle's sides (they repeat every pi/2)."""
    return abs((a - b + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def test_footprint_yaw_and_sides_of_a_turned_rectangle():
    from skipvla_ros.core.detection import footprint_sides, footprint_yaw

    rng = np.random.default_rng(0)
    for yaw in (-0.7, -0.2, 0.0, 0.35, 0.78, 1.3):
        xy = rng.uniform([-0.06, -0.02], [0.06, 0.02], (400, 2))         # a 12 x 4 cm footprint
        c, s = np.cos(yaw), np.sin(yaw)
        pts = np.column_stack([xy @ np.array([[c, s], [-s, c]]) + [0.3, 0.1], rng.uniform(0, 0.04, 400)])
        got = footprint_yaw(pts)
        assert -np.pi / 4 <= got < np.pi / 4
        assert _side_angle(got, yaw) < np.radians(2.0)
        along_12cm = abs(np.cos(got - yaw)) > 0.5                        # the long side along the yaw found
        sides = footprint_sides(pts, got)
        assert np.allclose(sides, [0.12, 0.04] if along_12cm else [0.04, 0.12], atol=0.004), (yaw, sides)


def test_box_markers_carry_the_footprint_and_older_ones_read_as_unknown():
    from skipvla_ros import conversions

    turned = Box(np.array([0.3, 0.1, 0.02]), np.array([0.054, 0.059, 0.04]), 100, True, 0.7 - np.pi / 2,
                 np.array([0.02, 0.06]))
    msg = conversions.box_markers([turned, Box(np.array([0.5, 0.0, 0.02]), np.full(3, 0.04), 100, True)],
                                  [3, 4], conversions.to_time(1.0), "base")
    footprints = conversions.box_footprints_from_markers(msg)
    assert footprints[3][0] == pytest.approx(0.7 - np.pi / 2) and np.allclose(footprints[3][1], [0.02, 0.06])
    assert footprints[4][1] is None                                       # sides unknown
    arrow = next(m for m in msg.markers if m.ns == conversions.BOX_YAW_NS and m.id == 3)
    arrow.scale.x, arrow.scale.y = 0.027, 0.004                           # as published before the sides
    assert conversions.box_footprints_from_markers(msg)[3][1] is None


def test_stand_in_objects_yaw_from_their_depth():
    """The blocks and the tray of stand-in layouts (yaws drawn at random): each box's footprint yaw is
    within 4 deg of its object's (modulo the quarter turn a square's sides repeat by)."""
    from scipy.spatial.transform import Rotation

    from skipvla_ros.core.detection import DetectorConfig
    from skipvla_ros.standins.yam_sim import YamSim

    sim = YamSim("multi", seed=0)
    try:
        camera_model = CameraModel(640, 480, *sim.intrinsics(640, 480))
        detector = Detector(make_mask_source("geometric"), DetectorConfig(stride=2))
        checked = 0
        for seed in range(3):
            sim.reset(seed)
            _, depth = sim.render_workspace(640, 480)
            boxes = detector.detect(depth, camera_model, sim.workspace_extrinsics())
            for obj in sim.objects():
                near = [b for b in boxes if np.linalg.norm(b.center[:2] - obj.position[:2]) < 0.02]
                assert len(near) == 1, (seed, obj.name)
                yaw = Rotation.from_quat(obj.quat_xyzw).as_euler("xyz")[2]
                assert _side_angle(near[0].yaw, yaw) < np.radians(4.0), (seed, obj.name, near[0].yaw, yaw)
                checked += 1
        assert checked == 12
    finally:
        sim.close()


def test_a_towers_top_hidden_behind_the_arm_is_kept_until_its_place_is_seen():
    """`stack` seed 2013 (stand-in): the tower (red, green on it) at [0.288, 0.231], the arm grasping blue 14 cm
    in front of it. From the workspace camera the arm hides green's top face, and the tower's box came out 3 cm
    lower: the planner's carry swept blue into green. Its last top is kept while the frame does not see past it;
    lowered once green is gone and its place seen; not kept when green is in the gripper (inside the arm)."""
    from skipvla_ros.core import robot_model
    from skipvla_ros.core.arm_boxes import ArmBoxes
    from skipvla_ros.core.kinematics import Kinematics
    from skipvla_ros.standins.yam_sim import YamSim

    sim, kin, arm, tracker = YamSim("stack", seed=2013), Kinematics(), ArmBoxes(), BoxTracker()
    camera, detector = CameraModel(640, 480, *sim.intrinsics(640, 480)), Detector()
    T = sim.workspace_extrinsics()
    tower = np.array([0.288, 0.231])

    def top(tcp, green=(*tower, 0.0645), opening=0.06, tracked=True) -> float:
        """The tower's box top [m] in a frame with the TCP at ``tcp`` (top-down), green at ``green``."""
        sim.set_arm_target(kin.ik_top_down(tcp, 0.0)[0])
        sim.set_gripper_target(opening)
        for _ in range(30):                        # the blocks held in place while the arm gets there
            sim.set_object_pose("red_block", [*tower, 0.0215])
            sim.set_object_pose("green_block", green)
            sim.set_object_pose("blue_block", [0.286, 0.092, 0.0215])
            sim.step(8)
        _, depth = sim.render_workspace(camera.width, camera.height)
        exclude = arm.at(dict(zip(robot_model.ALL_JOINTS, sim.joint_positions())))
        boxes = detector.detect(depth, camera, T, exclude_boxes=exclude)
        if tracked:
            _, boxes = tracker.update(boxes, lambda b: hidden(b, depth, camera, T, exclude))
        b = next(b for b in boxes if np.linalg.norm(b.center[:2] - tower) < 0.03)
        return float(b.center[2] + b.extents[2] / 2)

    try:
        hover, grasp = [0.286, 0.092, 0.13], [0.286, 0.092, 0.03]
        full = top(hover)
        assert full > 0.075                                      # two blocks of 4.3 cm
        assert top(grasp, tracked=False) < full - 0.02           # the case: seen alone, a block lower
        assert top(grasp) == pytest.approx(full, abs=0.002)      # kept, frame after frame
        assert top(grasp) == pytest.approx(full, abs=0.002) and list(tracker.raised.values()) == [
            pytest.approx(full, abs=0.002)]
        assert top(hover, green=(0.5, 0.3, 0.0215)) < 0.05 and not tracker.raised   # green gone, its place seen
        tracker.reset()
        assert top(hover) > 0.075
        assert top([*tower, 0.10], green=(*tower, 0.0965), opening=0.04) < 0.05   # green lifted in the gripper
    finally:
        arm.close()
        kin.close()
        sim.close()
