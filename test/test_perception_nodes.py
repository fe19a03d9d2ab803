"""Topic level: ``camera_bridge`` and ``box_detector`` as node processes, fed synthetic frames from the test."""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header, String
from synthetic_scene import CAMERA_POSE, camera, occluded, standard_scene
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.standins.yam_sim import HOME_Q


def diag_values(inbox, name, key, predicate, timeout=5.0):
    """Wait for a /diagnostics status ``name`` whose value ``key`` satisfies ``predicate``."""
    def ok(msg):
        for s in msg.status:
            if s.name == name:
                values = {kv.key: kv.value for kv in s.values}
                return key in values and predicate(values[key])
        return False
    msg = inbox.wait(ok, timeout=timeout)
    return {kv.key: kv.value for s in msg.status if s.name == name for kv in s.values}


def info(width, height, stamp, frame="cam"):
    return conversions.camera_info_msg(width, height, 300.0, 300.0, width / 2, height / 2, stamp, frame)


class Driver:
    """The test as a camera driver on the driver topics."""

    def __init__(self, ros):
        self.pubs = {t: ros.publisher(t, m, qos="sensor") for t, m in [
            (topics.WORKSPACE_COLOR, Image), (topics.WORKSPACE_COLOR_INFO, CameraInfo),
            (topics.WORKSPACE_DEPTH, Image), (topics.WORKSPACE_DEPTH_INFO, CameraInfo),
            (topics.WRIST_COLOR, Image), (topics.WRIST_COLOR_INFO, CameraInfo)]}
        for pub in self.pubs.values():
            ros.wait_for_subscribers(pub)

    def frame(self, t, rgb, depth, wrist, depth_encoding="16UC1", skew=(0.0, 0.003, -0.002), depth_info=None):
        h, w = rgb.shape[:2]
        s_rgb, s_depth, s_wrist = (conversions.to_time(t + d) for d in skew)
        self.pubs[topics.WORKSPACE_COLOR_INFO].publish(info(w, h, s_rgb))
        self.pubs[topics.WORKSPACE_DEPTH_INFO].publish(depth_info or info(w, h, s_depth))
        self.pubs[topics.WRIST_COLOR_INFO].publish(info(wrist.shape[1], wrist.shape[0], s_wrist))
        time.sleep(0.02)
        self.pubs[topics.WORKSPACE_COLOR].publish(conversions.image_to_msg(rgb, "rgb8", s_rgb, "cam"))
        time.sleep(0.01)
        self.pubs[topics.WORKSPACE_DEPTH].publish(conversions.image_to_msg(depth, depth_encoding, s_depth, "cam"))
        time.sleep(0.01)
        self.pubs[topics.WRIST_COLOR].publish(conversions.image_to_msg(wrist, "bgr8", s_wrist, "wrist"))
        time.sleep(0.05)


def test_camera_bridge_pairs_converts_and_rejects(graph):
    graph.start("camera_bridge", params={"max_skew_s": 0.01})
    with graph.client("test_camera_bridge") as ros:
        out = {t: ros.subscribe(t, m, qos="sensor") for t, m in [
            (topics.OBS_WORKSPACE_RGB, Image), (topics.OBS_WORKSPACE_DEPTH, Image),
            (topics.OBS_WORKSPACE_INFO, CameraInfo), (topics.OBS_WRIST_RGB, Image)]}
        diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events")
        driver = Driver(ros)
        rng = np.random.default_rng(0)
        rgb = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        wrist = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
        depth_mm = rng.integers(300, 1500, (48, 64)).astype(np.uint16)
        depth_mm[0, :5] = 0
        t0 = 100.0
        for k in range(3):
            driver.frame(t0 + 0.2 * k, rgb, depth_mm, wrist)
        got = {t: inbox.wait(timeout=5) for t, inbox in out.items()}
        stamps = {conversions.from_time(m.header.stamp) for m in got.values()}
        assert len(stamps) == 1 and min(abs(s - (t0 + 0.2 * k)) for s in stamps for k in range(3)) < 1e-6
        depth = conversions.msg_to_image(got[topics.OBS_WORKSPACE_DEPTH], "32FC1")
        assert np.all(np.isnan(depth[0, :5]))
        np.testing.assert_allclose(depth[1:], depth_mm[1:] / 1000.0, rtol=1e-6)
        np.testing.assert_array_equal(conversions.msg_to_image(got[topics.OBS_WRIST_RGB], "rgb8"), wrist[..., ::-1])
        np.testing.assert_array_equal(conversions.msg_to_image(got[topics.OBS_WORKSPACE_RGB], "rgb8"), rgb)

        # 32FC1 metres pass through.
        driver.frame(t0 + 1.0, rgb, depth_mm / 1000.0, wrist, depth_encoding="32FC1")
        m = out[topics.OBS_WORKSPACE_DEPTH].wait(lambda m: abs(conversions.from_time(m.header.stamp) - t0 - 1.0) < 1e-6,
                                                 timeout=5)
        np.testing.assert_allclose(conversions.msg_to_image(m, "32FC1")[1:], depth_mm[1:] / 1000.0, rtol=1e-6)

        # Bad frames: a depth whose camera_info says another size, an out-of-order frame, a wrong encoding.
        driver.frame(t0 + 1.2, rgb, depth_mm, wrist, depth_info=info(32, 24, conversions.to_time(t0 + 1.2)))
        driver.frame(t0 + 0.5, rgb, depth_mm, wrist)
        driver.pubs[topics.WORKSPACE_COLOR].publish(
            conversions.image_to_msg(rgb[..., 0], "mono8", conversions.to_time(t0 + 2.0), "cam"))
        values = diag_values(diag, "camera_bridge", "rejected_encoding", lambda v: int(v) >= 1)
        assert int(values["rejected_size"]) >= 1 and int(values["rejected_out_of_order"]) >= 1
        for inbox in out.values():
            assert not any(abs(conversions.from_time(m.header.stamp) - (t0 + 1.2)) < 0.01 for m in inbox.messages)

        # A frame dropped (unstamped) while a set waits for its wrist image does not reset the pairing.
        t1 = t0 + 3.0
        driver.pubs[topics.WORKSPACE_DEPTH_INFO].publish(info(64, 48, conversions.to_time(t1)))
        time.sleep(0.02)
        driver.pubs[topics.WORKSPACE_COLOR].publish(conversions.image_to_msg(rgb, "rgb8", conversions.to_time(t1), "cam"))
        driver.pubs[topics.WORKSPACE_DEPTH].publish(
            conversions.image_to_msg(depth_mm, "16UC1", conversions.to_time(t1 + 0.003), "cam"))
        time.sleep(0.02)
        driver.pubs[topics.WRIST_COLOR].publish(conversions.image_to_msg(wrist, "bgr8", conversions.to_time(0.0), "wrist"))
        time.sleep(0.02)
        driver.pubs[topics.WRIST_COLOR].publish(
            conversions.image_to_msg(wrist, "bgr8", conversions.to_time(t1 - 0.002), "wrist"))
        out[topics.OBS_WORKSPACE_RGB].wait(lambda m: abs(conversions.from_time(m.header.stamp) - t1) < 1e-6, timeout=5)
        diag_values(diag, "camera_bridge", "rejected_unstamped", lambda v: int(v) >= 1)
        assert graph.crashed() == {}


def extrinsics_params(T):
    return {"camera_translation": [float(v) for v in T[:3, 3]],
            "camera_quaternion": [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat()]}


def test_box_detector_boxes_on_rate_and_request_hidden_and_bad_input(graph):
    cam = camera(320, 240)
    scene = standard_scene()
    depth, _ = scene.render(cam)
    graph.start("box_detector", params={"mask_source": "geometric", "stride": 1, "rate_hz": 0.5,
                                        "joint_state_timeout_s": 10.0,
                                        **extrinsics_params(CAMERA_POSE)})
    with graph.client("test_box_detector") as ros:
        boxes = ros.subscribe(topics.BOXES, MarkerArray, qos="state")
        diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events")
        pubs = {"depth": ros.publisher(topics.OBS_WORKSPACE_DEPTH, Image, qos="sensor"),
                "info": ros.publisher(topics.OBS_WORKSPACE_INFO, CameraInfo, qos="sensor"),
                "js": ros.publisher(topics.JOINT_STATES, JointState),
                "request": ros.publisher(topics.BOXES_REQUEST, Header, qos="events"),
                "task": ros.publisher(topics.TASK, String, qos="latched")}
        for pub in pubs.values():
            ros.wait_for_subscribers(pub)

        def send(frame, t, joints_t=None):
            stamp = conversions.to_time(t)
            pubs["js"].publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, list(HOME_Q) + [0.09], [0.0] * 7,
                                                           conversions.to_time(t if joints_t is None else joints_t)))
            pubs["info"].publish(conversions.camera_info_msg(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy,
                                                             stamp, "cam"))
            time.sleep(0.02)
            pubs["depth"].publish(conversions.image_to_msg(frame, "32FC1", stamp, "cam"))

        send(depth, 10.0)
        msg = boxes.wait(lambda m: len(conversions.boxes_from_markers(m)) > 0, timeout=10)
        found = conversions.boxes_from_markers(msg)
        assert msg.markers[0].header.frame_id == "base"
        assert len(found) == len(scene.objects)
        for _, centre, _ in found:
            assert np.min(np.linalg.norm(scene.centers() - centre, axis=1)) < 0.005
        ids = sorted(i for i, _, _ in found)
        yaws = conversions.box_yaws_from_markers(msg)     # the scene's boxes are axis-aligned
        assert sorted(yaws) == ids and all(abs(y) < np.radians(3) for y in yaws.values()), yaws
        footprints = conversions.box_footprints_from_markers(msg)   # and their footprints' sides their extents
        assert all(np.allclose(footprints[i][1], extents[:2], atol=0.004) for i, _, extents in found), footprints

        # On request, the boxes of a frame at or after its stamp, not at the next 2 s tick: the latest at once
        # where they are; else the first such frame's, detected when it comes (a request before it, or after).
        def stamped(t):
            return lambda m: conversions.from_time(m.markers[0].header.stamp) == t

        time.sleep(0.3)
        tic = time.monotonic()
        pubs["request"].publish(Header(stamp=conversions.to_time(10.0), frame_id="req-1"))
        boxes.wait(stamped(10.0), timeout=1.5, new=True)
        assert time.monotonic() - tic < 1.0
        for t, request_first in ((10.5, True), (10.8, False)):
            boxes.wait(lambda m: True, timeout=3.0, new=True)        # a tick: the next is 2 s away
            tic = time.monotonic()
            if request_first:
                pubs["request"].publish(Header(stamp=conversions.to_time(t), frame_id=f"req-{t}"))
                time.sleep(0.1)
            send(depth, t)
            if not request_first:
                time.sleep(0.1)
                pubs["request"].publish(Header(stamp=conversions.to_time(t), frame_id=f"req-{t}"))
            boxes.wait(stamped(t), timeout=3.0, new=True)
            assert time.monotonic() - tic < 1.2, t

        # Bad input: all-NaN depth is counted and the last boxes stay; the ids stay within the episode.
        send(np.full_like(depth, np.nan), 11.0)
        diag_values(diag, "box_detector", "rejected_detection", lambda v: int(v) >= 1, timeout=8)
        send(depth, 12.0)
        msg = boxes.wait(lambda m: conversions.from_time(m.markers[0].header.stamp) == 12.0, timeout=8)
        assert sorted(i for i, _, _ in conversions.boxes_from_markers(msg)) == ids

        # A block hidden behind something outside the workspace crop (as the arm hides the next block at a
        # release): still published with its last pose, labelled as remembered; once its place is seen, gone.
        block = int(np.argmin([np.linalg.norm(c - scene.centers()[0]) for _, c, _ in found]))
        block_id = found[block][0]
        send(occluded(standard_scene()).render(cam)[0], 13.0)
        msg = boxes.wait(lambda m: conversions.from_time(m.markers[0].header.stamp) == 13.0, timeout=8)
        assert sorted(i for i, _, _ in conversions.boxes_from_markers(msg)) == ids
        labels = {m.id: m.text for m in msg.markers if m.ns == conversions.BOX_LABEL_NS}
        assert [i for i, text in labels.items() if "remembered" in text] == [block_id], labels
        diag_values(diag, "box_detector", "boxes_remembered", lambda v: v == "1", timeout=8)
        empty = standard_scene()
        del empty.parts[0], empty.objects[0]
        send(empty.render(cam)[0], 14.0)
        msg = boxes.wait(lambda m: conversions.from_time(m.markers[0].header.stamp) == 14.0, timeout=8)
        assert sorted(i for i, _, _ in conversions.boxes_from_markers(msg)) == [i for i in ids if i != block_id]
        deadline = time.monotonic() + 5                 # the log has both changes of the memory
        while f"box {block_id} forgotten" not in graph.logs() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert f"box {block_id} not detected, hidden" in graph.logs() and f"box {block_id} forgotten" in graph.logs()

        # A new task (an episode) answers a request from a frame detected after it, even one stamped before: the
        # boxes kept (remembered, hidden, their ids) are of the last layout. Without the block forgotten above
        # the ids have a gap; after the task they start over.
        send(empty.render(cam)[0], 120.0)
        old = conversions.boxes_from_markers(boxes.wait(stamped(120.0), timeout=8))
        assert sorted(i for i, _, _ in old) != list(range(len(old)))
        pubs["task"].publish(String(data="put the red block in the box"))
        time.sleep(0.2)
        tic = time.monotonic()
        pubs["request"].publish(Header(stamp=conversions.to_time(120.0), frame_id="req-new-task"))
        msg = boxes.wait(lambda m: stamped(120.0)(m) and sorted(i for i, _, _ in conversions.boxes_from_markers(m))
                         == list(range(len(old))), timeout=3.0, new=True)
        assert time.monotonic() - tic < 1.2 and len(conversions.boxes_from_markers(msg)) == len(old)

        # The arm is cut out at the joint state of the frame's stamp: none within joint_state_timeout_s of
        # it (here only a much newer one) and the frame is not used.
        send(depth, 100.0, joints_t=130.0)
        diag_values(diag, "box_detector", "rejected_no_joint_state", lambda v: int(v) >= 1, timeout=8)
        assert graph.crashed() == {}


def test_box_detector_without_fastsam_weights_exits_or_falls_back(graph, tmp_path):
    node = graph.start("box_detector", params={"mask_source": "fastsam",
                                               "fastsam_weights": str(tmp_path / "missing.pt")}, wait=False)
    assert node.process.wait(timeout=30) != 0
    assert "not found" in graph.logs()
    graph.start("box_detector", executable="box_detector",
                params={"fallback_to_geometric": True}, timeout=30)
    assert graph.crashed() == {}


def test_sim_yaml_box_detector_extrinsics_agree_with_sim_arm():
    import yaml

    from skipvla_ros import rosenv

    cfg = yaml.safe_load(rosenv.config_path("sim.yaml").read_text())
    arm, det = cfg["sim_arm"]["ros__parameters"], cfg["box_detector"]["ros__parameters"]
    np.testing.assert_allclose(det["camera_translation"], arm["workspace_camera_translation"])
    np.testing.assert_allclose(det["camera_quaternion"], arm["workspace_camera_quaternion"])


def test_sim_camera_bridge_box_detector_find_the_objects(graph):
    """The sim graph's perception chain: sim_arm cameras -> camera_bridge -> box_detector, against /sim/objects."""
    from skipvla_ros.standins.ground_truth import objects_from_markers

    for name in ("sim_arm", "camera_bridge", "box_detector"):
        graph.start(name)
    with graph.client("test_perception_chain") as ros:
        boxes = ros.subscribe(topics.BOXES, MarkerArray, qos="state")
        truth = objects_from_markers(ros.subscribe(topics.SIM_OBJECTS, MarkerArray, qos="latched").wait(timeout=10))
        msg = boxes.wait(lambda m: len(conversions.boxes_from_markers(m)) >= len(truth), timeout=40)
        found = conversions.boxes_from_markers(msg)
        assert len(found) == len(truth)
        for obj in truth:
            assert min(np.linalg.norm(c - obj.position) for _, c, _ in found) < 0.006, obj.name
        assert graph.crashed() == {}
