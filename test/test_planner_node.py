"""Topic level: the ``planner`` node as a process; the test plays the arm (joint states), the detector (boxes)
and the VLA (a latent for each features-only request), with an untrained scorer saved to a folder."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.duration import Duration
from sensor_msgs.msg import JointState
from std_msgs.msg import Float32MultiArray, Header, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.detection import Box
from skipvla_ros.core.kinematics import Kinematics, top_down_quat
from skipvla_ros.core.scorer import ScorerConfig, TargetScorer
from skipvla_ros.standins.yam_sim import HOME_Q

TOKENS = np.random.default_rng(0).normal(size=(8, 16)).astype(np.float32)
SLOW_S = 0.8      # the test's VLA and detector answer requests of id "slow-..." this late
STATE = np.array(list(HOME_Q) + [robot_model.GRIPPER_MAX_OPENING])


@pytest.fixture(scope="module")
def planner_graph(module_graph, tmp_path_factory):
    folder = tmp_path_factory.mktemp("scorer")
    scorer = TargetScorer(ScorerConfig(token_dim=16, num_tokens=8))
    scorer.save(folder, extra={"token_layout": "trained0layout"})
    module_graph.start("planner", params={"scorer_path": str(folder)})
    with module_graph.client() as ros:
        now_ns = lambda: ros.now().nanoseconds  # noqa: E731
        latent_pub = ros.publisher(topics.VLA_LATENT, Float32MultiArray, qos="events")
        vla_status_pub = ros.publisher(topics.VLA_STATUS, DiagnosticStatus, qos="events")
        features = []

        def later(msg: Header, publish):       # requests of id "slow-...": answered SLOW_S after they arrive
            if not msg.frame_id.startswith("slow-"):
                publish()
                return

            def then():                         # the arm's joint states went on meanwhile
                pubs["joints"].publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, STATE, np.zeros(7),
                                                                   ros.now().to_msg()))
                publish()

            threading.Timer(SLOW_S, then).start()

        def answer(msg: Header):                # the test as the VLA: a latent per features-only request
            features.append(msg)
            if msg.frame_id.startswith("vla-fails"):
                vla_status_pub.publish(DiagnosticStatus(level=DiagnosticStatus.ERROR, name="vla: request",
                                                        message="no wrist image", hardware_id=msg.frame_id))
            else:
                layout = "other0layout" if msg.frame_id.startswith("other-layout") else "trained0layout"
                later(msg, lambda: latent_pub.publish(conversions.latent_msg(TOKENS, msg.frame_id, now_ns(), layout)))

        ros.node.create_subscription(Header, topics.VLA_FEATURES_REQUEST, answer, topics.qos("events"))
        detector = {"asked": [], "reply": None, "task": ros.publisher(topics.TASK, String, qos="latched")}

        def answer_boxes(msg: Header):          # the test as the detector: ``reply`` (boxes) of a frame taken then
            detector["asked"].append(msg)
            reply = detector["reply"]
            if reply is not None:
                later(msg, lambda: pubs["boxes"].publish(conversions.box_markers(reply, [7] * len(reply),
                                                                                 ros.now().to_msg(), "base")))

        ros.node.create_subscription(Header, topics.BOXES_REQUEST, answer_boxes, topics.qos("events"))
        pubs = {"request": ros.publisher(topics.PLANNER_REQUEST, JointState, qos="events"),
                "joints": ros.publisher(topics.JOINT_STATES, JointState, qos="state"),
                "boxes": ros.publisher(topics.BOXES, MarkerArray, qos="latched")}
        inbox = {"status": ros.subscribe(topics.PLANNER_STATUS, DiagnosticStatus, qos="events"),
                 "trajectory": ros.subscribe(topics.PLANNER_TRAJECTORY, JointTrajectory, qos="events"),
                 "pose": ros.subscribe(topics.TARGET_POSE, PoseStamped, qos="events"),
                 "box": ros.subscribe(topics.TARGET_BOX, Marker, qos="events")}
        ros.wait_for_subscribers(pubs["request"], timeout=60)
        ros.wait_for_subscribers(latent_pub, timeout=10)
        ros.wait_for_subscribers(vla_status_pub, timeout=10)

        def request(request_id, boxes, ids, burst=(), boxes_before_s=0.0, state=STATE, state_before_s=0.0):
            """``burst``: ids of requests published just before this one, at once; ``boxes_before_s``: the boxes'
            frame taken this long before the request's stamp; ``state``: the joint state, stamped
            ``state_before_s`` before the request."""
            now = ros.now()
            stamp = now.to_msg()
            boxes_stamp = (now - Duration(nanoseconds=int(boxes_before_s * 1e9))).to_msg()
            state_stamp = (now - Duration(nanoseconds=int(state_before_s * 1e9))).to_msg()
            pubs["boxes"].publish(conversions.box_markers(boxes, ids, boxes_stamp, "base"))
            pubs["joints"].publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, state, np.zeros(7),
                                                               state_stamp))
            time.sleep(0.2)                     # delivered before the request
            for earlier in burst:
                pubs["request"].publish(JointState(header=Header(stamp=stamp, frame_id=earlier)))
            pubs["request"].publish(JointState(header=Header(stamp=stamp, frame_id=request_id)))
            status = inbox["status"].wait(lambda m: m.name == request_id, timeout=20)
            return status, {kv.key: kv.value for kv in status.values}

        yield request, inbox, scorer, features, (latent_pub, now_ns, vla_status_pub), detector


def box(center, extents=(0.04, 0.04, 0.04)):
    return Box(np.array(center, float), np.array(extents, float), 100, True)


def test_a_request_gives_a_trajectory_with_its_id_and_a_success_status(planner_graph):
    request, inbox, scorer, features, *_ = planner_graph
    boxes = [box([0.30, -0.15, 0.02]), box([np.nan, 0.0, 0.02]), box([0.28, 0.12, 0.025], (0.16, 0.16, 0.05))]
    status, values = request("plan-1", boxes, [4, 5, 6])
    assert values["result"] == "success", status.message
    assert status.level == DiagnosticStatus.OK and "dropped boxes [5]" in status.message
    assert "plan-1/features" in [m.frame_id for m in features]
    for key in ("boxes_ms", "latent_ms", "inputs_ms", "scorer_ms", "goal_ik_ms", "plan_ms", "validate_ms", "pipeline_ms", "total_ms"):
        assert float(values[key]) >= 0.0
    # the scorer chose the target (NaN box dropped before it scored)
    kept = np.array([[*b.center, *b.extents] for b in (boxes[0], boxes[2])])
    index, scores = scorer.select(kept, TOKENS, STATE)
    assert values["target_box_id"] == str([4, 6][index])
    assert np.allclose([float(s) for s in values["scores"].split()], scores, atol=1e-3)
    assert values["scored_box_ids"] == "4 6"         # the dropped box has no score
    assert float(values["target_score"]) == pytest.approx(scores[index], abs=1e-3)
    marker = inbox["box"].wait(timeout=5)
    assert np.allclose([marker.pose.position.x, marker.pose.position.y], kept[index, :2])
    traj = inbox["trajectory"].wait(lambda m: m.header.frame_id == "plan-1", timeout=5)
    assert list(traj.joint_names) == list(robot_model.ARM_JOINTS)
    times, positions, velocities = conversions.trajectory_arrays(traj)
    assert times[0] > 0 and np.all(np.diff(times) > 0) and velocities is not None
    assert np.allclose(velocities[-1], 0.0, atol=1e-6)
    pose = inbox["pose"].wait(timeout=5)
    assert pose.header.frame_id == "base"
    hover = np.array([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z])
    assert hover[2] == pytest.approx(kept[index, 2] + kept[index, 5] / 2 + 0.08)
    kin = Kinematics()
    assert np.linalg.norm(kin.fk(positions[-1])[0] - hover) < 2e-3
    kin.close()


def test_a_failing_request_gives_a_failure_status(planner_graph):
    request, inbox, *_ = planner_graph
    status, values = request("plan-far", [box([1.5, 0.0, 0.02])], [1])
    assert values["result"] == "ik_failure" and status.level == DiagnosticStatus.WARN
    assert "unreachable" in status.message
    status, values = request("plan-none", [box([np.nan, 0.0, 0.02])], [2])
    assert values["result"] == "no_target" and "no boxes" in status.message
    with pytest.raises(TimeoutError):
        inbox["trajectory"].wait(lambda m: m.header.frame_id in ("plan-far", "plan-none"), timeout=0.5)


def test_a_joint_state_stamped_long_ago_is_no_start(planner_graph):
    """A driver that stalls and sends its last state again: received now, stamped a second ago (over
    joint_state_max_age_s, 0.5 s): no plan from it, with the reason; a state stamped now is."""
    request, inbox, *_ = planner_graph
    status, values = request("plan-old-state", [box([0.30, -0.15, 0.02])], [1], state_before_s=1.0)
    assert values["result"] == "invalid_start" and "by its stamp" in status.message, status.message
    status, values = request("plan-new-state", [box([0.30, -0.15, 0.02])], [1])
    assert values["result"] == "success", status.message


def test_a_burst_of_requests_serves_the_newest_and_answers_each_older_one_at_once(planner_graph):
    request, inbox, *_ = planner_graph
    burst = [f"burst-{k}" for k in range(1, 6)]
    status, values = request("burst-6", [box([0.30, -0.15, 0.02])], [1], burst=burst)
    assert values["result"] == "success", status.message
    answered = {m.name: {kv.key: kv.value for kv in m.values} for m in inbox["status"].messages
                if m.name.startswith("burst-")}
    assert set(answered) == {*burst, "burst-6"}
    superseded = [i for i in burst if answered[i]["result"] == "superseded"]
    assert len(superseded) >= 3, answered     # the first may be in service already when the rest arrive
    assert inbox["trajectory"].wait(lambda m: m.header.frame_id == "burst-6", timeout=5)


def test_a_vla_error_on_the_features_request_fails_the_request_at_once_with_its_reason(planner_graph):
    request, *_ = planner_graph
    status, values = request("vla-fails-1", [box([0.30, -0.15, 0.02])], [1])
    assert values["result"] == "no_target" and "no wrist image" in status.message, status.message
    assert float(values["total_ms"]) < 2000.0          # not the latent_wait_s timeout (3 s)


def test_tokens_of_another_layout_than_the_scorers_fail_the_request_at_once_with_the_reason(planner_graph):
    """Two cameras swapped in the vla node's feature_map, say: the latent is the same size, its meaning not."""
    request, *_ = planner_graph
    status, values = request("other-layout-1", [box([0.30, -0.15, 0.02])], [1])
    assert values["result"] == "no_target" and "token layout other0layout" in status.message, status.message
    assert float(values["total_ms"]) < 2000.0


def test_an_answer_kept_from_a_restarted_arbiters_request_of_the_same_id_is_not_this_ones(planner_graph):
    """A restarted arbiter numbers its requests from 1 again while this node lives on: the VLA's error for the
    last arbiter's request of the same id is not an answer to this one (in a benchmark run, the height mode's
    first plan failed so with the error of the skipvla mode's first)."""
    request, _, _, features, (_, _, vla_status_pub), _ = planner_graph
    vla_status_pub.publish(DiagnosticStatus(level=DiagnosticStatus.ERROR, name="vla: request",
                                            message="no task", hardware_id="plan-again/features"))
    time.sleep(0.2)
    status, values = request("plan-again", [box([0.30, -0.15, 0.02])], [1])
    assert values["result"] == "success", status.message
    assert "plan-again/features" in [m.frame_id for m in features]


def test_a_latent_from_before_the_request_stamp_is_refreshed(planner_graph):
    """The arbiter stamps a request with the switch (a gripper event): tokens of the scene before it belong to
    the segment before it, so a latent of an older observation is not used however fresh, and the features
    request asks the VLA for an observation at or after the stamp."""
    request, _, _, features, (latent_pub, now_ns, _), _ = planner_graph
    before = now_ns()
    latent_pub.publish(conversions.latent_msg(TOKENS, "chunk-before-the-switch", before))   # 0.2 s old at planning
    status, values = request("after-switch", [box([0.30, -0.15, 0.02])], [1])
    assert values["result"] == "success", status.message
    asked = [m for m in features if m.frame_id == "after-switch/features"]
    assert asked and conversions.time_ns(asked[0].stamp) > before


def test_boxes_of_a_frame_before_the_request_stamp_are_refreshed(planner_graph):
    """The boxes of a frame before the switch show the scene before it: at an episode's start the last layout,
    whose boxes the scorer picked in the graph (8 first targets of 20 `single` episodes). The planner asks the
    detector for a frame at or after the request's stamp and plans on its reply; with none, no_target, not
    the old boxes."""
    request, _, _, _, _, detector = planner_graph
    old, new = box([0.30, -0.15, 0.02]), box([0.25, 0.10, 0.02])
    detector["reply"] = [new]
    status, values = request("new-layout", [old], [1], boxes_before_s=0.3)
    assert values["result"] == "success", status.message
    assert values["target_box_id"] == "7" and np.allclose([float(v) for v in values["target_box"].split()[:3]],
                                                          new.center, atol=1e-4)
    asked = [m for m in detector["asked"] if m.frame_id == "new-layout"]
    assert len(asked) == 1
    # asked for before the latent, answered while the VLA computes it: both SLOW_S, not one after the other
    status, values = request("slow-new-layout", [old], [1], boxes_before_s=0.3)
    assert values["result"] == "success", status.message
    assert SLOW_S * 1e3 < float(values["inputs_ms"]) < SLOW_S * 1.6e3, values
    detector["reply"] = None
    status, values = request("no-new-boxes", [old], [1], boxes_before_s=0.3)
    assert values["result"] == "no_target" and "of a frame at or after the request" in status.message, status.message
    assert "0.30 s before it" in status.message
    assert [m for m in detector["asked"] if m.frame_id == "no-new-boxes"]


def test_a_carry_holds_the_box_the_last_transit_went_to_within_the_episode(planner_graph):
    """The detector cuts the part of a tall block between the fingers out and leaves the part below: the
    planner holds the block whole as the box its last transit went to (planning.load_scene), until a new task."""
    request, _, _, _, _, detector = planner_graph
    ros_task = detector["task"]
    ros_task.publish(String(data="put the tall block in the box"))
    time.sleep(0.3)
    tall = box([0.30, -0.15, 0.06], (0.04, 0.04, 0.12))
    status, values = request("to-tall", [tall], [3])
    assert values["result"] == "success", status.message
    kin = Kinematics()
    q = kin.ik([0.30, -0.15, 0.11], top_down_quat(0.0), seeds=[np.array(HOME_Q)])
    kin.close()
    closed = np.append(q, 0.04)
    cut = 0.11 - robot_model.FINGERTIP_LENGTH - 0.02
    part = box([0.30, -0.15, cut / 2], (0.04, 0.04, cut))

    def held_whole(status) -> bool:
        return "held: the box the last transit went to" in status.message or "is the one held" in status.message

    status, _ = request("carry-tall", [part], [4], state=closed)
    assert held_whole(status), status.message
    ros_task.publish(String(data="a new episode"))
    time.sleep(0.3)
    status, _ = request("carry-after-a-new-task", [part], [4], state=closed)
    assert not held_whole(status), status.message
