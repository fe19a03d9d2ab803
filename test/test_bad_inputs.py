"""Topic level: malformed messages on every subscribed topic of the graph's nodes. Each one must be logged and
counted with its reason on /diagnostics (``rejected_<reason>`` of the node's status, the reason text in
``last_rejection``), the node must stay up, and nothing may reach the arm: a monitor on both command topics
checks that every command any node sends is finite and within the limits, and that the arbiter sends nothing
but holds while it is fed bad plans and chunks.

Two graphs, each started once for the module:

- perception: camera_bridge, box_detector, vla (tiny SmolVLA), planner (untrained scorer); the test plays the
  camera driver, the arm's joint states, the VLA's latents and the detector's boxes;
- control: sim_arm and the arbiter; the test plays the planner and the VLA.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, rosenv, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.detection import Box
from skipvla_ros.core.scorer import ScorerConfig, TargetScorer
from skipvla_ros.runner import Graph

ARM, ALL = robot_model.ARM_JOINTS, robot_model.ALL_JOINTS
LIMITS = robot_model.joint_limits()
INJECTED = "bad-input-test"     # frame_id of the commands the test itself sends to sim_arm
W, H = 32, 24                   # the fake camera's size
Q = np.array([0.0, 0.6, 0.6, 0.0, 0.0, 0.0, 0.09])
SIM_ARM = "sim_arm: PyBullet YAM stand-in"


# ---- message builders ----
def image(encoding="rgb8", width=W, height=H, stamp=None, data_bytes=None, channels=3):
    msg = Image(width=width, height=height, encoding=encoding, step=width * channels)
    if stamp is not None:
        msg.header.stamp = stamp
    msg.data = bytes(data_bytes if data_bytes is not None else width * channels * height)
    return msg


def depth16(stamp, data_bytes=None):
    return image("16UC1", stamp=stamp, channels=2, data_bytes=data_bytes)


def info(width=W, height=H, fx=30.0, stamp=None):
    msg = conversions.camera_info_msg(width, height, fx, 30.0, width / 2, height / 2,
                                      stamp or conversions.to_time(0.0), "cam")
    return msg


def joint_state(stamp, names=ALL, positions=Q):
    msg = JointState(name=list(names), position=[float(x) for x in positions])
    msg.header.stamp = stamp
    return msg


def latent(tokens, request_id="bad", stamp_ns=0, dims=None):
    msg = conversions.latent_msg(np.asarray(tokens, np.float32), request_id, stamp_ns)
    if dims is not None:
        msg.layout.dim = [MultiArrayDimension(label=f"tokens|{request_id}|{stamp_ns}", size=dims[0],
                                              stride=dims[0] * dims[1]),
                          MultiArrayDimension(label="dim", size=dims[1], stride=dims[1])]
    return msg


def trajectory(names, times, positions, frame_id=INJECTED):
    return conversions.trajectory_msg(names, times, positions, frame_id=frame_id)


def steps(n, rate=30.0):
    return (np.arange(n) + 1) / rate


# ---- the graphs ----
@dataclass
class Wire:
    graph: Graph
    ros: object
    pubs: dict = field(default_factory=dict)
    diagnostics: object = None
    commands: list = field(default_factory=list)
    chunk_id: str = ""

    def now(self):
        return self.ros.now().to_msg()

    def now_ns(self):
        return self.ros.now().nanoseconds

    def stamp(self, offset_s=0.0):
        return conversions.to_time(self.now_ns() * 1e-9 + offset_s)

    def values(self, status_name) -> dict:
        for msg in reversed(self.diagnostics.messages):
            for status in msg.status:
                if status.name == status_name:
                    return {kv.key: kv.value for kv in status.values}
        return {}


def _publishers(ros, spec):
    pubs = {key: ros.publisher(topic, cls, qos=qos) for key, (topic, cls, qos) in spec.items()}
    for key, pub in pubs.items():
        if spec[key][2] != "sensor":
            ros.wait_for_subscribers(pub, timeout=180)   # the vla node subscribes once its policy has loaded (minutes when loaded)
    return pubs


def _open(request, tmp_path_factory, name):
    graph = Graph("sim.yaml", domain_id=rosenv.free_domain_id(), log_dir=tmp_path_factory.mktemp(f"{name}_logs"))
    request.addfinalizer(lambda: _close(request, graph))
    return graph


def _close(request, graph):
    graph.stop_all()
    if request.session.testsfailed:
        print(graph.logs())
    graph.__exit__(None, None, None)


def _monitor(ros, wire):
    for topic in (topics.ARM_COMMAND, topics.GRIPPER_COMMAND):
        ros.node.create_subscription(JointTrajectory, topic, lambda m, t=topic: wire.commands.append((t, m)),
                                     topics.qos("state"))


@pytest.fixture(scope="module")
def perception(request, tmp_path_factory, tiny_policy):  # noqa: F811
    graph = _open(request, tmp_path_factory, "perception")
    scorer = tmp_path_factory.mktemp("scorer")
    TargetScorer(ScorerConfig(token_dim=16, num_tokens=8)).save(scorer)
    fast = {"diagnostics_period_s": 0.2}
    graph.overrides.update({
        "camera_bridge": fast, "box_detector": {**fast, "rate_hz": 10.0},
        "vla": {"backend": "lerobot", "policy_path": tiny_policy, "torch_threads": 1},
        "planner": {**fast, "scorer_path": str(scorer)}})
    graph.start_all(["camera_bridge", "box_detector", "vla", "planner"], timeout=120)
    ros = graph.client("bad_inputs_perception")
    request.addfinalizer(ros.close)
    wire = Wire(graph, ros)
    wire.diagnostics = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=2000)
    _monitor(ros, wire)
    wire.pubs = _publishers(ros, {
        "ws_color": (topics.WORKSPACE_COLOR, Image, "sensor"), "ws_color_info": (topics.WORKSPACE_COLOR_INFO,
                                                                               CameraInfo, "sensor"),
        "ws_depth": (topics.WORKSPACE_DEPTH, Image, "sensor"), "ws_depth_info": (topics.WORKSPACE_DEPTH_INFO,
                                                                               CameraInfo, "sensor"),
        "wr_color": (topics.WRIST_COLOR, Image, "sensor"), "wr_color_info": (topics.WRIST_COLOR_INFO, CameraInfo,
                                                                           "sensor"),
        "obs_depth": (topics.OBS_WORKSPACE_DEPTH, Image, "sensor"),
        "obs_info": (topics.OBS_WORKSPACE_INFO, CameraInfo, "sensor"),
        "obs_rgb": (topics.OBS_WORKSPACE_RGB, Image, "sensor"), "obs_wrist": (topics.OBS_WRIST_RGB, Image, "sensor"),
        "joints": (topics.JOINT_STATES, JointState, "state"), "task": (topics.TASK, String, "latched"),
        "vla_request": (topics.VLA_REQUEST, Header, "events"),
        "features_request": (topics.VLA_FEATURES_REQUEST, Header, "events"),
        "latent": (topics.VLA_LATENT, Float32MultiArray, "events"), "boxes": (topics.BOXES, MarkerArray, "latched"),
        "planner_request": (topics.PLANNER_REQUEST, JointState, "events")})
    time.sleep(1.0)  # best-effort (camera) subscriptions matched too
    for _ in range(3):  # good camera_info first (best effort: a few times), so frames are checked further
        for key in ("ws_color_info", "ws_depth_info", "wr_color_info", "obs_info"):
            wire.pubs[key].publish(info())
        time.sleep(0.1)
    return wire


@pytest.fixture(scope="module")
def control(request, tmp_path_factory):
    graph = _open(request, tmp_path_factory, "control")
    graph.start("sim_arm", params={"camera_rate_hz": 0.0, "seed": 4})
    graph.start("arbiter", params={"mode": "skipvla", "timeout_s": 600.0, "chunk_timeout_s": 60.0,
                                   "chunk_retries": 100, "planner_timeout_s": 60.0, "diagnostics_period_s": 0.2})
    ros = graph.client("bad_inputs_control")
    request.addfinalizer(ros.close)
    wire = Wire(graph, ros)
    wire.diagnostics = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=2000)
    wire.js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=200)
    wire.plan_requests = ros.subscribe(topics.PLANNER_REQUEST, JointState, qos="events")
    wire.vla_requests = ros.subscribe(topics.VLA_REQUEST, Header, qos="events")
    _monitor(ros, wire)
    wire.pubs = _publishers(ros, {
        "arm": (topics.ARM_COMMAND, JointTrajectory, "state"),
        "gripper": (topics.GRIPPER_COMMAND, JointTrajectory, "state"),
        "joints": (topics.JOINT_STATES, JointState, "state"), "task": (topics.TASK, String, "latched"),
        "plan": (topics.PLANNER_TRAJECTORY, JointTrajectory, "events"),
        "plan_status": (topics.PLANNER_STATUS, DiagnosticStatus, "events"),
        "chunk": (topics.VLA_ACTION_CHUNK, JointTrajectory, "events"),
        "vla_status": (topics.VLA_STATUS, DiagnosticStatus, "events")})
    wire.js.wait(timeout=10)
    return wire


def q_now(wire):
    return conversions.joint_positions(wire.js.wait(timeout=2, new=True), ALL)


def new_episode(wire) -> str:
    """A new task (the arbiter aborts the running episode): the planner request's id."""
    n = wire.plan_requests.count
    wire.pubs["task"].publish(String(data=f"put the red block in the box ({time.monotonic():.3f})"))
    return _next(wire.plan_requests, n)


def _next(inbox, count_before, timeout=5.0):
    """The id of the next request (a plan request's header, a VLA request's Header)."""
    deadline = time.monotonic() + timeout
    while inbox.count <= count_before:
        assert time.monotonic() < deadline, "no request"
        time.sleep(0.01)
    msg = inbox.last()
    return (msg.header if isinstance(msg, JointState) else msg).frame_id


def past_lower_limit(q, joint: int, n: int) -> np.ndarray:
    """``n`` actions from ``q`` taking ``joint`` linearly to 0.05 below its lower limit, the rest held."""
    actions = np.repeat(np.asarray(q, float)[None], n, axis=0)
    actions[:, joint] = np.linspace(q[joint], LIMITS.lower[joint] - 0.05, n + 1)[1:]
    return actions


def vla_mode(wire) -> str:
    """A new episode whose planner fails at once, so the arbiter asks the VLA: the chunk request's id."""
    plan_id = new_episode(wire)
    n = wire.vla_requests.count
    wire.pubs["plan_status"].publish(DiagnosticStatus(level=DiagnosticStatus.ERROR, name=plan_id,
                                                      message="no boxes", values=[KeyValue(key="result",
                                                                                           value="no_target")]))
    return _next(wire.vla_requests, n)


# ---- the cases: (graph, what to publish, the counters that must go up, a fragment of the reason) ----
@dataclass
class Case:
    graph: str
    send: Callable            # (wire, context) -> None
    expect: tuple             # ((status name, counter key), ...)
    reason: str               # a fragment of last_rejection of the first expected status
    setup: Callable | None = None   # (wire) -> context


def pub(key, build):
    return lambda wire, ctx: wire.pubs[key].publish(build(wire, ctx))


def twice(key, first, second):
    """A good message, then a bad one (out-of-order stamps)."""
    def send(wire, ctx):
        wire.pubs[key].publish(first(wire))
        time.sleep(0.05)
        wire.pubs[key].publish(second(wire))
    return send


CB, BD, VLA, PL, ARB = "camera_bridge", "box_detector", "vla", "planner", "arbiter"
HUGE = 100_000

CASES = {
    # camera_bridge: the driver's images and camera_info
    "color_encoding": Case("perception", pub("ws_color", lambda w, c: image("yuv422", stamp=w.now())),
                           ((CB, "rejected_encoding"),), "yuv422"),
    "color_size": Case("perception", pub("ws_color", lambda w, c: image(width=100, height=100, stamp=w.now())),
                       ((CB, "rejected_size"),), "100x100"),
    "depth_encoding": Case("perception", pub("ws_depth", lambda w, c: image("rgb8", stamp=w.now())),
                           ((CB, "rejected_encoding"),), "workspace_depth"),
    "wrist_data_short": Case("perception", pub("wr_color", lambda w, c: image(stamp=w.now(), data_bytes=100)),
                             ((CB, "rejected_data"),), "100 bytes"),
    "color_info_empty": Case("perception", pub("ws_color_info", lambda w, c: info(width=0, height=0)),
                             ((CB, "rejected_camera_info"),), "size 0x0"),
    "depth_info_nan": Case("perception", pub("ws_depth_info", lambda w, c: info(fx=float("nan"))),
                           ((CB, "rejected_camera_info"),), "not finite"),
    "color_unstamped": Case("perception", pub("ws_color", lambda w, c: image()),
                            ((CB, "rejected_unstamped"),), "no header.stamp"),
    "wrist_out_of_order": Case("perception", twice("wr_color", lambda w: image(stamp=w.now()),
                                                   lambda w: image(stamp=w.stamp(-0.3))),
                               ((CB, "rejected_out_of_order"),), "not after"),
    # box_detector: the synchronised depth and its camera_info (joint states below)
    "obs_depth_encoding": Case("perception", pub("obs_depth", lambda w, c: image("bgr8", stamp=w.now())),
                               ((BD, "rejected_conversion"),), "bgr8"),
    "obs_depth_short": Case("perception", pub("obs_depth", lambda w, c: depth16(w.now(), data_bytes=10)),
                            ((BD, "rejected_conversion"),), "10 bytes"),
    "obs_info_zero_focal": Case("perception", pub("obs_info", lambda w, c: info(fx=0.0)),
                                ((BD, "rejected_camera_info"),), "fx, fy > 0"),
    # joint states reach box_detector, vla and planner
    "joints_size_mismatch": Case("perception", pub("joints", lambda w, c: joint_state(w.now(), names=ALL[:3])),
                                 ((BD, "rejected_joint_state"), (VLA, "rejected_joint_state"),
                                  (PL, "rejected_joint_state")), "3 names but 7 positions"),
    "joints_nan": Case("perception", pub("joints", lambda w, c: joint_state(w.now(), positions=[np.nan] * 7)),
                       ((BD, "rejected_joint_state"), (VLA, "rejected_joint_state"), (PL, "rejected_joint_state")),
                       "NaN"),
    "joints_no_gripper": Case("perception", pub("joints", lambda w, c: joint_state(w.now(), ALL[:6], Q[:6])),
                              ((VLA, "rejected_joint_state"), (PL, "rejected_joint_state")), "lacks ['gripper']"),
    "joints_no_arm": Case("perception", pub("joints", lambda w, c: joint_state(w.now(), ["gripper"], [0.03])),
                          ((BD, "rejected_joint_state"), (VLA, "rejected_joint_state"), (PL, "rejected_joint_state")),
                          "lacks ['joint1'"),
    "joints_huge": Case("perception", pub("joints", lambda w, c: joint_state(w.now(), positions=np.zeros(HUGE))),
                        ((BD, "rejected_joint_state"), (VLA, "rejected_joint_state"), (PL, "rejected_joint_state")),
                        "100000 positions"),
    # vla: observation images, requests, the task
    "vla_image_encoding": Case("perception", pub("obs_rgb", lambda w, c: image("mono8", stamp=w.now(), channels=1)),
                               ((VLA, "rejected_image"),), "mono8"),
    "vla_wrist_short": Case("perception", pub("obs_wrist", lambda w, c: image(stamp=w.now(), data_bytes=7)),
                            ((VLA, "rejected_image"),), "7 bytes"),
    "vla_image_out_of_order": Case("perception", twice("obs_rgb", lambda w: image(stamp=w.now()),
                                                       lambda w: image(stamp=w.stamp(-0.3))),
                                   ((VLA, "rejected_out_of_order"),), "before the last image"),
    "vla_image_unstamped": Case("perception", pub("obs_rgb", lambda w, c: image()),
                                ((VLA, "rejected_image"),), "no header.stamp"),
    "vla_request_no_id": Case("perception", pub("vla_request", lambda w, c: Header(stamp=w.now())),
                              ((VLA, "rejected_request"),), "without an id"),
    "vla_features_no_id": Case("perception", pub("features_request", lambda w, c: Header(stamp=w.now())),
                               ((VLA, "rejected_request"),), "features request"),
    "vla_empty_task": Case("perception", pub("task", lambda w, c: String(data="  ")),
                           ((VLA, "rejected_task"),), "empty task"),
    # planner: latents, boxes, requests
    "latent_wrong_width": Case("perception", pub("latent", lambda w, c: latent(np.ones((8, 32)))),
                               ((PL, "rejected_latent_width"),), "width 16"),
    "latent_size_mismatch": Case("perception", pub("latent", lambda w, c: latent(np.ones((2, 5)), dims=(8, 16))),
                                 ((PL, "rejected_latent"),), "10 values for [8, 16]"),
    "latent_nan": Case("perception", pub("latent", lambda w, c: latent(np.full((8, 16), np.nan))),
                       ((PL, "rejected_latent"),), "NaN"),
    "boxes_nan": Case("perception", pub("boxes", lambda w, c: conversions.box_markers(
        [Box(np.array([np.nan, 0.0, 0.02]), np.full(3, 0.04), 10, True)], [1], w.now(), "base")),
        ((PL, "rejected_boxes"),), "1 of 1 boxes"),
    "boxes_huge": Case("perception", pub("boxes", lambda w, c: conversions.box_markers(
        [Box(np.array([0.3, 0.0, 0.02]), np.full(3, 400.0), 10, True)], [1], w.now(), "base")),
        ((PL, "rejected_boxes"),), "extents outside"),
    "boxes_nan_yaw": Case("perception", pub("boxes", lambda w, c: conversions.box_markers(
        [Box(np.array([0.3, 0.0, 0.02]), np.full(3, 0.04), 10, True, float("nan"))], [1], w.now(), "base")),
        ((PL, "rejected_boxes"),), "yaw not finite"),
    "boxes_other_frame": Case("perception", pub("boxes", lambda w, c: conversions.box_markers(
        [Box(np.array([0.3, 0.0, 0.02]), np.full(3, 0.04), 10, True)], [1], w.now(), "camera")),
        ((PL, "rejected_boxes_frame"),), "expected 'base'"),
    "planner_request_no_id": Case("perception", pub("planner_request", lambda w, c: JointState(
        header=Header(stamp=w.now()))), ((PL, "rejected_request"),), "without an id"),
    "planner_request_setpoint_nan": Case("perception", pub("planner_request", lambda w, c: JointState(
        header=Header(stamp=w.now(), frame_id="bad-setpoint"), name=["gripper"], position=[float("nan")])),
        ((PL, "rejected_request_setpoint"),), "NaN"),
    # sim_arm: the command topics (JointTrajectoryController semantics)
    "arm_unknown_joint": Case("control", pub("arm", lambda w, c: trajectory(["joint1", "elbow"], [0.5], [[0, 0]])),
                              ((SIM_ARM, "rejected_arm_unknown_joint"),), "unknown joint names"),
    "arm_nan": Case("control", pub("arm", lambda w, c: trajectory(ARM, [0.5], [[np.nan] * 6])),
                    ((SIM_ARM, "rejected_arm_nan"),), "NaN"),
    "arm_beyond_limits": Case("control", pub("arm", lambda w, c: trajectory(ARM, [5.0], [LIMITS.upper[:6] + 0.5])),
                              ((SIM_ARM, "rejected_arm_position_limit"),), "outside its limits"),
    "arm_too_fast": Case("control", pub("arm", lambda w, c: trajectory(ARM, [0.01], [q_now(w)[:6] + 0.1])),
                         ((SIM_ARM, "rejected_arm_velocity_limit"),), "beyond its velocity limit"),
    "arm_time_backwards": Case("control", pub("arm", lambda w, c: trajectory(ARM, [0.5, 0.3], [q_now(w)[:6]] * 2)),
                               ((SIM_ARM, "rejected_arm_time_order"),), "time runs backwards"),
    "arm_wrong_width": Case("control", pub("arm", lambda w, c: trajectory(ARM[:5], [0.5], [q_now(w)[:6]])),
                            ((SIM_ARM, "rejected_arm_size"),), "do not match"),
    "gripper_arm_joints": Case("control", pub("gripper", lambda w, c: trajectory(ARM, [0.5], [q_now(w)[:6]])),
                               ((SIM_ARM, "rejected_gripper_unknown_joint"),), "unknown joint names"),
    "gripper_empty": Case("control", pub("gripper", lambda w, c: trajectory(["gripper"], [], [])),
                          ((SIM_ARM, "rejected_gripper_empty"),), "no trajectory points"),
    # arbiter: joint states, the task, planner and VLA results
    "arbiter_joints_nan": Case("control", pub("joints", lambda w, c: joint_state(w.now(), positions=[np.inf] * 7)),
                               ((ARB, "rejected_joint_state"),), "NaN or Inf"),
    "arbiter_joints_out_of_order": Case("control", pub("joints", lambda w, c: joint_state(w.stamp(-0.5))),
                                        ((ARB, "rejected_joint_state_out_of_order"),), "before the last"),
    "arbiter_empty_task": Case("control", pub("task", lambda w, c: String(data="")),
                               ((ARB, "rejected_task"),), "empty task"),
    "planner_status_garbage": Case("control", pub("plan_status", lambda w, c: DiagnosticStatus(
        name=c, values=[KeyValue(key="total_ms", value="fast")])), ((ARB, "rejected_planner_status"),), "'fast'",
        setup=new_episode),
    "vla_status_garbage": Case("control", pub("vla_status", lambda w, c: DiagnosticStatus(
        hardware_id="x", values=[KeyValue(key="compute_ms", value="n/a")])), ((ARB, "rejected_vla_status"),),
        "not finite times", setup=new_episode),
    "plan_nan": Case("control", pub("plan", lambda w, c: trajectory(ARM, [0.5, 1.0], [q_now(w)[:6], [np.nan] * 6],
                                                                    frame_id=c)),
                     ((ARB, "rejected_plan"),), "NaN", setup=new_episode),
    "plan_huge": Case("control", pub("plan", lambda w, c: trajectory(
        ARM, steps(HUGE + 1, 1000.0), np.repeat(q_now(w)[None, :6], HUGE + 1, axis=0), frame_id=c)),
        ((ARB, "rejected_plan"),), "more than the 10000 ", setup=new_episode),
    "plan_too_fast": Case("control", pub("plan", lambda w, c: trajectory(
        ARM, [0.05, 0.1], [q_now(w)[:6], q_now(w)[:6] + 1.5], frame_id=c)),
        ((ARB, "rejected_plan"),), "velocity limit", setup=new_episode),
    "chunk_wrong_joint_count": Case("control", pub("chunk", lambda w, c: trajectory(
        ARM, steps(10), np.repeat(q_now(w)[None, :6], 10, axis=0), frame_id=c)),
        ((ARB, "rejected_chunk"),), "expected", setup=vla_mode),
    "chunk_nan": Case("control", pub("chunk", lambda w, c: trajectory(
        ALL, steps(10), np.full((10, 7), np.nan), frame_id=c)), ((ARB, "rejected_chunk"),), "NaN", setup=vla_mode),
    "chunk_huge": Case("control", pub("chunk", lambda w, c: trajectory(
        ALL, steps(5000), np.repeat(q_now(w)[None], 5000, axis=0), frame_id=c)),
        ((ARB, "rejected_chunk"),), "5000 points", setup=vla_mode),
    "chunk_jump": Case("control", pub("chunk", lambda w, c: trajectory(
        ALL, steps(10), np.repeat((q_now(w) + np.r_[0, 2.5, 0, 0, 0, 0, 0])[None], 10, axis=0), frame_id=c)),
        ((ARB, "rejected_chunk_start"),), "out of reach from the measured joints", setup=vla_mode),
    "chunk_empty": Case("control", pub("chunk", lambda w, c: trajectory(ALL, [], [], frame_id=c)),
                        ((ARB, "rejected_chunk"),), "0 points", setup=vla_mode),
    # joint2 driven 5 cm past its lower limit, within its speed (a gripper target past its travel is clipped
    # instead: the policy's "closed")
    "chunk_beyond_limits": Case("control", pub("chunk", lambda w, c: trajectory(
        ALL, steps(20), past_lower_limit(q_now(w), 1, 20), frame_id=c)),
        ((ARB, "rejected_chunk"),), "outside its limits", setup=vla_mode),
}


def counter(wire, status, key) -> int:
    return int(wire.values(status).get(key, 0))


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_counted_with_its_reason_and_changes_nothing(name, request):
    case = CASES[name]
    wire = request.getfixturevalue(case.graph)
    ctx = case.setup(wire) if case.setup else None
    time.sleep(0.3)                                    # let diagnostics catch up with any earlier rejection
    before = {e: counter(wire, *e) for e in case.expect}
    n_commands = len(wire.commands)
    q_before = q_now(wire) if case.graph == "control" else None
    case.send(wire, ctx)
    # Counted, not timed: a 100k-point plan alone takes the arbiter ~2 s to deserialize on an idle 2-core machine.
    deadline = time.monotonic() + 15.0
    while any(counter(wire, *e) <= before[e] for e in case.expect):
        missing = [e for e in case.expect if counter(wire, *e) <= before[e]]
        assert time.monotonic() < deadline, f"not counted: {missing} {wire.values(case.expect[0][0])}"
        time.sleep(0.05)
    assert case.reason in wire.values(case.expect[0][0])["last_rejection"]
    assert not wire.graph.crashed(), wire.graph.crashed()
    # Nothing reached the arm: it has not moved, and the arbiter sent nothing but holds.
    if case.graph == "control":
        time.sleep(0.2)
        assert np.allclose(q_now(wire)[:6], q_before[:6], atol=2e-3)
    for topic, msg in wire.commands[n_commands:]:
        if msg.header.frame_id != INJECTED:
            assert len(msg.points) == 1 and np.allclose(msg.points[0].velocities, 0.0), (topic, msg)


@pytest.mark.parametrize("graph_name", ["perception", "control"])
def test_every_command_stayed_within_the_limits_and_every_node_is_up(graph_name, request):
    wire = request.getfixturevalue(graph_name)
    assert not wire.graph.crashed()
    for name in wire.graph.nodes:                       # each still answers: its diagnostics keep coming
        status = {"sim_arm": SIM_ARM}.get(name, name)
        wire.diagnostics.wait(lambda m: any(s.name == status for s in m.status), timeout=3, new=True)
    for topic, msg in wire.commands:
        if msg.header.frame_id == INJECTED:
            continue
        limits = LIMITS.subset(ARM if topic == topics.ARM_COMMAND else ("gripper",))
        for point in msg.points:
            p = np.asarray(point.positions)
            assert np.all(np.isfinite(p)) and np.all(p >= limits.lower - 1e-9) and np.all(p <= limits.upper + 1e-9)
    if graph_name == "perception":
        assert wire.commands == []
