"""Target labels at gripper events (core/labels.py) on synthetic trajectories with known events."""

import numpy as np
import pytest
from synthetic_scene import CAMERA_POSE, camera, colour, standard_scene

from skipvla_ros.core import labels

OPEN, PREGRASP, HELD, RELEASED = 0.094, 0.075, 0.041, 0.065


def opening_profile(n=120, close_at=30, release_at=80, noise=0.0, seed=0):
    """Open, close onto a 4 cm block over 6 frames from ``close_at``, open to the release width from
    ``release_at``; optional noise on top."""
    g = np.full(n, PREGRASP)
    g[:3] = OPEN
    g[close_at:close_at + 6] = np.linspace(PREGRASP, HELD, 6)
    g[close_at + 6:release_at] = HELD
    g[release_at:release_at + 4] = np.linspace(HELD, RELEASED, 4)
    g[release_at + 4:] = RELEASED
    return g + np.random.default_rng(seed).normal(0, noise, n)


def first_below(g, x):
    return int(np.flatnonzero(g < x)[0])


def test_events_at_the_threshold_crossings():
    g = opening_profile()
    events = labels.gripper_events(g)
    grasp = first_below(g, 0.05)
    release = grasp + int(np.flatnonzero(g[grasp:] > 0.06)[0])
    assert events == [labels.Event(grasp, labels.GRASP), labels.Event(release, labels.RELEASE)]


def test_hysteresis_ignores_noise_around_one_threshold():
    g = opening_profile()
    g[40:70] = 0.05 + np.random.default_rng(1).normal(0, 0.003, 30)   # dithering around close_below
    events = labels.gripper_events(g)
    assert [e.kind for e in events] == [labels.GRASP, labels.RELEASE]


def test_a_release_that_never_opens_wide_enough_is_no_event():
    g = opening_profile()
    g[80:] = 0.055
    assert [e.kind for e in labels.gripper_events(g)] == [labels.GRASP]


def test_bad_opening_is_an_error():
    with pytest.raises(ValueError, match="finite"):
        labels.gripper_events([0.07, np.nan, 0.04])
    with pytest.raises(ValueError, match="close_below"):
        labels.gripper_events([0.07], labels.GripperReading(0.06, 0.05))


SQUEEZE = labels.GripperReading(0.05, 0.06, squeeze_m=0.005, fps=30.0)


def test_an_object_wider_than_close_below_is_a_grasp_once_the_fingers_squeeze_it():
    """A 70 mm object: the action closes the gripper (to 0) at frame 30, the fingers stop on it at 72 mm
    after 3 frames (at rest from frame 33); the action opens to 94 mm at frame 80 (72 mm: above
    open_above). Read as the arbiter reads it: closed once the fingers rested 0.2 s (6 frames) short of the
    set-point, open as the set-point rises above them."""
    n = 120
    setpoint = np.full(n, PREGRASP)
    setpoint[30:80] = 0.0
    setpoint[80:] = OPEN
    g = np.full(n, PREGRASP)
    g[30:34] = np.linspace(PREGRASP, 0.072, 4)
    g[34:80] = 0.072
    g[80:84] = np.linspace(0.072, OPEN, 4)
    g[84:] = OPEN
    assert labels.gripper_events(g, SQUEEZE) == []                 # no set-point: the opening alone
    assert labels.gripper_events(g, labels.GripperReading(), setpoint) == []   # squeeze_m 0: off
    events = labels.gripper_events(g, SQUEEZE, setpoint)
    assert events == [labels.Event(39, labels.GRASP, squeeze=True), labels.Event(80, labels.RELEASE)], events
    # A 40 mm block: the same events as from the opening alone (closed below 50 mm before any squeeze)
    block = opening_profile()
    commanded = np.where((np.arange(len(block)) >= 30) & (np.arange(len(block)) < 80), 0.0, block)
    assert labels.gripper_events(block, SQUEEZE, commanded) == labels.gripper_events(block)
    with pytest.raises(ValueError, match="set-point"):
        labels.gripper_events(g, SQUEEZE, setpoint[:-1])


def synthetic_episode(n=120, close_at=30, release_at=80, seed=0):
    """Three objects (two blocks, a box); the end-effector goes to block 1, then into the box. Each
    frame's boxes come in a random order, with a little noise, and the target block is hidden (under
    the arm) in the last frames before the grasp."""
    rng = np.random.default_rng(seed)
    objects = {"a": np.r_[0.20, 0.15, 0.02, 0.04, 0.04, 0.04], "b": np.r_[0.30, -0.10, 0.02, 0.04, 0.04, 0.04],
               "box": np.r_[0.35, 0.15, 0.025, 0.16, 0.16, 0.05]}
    g = opening_profile(n, close_at, release_at)
    grasp = first_below(g, 0.05)
    release = grasp + int(np.flatnonzero(g[grasp:] > 0.06)[0])
    home = np.array([0.12, 0.0, 0.15])
    grasp_ee = objects["b"][:3] + [0, 0, 0.004]
    place_ee = objects["box"][:3] + [0.035, 0, 0.013]
    ee = np.zeros((n, 3))
    ee[:grasp + 1] = np.linspace(home, grasp_ee, grasp + 1)
    ee[grasp:release + 1] = np.linspace(grasp_ee, place_ee, release - grasp + 1)
    ee[release + 1:] = place_ee + [0, 0, 0.1]
    order, frames = {}, {}
    for f in range(n):
        names = [k for k in objects if not (k == "b" and grasp - 3 <= f < grasp)]
        names = [names[i] for i in rng.permutation(len(names))]
        order[f] = names
        frames[f] = np.array([objects[k] + np.r_[rng.normal(0, 0.002, 3), 0, 0, 0] for k in names])
    return g, ee, order, frames, grasp, release


def test_each_frame_of_a_segment_gets_the_box_nearest_the_event():
    g, ee, order, frames, grasp, release = synthetic_episode()
    asked = []

    def boxes_at(f):
        asked.append(f)
        return frames[f]

    segments = labels.label_episode(g, lambda f: ee[f], boxes_at, margin=0.03)
    assert [(s.start, s.end, s.event.kind) for s in segments] == [(0, grasp, "grasp"), (grasp, release, "release")]
    assert asked == list(range(release))          # frames after the last event belong to no segment
    for seg, name in zip(segments, ("b", "box")):
        assert np.allclose(seg.ee, ee[seg.end])
        for f, t in zip(seg.frames, seg.targets):
            if name == "b" and grasp - 3 <= f < grasp:
                assert t == -1                     # hidden under the arm: no label
            else:
                assert order[f][t] == name, (f, order[f], t)


def test_stride_and_frames_without_boxes():
    g, ee, order, frames, grasp, release = synthetic_episode()
    segments = labels.label_episode(g, lambda f: ee[f], lambda f: None if f == 10 else frames[f], stride=4)
    assert list(segments[0].frames) == list(range(0, grasp, 4))
    assert list(segments[1].frames) == list(range(grasp, release, 4))
    assert -1 not in [t for f, t in zip(segments[0].frames, segments[0].targets) if f < grasp - 3]
    s = labels.label_episode(g, lambda f: ee[f], lambda f: None if f == 12 else frames[f], stride=4)[0]
    assert s.targets[list(s.frames).index(12)] == -1


def test_no_events_no_segments():
    assert labels.label_episode(np.full(50, 0.075), lambda f: np.zeros(3), lambda f: np.zeros((1, 6))) == []


def test_nearest_box_needs_the_point_inside_it():
    boxes = np.array([[0.2, 0.0, 0.02, 0.04, 0.04, 0.04], [0.4, 0.0, 0.025, 0.16, 0.16, 0.05]])
    assert labels.nearest_box(np.array([0.2, 0.0, 0.03]), boxes, 0.01) == 0
    assert labels.nearest_box(np.array([0.45, 0.05, 0.04]), boxes, 0.01) == 1
    assert labels.nearest_box(np.array([0.3, 0.0, 0.02]), boxes, 0.03) == -1   # between them: neither
    assert labels.nearest_box(np.array([0.3, 0.0, 0.02]), np.zeros((0, 6)), 0.03) == -1


def test_box_colours_are_the_objects_own_pixels():
    scene = standard_scene()
    cam = camera(320, 240)
    depth, ids = scene.render(cam, CAMERA_POSE)
    depth[~np.isfinite(depth)] = 0.0
    rgb = colour(ids)
    boxes = np.array([np.r_[(lo + hi) / 2, hi - lo] for lo, hi in scene.objects])
    boxes = np.vstack([boxes, [5.0, 5.0, 0.02, 0.04, 0.04, 0.04]])         # off the image
    got = labels.box_colours(rgb, depth, boxes, cam, CAMERA_POSE, margin=0.002)
    for k in range(len(scene.objects)):
        want = rgb[ids == k].mean(axis=0) / 255.0
        assert np.allclose(got[k], want, atol=0.03), (k, got[k], want)
    assert np.all(np.isnan(got[-1]))
