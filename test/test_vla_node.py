"""Topic level: the ``vla`` node with the tiny SmolVLA checkpoint, as the arbiter and planner see it."""

from __future__ import annotations

import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Header, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray
from vla_fixtures import TASK, make_observation

from skipvla_ros import conversions, topics
from skipvla_ros.core import robot_model

RATE = 20.0


class VlaClient:
    """Publishes observations and requests, and collects what the node answers."""

    def __init__(self, ros, joint_states: bool = True):
        self.ros = ros
        self.ws = ros.publisher(topics.OBS_WORKSPACE_RGB, Image, qos="sensor")
        self.wr = ros.publisher(topics.OBS_WRIST_RGB, Image, qos="sensor")
        self.js = ros.publisher(topics.JOINT_STATES, JointState) if joint_states else None
        self.task = ros.publisher(topics.TASK, String, qos="latched")
        self.request_pub = ros.publisher(topics.VLA_REQUEST, Header, qos="events")
        self.features_pub = ros.publisher(topics.VLA_FEATURES_REQUEST, Header, qos="events")
        self.chunks = ros.subscribe(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events")
        self.latents = ros.subscribe(topics.VLA_LATENT, Float32MultiArray, qos="events")
        self.status = ros.subscribe(topics.VLA_STATUS, DiagnosticStatus, qos="events")
        self.diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events")
        for pub in (self.ws, self.wr, self.js, self.request_pub, self.features_pub):
            if pub is not None:
                ros.wait_for_subscribers(pub, timeout=60)
        self.n = 0

    def publish_obs(self, obs=None, workspace_encoding="rgb8", wrist=True, data_bytes=None, state_offset_s=0.0):
        """One synchronised observation stamped now (its joint state ``state_offset_s`` from that); returns the
        stamp (builtin_interfaces/Time)."""
        obs = obs or make_observation()
        stamp = self.ros.now().to_msg()
        ws = conversions.image_to_msg(obs.images["workspace"], "rgb8", stamp, "ws")
        ws.encoding = workspace_encoding
        if data_bytes is not None:
            ws.data = ws.data[:data_bytes]
        if self.js is not None:
            js_stamp = conversions.to_time(conversions.from_time(stamp) + state_offset_s)
            self.js.publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, obs.state, np.zeros(7), js_stamp))
        self.ws.publish(ws)
        if wrist:
            self.wr.publish(conversions.image_to_msg(obs.images["wrist"], "rgb8", stamp, "wr"))
        time.sleep(0.1)
        return stamp

    def request(self, features: bool = False, not_before=None) -> str:
        self.n += 1
        request_id = f"{'f' if features else 'c'}{self.n}"
        header = Header(frame_id=request_id)   # stamp zero: the newest observation
        if not_before is not None:
            header.stamp = not_before
        (self.features_pub if features else self.request_pub).publish(header)
        return request_id

    def status_of(self, request_id: str, timeout: float = 10.0) -> DiagnosticStatus:
        return self.status.wait(lambda s: s.hardware_id == request_id, timeout=timeout)

    def diagnostics(self) -> dict[str, str]:
        """The values of the node's next ``vla`` status on /diagnostics."""
        def summary(array):
            return next((s for s in array.status if s.name == "vla"), None)

        msg = self.diag.wait(lambda a: summary(a) is not None, timeout=5, new=True)
        return {kv.key: kv.value for kv in summary(msg).values}


def latent_of(inbox, request_id: str, timeout: float = 10.0):
    msg = inbox.wait(lambda m: conversions.latent_arrays(m)[1] == request_id, timeout=timeout)
    return conversions.latent_arrays(msg)


@pytest.fixture(scope="module")
def vla(module_graph, tiny_policy):
    module_graph.start("vla", params={"backend": "lerobot", "policy_path": tiny_policy, "control_rate_hz": RATE,
                                      "queue_size": 2, "max_obs_age_s": 5.0})   # an older one is not stale
    with module_graph.client("test_vla") as ros:
        client = VlaClient(ros)
        client.task.publish(String(data=TASK))
        yield client


@pytest.fixture(scope="module")
def reference(tiny_policy):
    """The same checkpoint in this process, to check what the node publishes."""
    from skipvla_ros.vla import backends

    return backends.make_backend("lerobot", policy_path=tiny_policy)


def test_request_gives_a_chunk_and_the_latent_with_its_id(vla, reference):
    obs = make_observation(seed=4)
    stamp = vla.publish_obs(obs)
    request_id = vla.request()
    chunk = vla.chunks.wait(lambda m: m.header.frame_id == request_id, timeout=20)
    times, positions, _ = conversions.trajectory_arrays(chunk)
    assert list(chunk.joint_names) == list(robot_model.ALL_JOINTS)
    assert np.asarray(positions).shape == (50, 7) and np.all(np.isfinite(positions))
    np.testing.assert_allclose(times, (np.arange(50) + 1) / RATE, atol=1e-6)
    assert chunk.header.stamp == stamp

    tokens, latent_id, stamp_ns = latent_of(vla.latents, request_id)
    assert latent_id == request_id and stamp_ns == stamp.sec * 10**9 + stamp.nanosec
    layouts = {conversions.latent_layout(m) for m in vla.latents.messages if conversions.latent_arrays(m)[1] == request_id}
    assert layouts == {reference.token_layout()} and len(reference.token_layout()) == 12   # what a scorer checks
    expected = reference.features(obs, TASK).tokens
    assert tokens.shape == expected.shape == (41, 128)  # 2 cameras x 16, 8 language tokens, 1 state
    np.testing.assert_allclose(tokens, expected, atol=1e-4)
    status = vla.status_of(request_id)
    assert status.level == DiagnosticStatus.OK
    values = {kv.key: kv.value for kv in status.values}
    assert float(values["compute_ms"]) > 0 and float(values["emulated_wait_ms"]) == 0


@pytest.mark.parametrize("ahead_s", [0.3, 1.5])
def test_a_request_waits_for_an_observation_at_or_after_its_stamp(vla, ahead_s):
    """The arbiter asks for the arm at rest, e.g. where the planner trajectory ends: header.stamp in the future.
    Latency hiding asks before the arm arrives: the node's wait (max_obs_wait_s, 1 s) counts from the stamp,
    so a stamp 1.5 s ahead still gets the observation taken after it."""
    vla.publish_obs(make_observation(seed=5))
    later = conversions.to_time(conversions.from_time(vla.ros.now().to_msg()) + ahead_s)
    request_id = vla.request(not_before=later)
    time.sleep(ahead_s + 0.2)
    fresh = vla.publish_obs(make_observation(seed=6))
    chunk = vla.chunks.wait(lambda m: m.header.frame_id == request_id, timeout=20)
    assert chunk.header.stamp == fresh


def test_no_observation_at_or_after_the_stamp_fails_the_request(vla):
    """The cameras stalled over a gripper event: the newest observation shows the scene before it, which the
    chunk would act on (and the planner's scorer read). The request fails with the reason, as the wait ends."""
    vla.publish_obs(make_observation(seed=7))
    later = conversions.to_time(conversions.from_time(vla.ros.now().to_msg()) + 0.3)
    request_id = vla.request(not_before=later)
    status = vla.status_of(request_id, timeout=5)
    assert status.level == DiagnosticStatus.ERROR and "no observation at or after the request's stamp" in status.message
    assert not [m for m in vla.chunks.messages if m.header.frame_id == request_id]


def test_a_request_before_the_task_waits_for_it(graph, tiny_policy):
    """The task reaches the arbiter and this node over separate connections; the arbiter's (or the
    planner's) first request may come first. It is answered once the task is in, not failed."""
    graph.start("vla", params={"backend": "lerobot", "policy_path": tiny_policy, "control_rate_hz": RATE})
    with graph.client("test_vla_task") as ros:
        client = VlaClient(ros)
        client.publish_obs()
        request_id = client.request(features=True)
        time.sleep(0.3)
        client.task.publish(String(data=TASK))
        tokens, _, _ = latent_of(client.latents, request_id, timeout=20)
        assert tokens.shape == (41, 128)
        assert client.status_of(request_id).level == DiagnosticStatus.OK


def test_features_request_gives_the_latent_only(vla):
    vla.publish_obs()
    request_id = vla.request(features=True)
    tokens, _, _ = latent_of(vla.latents, request_id)
    assert tokens.shape == (41, 128)
    assert vla.status_of(request_id).level == DiagnosticStatus.OK
    time.sleep(0.3)
    assert not [m for m in vla.chunks.messages if m.header.frame_id == request_id]


@pytest.mark.parametrize("bad, reason", [
    ({"workspace_encoding": "bgr8"}, "encoding 'bgr8'"),
    ({"obs": make_observation(workspace=(100, 100))}, "expects 320x240"),
    ({"data_bytes": 1000}, "data has 1000 bytes"),
    ({"wrist": False}, "no wrist image within"),
    ({"state_offset_s": -1.0}, "no joint state within 0.1 s"),     # /joint_states stalled, the cameras not
])
def test_malformed_observation_gives_an_error_and_no_chunk(vla, bad, reason):
    vla.publish_obs(**bad)
    request_id = vla.request()
    status = vla.status_of(request_id)
    assert status.level == DiagnosticStatus.ERROR and reason in status.message, status.message
    vla.diag.wait(lambda a: any(s.level == DiagnosticStatus.ERROR and reason in s.message for s in a.status),
                  timeout=5)
    time.sleep(0.3)
    assert not [m for m in vla.chunks.messages if m.header.frame_id == request_id]
    # The node is still up and answers the next good request.
    vla.publish_obs()
    good = vla.request()
    vla.chunks.wait(lambda m: m.header.frame_id == good, timeout=20)


def test_a_request_stamped_far_ahead_fails_at_once_and_blocks_nothing(vla):
    """A requester whose clock is minutes ahead: waiting for its stamp would hold every request after it."""
    before = vla.diagnostics()
    vla.publish_obs()
    far = conversions.to_time(conversions.from_time(vla.ros.now().to_msg()) + 600.0)
    bad = vla.request(not_before=far)
    status = vla.status_of(bad, timeout=5)
    assert status.level == DiagnosticStatus.ERROR and "ahead of this node's clock" in status.message
    # On /diagnostics at once too, as every request error is (README's topic contract)
    vla.diag.wait(lambda a: any(s.hardware_id == bad and s.level == DiagnosticStatus.ERROR for s in a.status),
                  timeout=2)
    good = vla.request()
    vla.chunks.wait(lambda m: m.header.frame_id == good, timeout=20)
    after = vla.diagnostics()                 # counted once: an error, not also a rejected message
    assert int(after["errors"]) == int(before["errors"]) + 1
    assert after["rejected_total"] == before["rejected_total"]


def test_requests_beyond_the_queue_are_refused_explicitly(vla):
    vla.publish_obs()
    ids = [vla.request() for _ in range(6)]  # one runs, queue_size 2 wait, the rest are refused
    statuses = {i: vla.status_of(i, timeout=30) for i in ids}
    answered = [i for i in ids if statuses[i].level == DiagnosticStatus.OK]
    refused = [i for i in ids if statuses[i].level == DiagnosticStatus.WARN]
    assert len(answered) >= 3 and len(refused) >= 1 and len(answered) + len(refused) == 6
    assert all("refused" in statuses[i].message for i in refused)
    chunk_ids = [m.header.frame_id for m in vla.chunks.messages if m.header.frame_id in ids]
    assert chunk_ids == answered  # in request order, and none for a refused request


def test_diagnostics_count_queries_latency_and_queue(vla):
    vla.publish_obs()
    request_id = vla.request()
    vla.chunks.wait(lambda m: m.header.frame_id == request_id, timeout=20)
    values = vla.diagnostics()
    for key in ("chunk_queries", "features_queries", "errors", "refused", "queue_depth", "busy",
                "last_compute_ms", "chunk_latency_ms_p50", "backend"):
        assert key in values, key
    assert int(values["chunk_queries"]) >= 1 and float(values["chunk_latency_ms_p50"]) > 0
    assert values["queue_size"] == "2" and values["K"] == "50" and values["A"] == "7"


@pytest.fixture(scope="module")
def scripted(module_graph, tiny_policy):
    """The scripted stand-in alone (the lerobot node stopped): sim objects from an in-process YamSim."""
    from skipvla_ros.standins.ground_truth import objects_to_markers
    from skipvla_ros.standins.yam_sim import YamSim

    if "vla" in module_graph.nodes:
        module_graph.stop("vla")
    module_graph.start("vla_scripted", executable="vla",
                       params={"backend": "scripted", "feature_policy_path": tiny_policy, "latency_s": 0.5,
                               "chunk_size": 30, "control_rate_hz": RATE})
    sim = YamSim(task="single", seed=0, colour="red")
    objects, home = sim.objects(), sim.joint_positions()
    sim.close()
    with module_graph.client("test_vla_scripted") as ros:
        client = VlaClient(ros)
        client.task.publish(String(data=TASK))
        markers = ros.publisher(topics.SIM_OBJECTS, MarkerArray, qos="latched")
        markers.publish(objects_to_markers(objects, ros.now().to_msg(), "base"))
        client.home = home
        yield client


def test_scripted_stand_in_answers_after_its_emulated_latency(scripted):
    obs = make_observation()
    obs.state = scripted.home
    scripted.publish_obs(obs)
    t0 = time.monotonic()
    request_id = scripted.request()
    chunk = scripted.chunks.wait(lambda m: m.header.frame_id == request_id, timeout=30)
    elapsed = time.monotonic() - t0
    assert len(chunk.points) == 30 and list(chunk.joint_names) == list(robot_model.ALL_JOINTS)
    values = {kv.key: kv.value for kv in scripted.status_of(request_id).values}
    compute = float(values["compute_ms"])
    assert compute > 1.0  # the expert and a real lerobot prefix pass
    assert float(values["emulated_wait_ms"]) == pytest.approx(max(0.0, 500.0 - compute), abs=0.2)
    assert float(values["total_ms"]) >= 500.0 - 1.0
    assert elapsed >= 0.5
    tokens, _, _ = latent_of(scripted.latents, request_id)
    assert tokens.shape == (41, 128)  # VL tokens made by lerobot code


def test_scripted_features_request_charges_the_prefix_share(scripted):
    scripted.publish_obs()
    t0 = time.monotonic()
    request_id = scripted.request(features=True)
    latent_of(scripted.latents, request_id)
    assert time.monotonic() - t0 >= 0.3  # 0.6 x 0.5 s
    values = {kv.key: kv.value for kv in scripted.status_of(request_id).values}
    compute = float(values["compute_ms"])
    assert compute > 0
    assert float(values["emulated_wait_ms"]) == pytest.approx(max(0.0, 300.0 - compute), abs=0.2)


def test_each_episode_start_resets_the_scripted_expert(scripted):
    """An episode begins where /skipvla/mode enters planner, vla or fault from idle, done or estop: the scripted
    stand-in's expert starts afresh (it kept its plan across episodes of the same task text)."""
    modes = scripted.ros.publisher(topics.MODE, String, qos="latched")
    scripted.ros.wait_for_subscribers(modes, timeout=30)
    before = int(scripted.diagnostics()["episodes"])
    for mode in ("idle", "planner", "vla", "fault", "vla", "done", "vla", "estop", "idle"):
        modes.publish(String(data=mode))
        time.sleep(0.3)
    assert int(scripted.diagnostics()["episodes"]) == before + 2          # idle -> planner, done -> vla
    obs = make_observation()
    obs.state = scripted.home
    scripted.publish_obs(obs)
    request_id = scripted.request()          # a fresh expert plans from the state
    chunk = scripted.chunks.wait(lambda m: m.header.frame_id == request_id, timeout=30)
    assert len(chunk.points) == 30
