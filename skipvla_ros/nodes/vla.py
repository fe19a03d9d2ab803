"""``vla``: the VLA inference node (paper: pi_vla, its action chunk A_s (Eq. 3) and its VL tokens F_vl).

A request on ``/skipvla/vla/request`` (std_msgs/Header, ``frame_id`` = request id) runs the backend on
the newest synchronised observation (workspace and wrist RGB from camera_bridge, the joint state nearest
their stamp, the task) taken at or after the request's ``header.stamp`` (zero: any; the arbiter asks for
the arm at rest where the chunk will start; it waits up to ``max_obs_wait_s`` past that stamp for one, then
fails the request: an observation before the stamp shows the scene before the switch) and publishes

- ``/skipvla/vla/action_chunk``: trajectory_msgs/JointTrajectory, K points over ``joint1..joint6,
  gripper``, point k at (k+1)/``control_rate_hz``; ``header.frame_id`` = the request id, ``header.stamp`` =
  the observation's stamp;
- ``/skipvla/vla/latent``: std_msgs/Float32MultiArray [T, d], dims ``tokens|<request id>|<stamp ns>`` and
  ``dim|<token layout id>`` (``conversions.latent_arrays`` / ``latent_layout`` read them), from the same
  forward pass.

A request on ``/skipvla/vla/features_request`` publishes the latent only (a VLM prefix pass, no denoising).
Every request ends with one diagnostic_msgs/DiagnosticStatus on ``/skipvla/vla/status`` (``hardware_id`` =
request id; level OK with the timings, WARN when refused because the queue is full, ERROR with the reason
for a malformed or missing observation or a failed inference). Inference runs in a worker thread; up to
``queue_size`` requests wait behind the running one, in order; one more is refused. Counts, latencies and
the queue are on ``/diagnostics`` once a second, and each error at once. Bad input is logged with the
reason and counted per reason on ``/diagnostics`` (``rejected_<reason>``) on arrival: an image of another
encoding or whose data does not match its size (kept: a request on it fails with the reason), and, dropped,
an image stamped before the last of its camera, a joint state without the seven joints or with NaN, an
empty task, a request without an id. Each episode's start (``/skipvla/mode`` entering planner, vla or fault from
idle, done or estop) resets the backend before the next request (counted as ``episodes`` on ``/diagnostics``).
"""

from __future__ import annotations

import sys
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float32MultiArray, Header, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, rosnode, topics
from skipvla_ros.core import robot_model
from skipvla_ros.core.episode import ACTIVE_MODES
from skipvla_ros.vla import backends

CAMERA_TOPICS = {backends.WORKSPACE: topics.OBS_WORKSPACE_RGB, backends.WRIST: topics.OBS_WRIST_RGB}
CHUNK, FEATURES = "chunk", "features"


@dataclass
class VlaParams:
    backend: str = params.param("lerobot", "inference backend: lerobot (a checkpoint) or scripted (sim STAND-IN:"
                                " scripted expert actions, lerobot VL tokens)", choices=tuple(backends.BACKENDS))
    policy_path: str = params.param("", "lerobot backend: policy checkpoint folder (config.json, model.safetensors,"
                                    " policy_preprocessor.json, policy_postprocessor.json)")
    feature_policy_path: str = params.param("", "scripted backend: the lerobot checkpoint whose VL tokens it publishes")
    feature_map: list = params.param(
        [f"{k}={v}" for k, v in backends.DEFAULT_FEATURE_MAP.items()],
        "policy input feature=observation, one entry each; observations: workspace, wrist (cameras), state"
        " (joint1..joint6, gripper)")
    vlm_path: str = params.param("", "SmolVLA only: local VLM folder replacing the checkpoint's vlm_model_name")
    device: str = params.param("cpu", "torch device (cpu, cuda, cuda:1, mps)")
    torch_threads: int = params.param(0, "torch intra-op threads; 0: torch's default (one per core; on a loaded"
                                      " machine that oversubscribes: 1 was 5x faster on 2 busy cores)", low=0, high=256)
    resize_images: bool = params.param(False, "resize camera images to the policy's input size (else a size"
                                       " mismatch is an error)")
    task: str = params.param("", "task instruction until one arrives on /skipvla/task")
    control_rate_hz: float = params.param(30.0, "control rate: chunk point k is at (k+1)/rate [Hz]",
                                          low=1.0, high=1000.0)
    chunk_size: int = params.param(0, "K: actions published per chunk; 0: the policy's n_action_steps (scripted:"
                                   " 50)", low=0, high=1000)
    latency_s: float = params.param(0.25, "scripted stand-in: emulated chunk latency [s] (a pi0.5-class model on"
                                    " robot-side compute): a request lasts this long, the stand-in's real compute"
                                    " included", low=0.0, high=10.0)
    features_latency_frac: float = params.param(
        0.6, "scripted stand-in: features-only latency as a fraction of latency_s (pi0's prefix share)",
        low=0.0, high=1.0)
    expert_speed: float = params.param(1.0, "scripted stand-in: speed factor of the scripted expert",
                                       low=0.1, high=10.0)
    queue_size: int = params.param(2, "requests that may wait while one runs; one more is refused (WARN status)",
                                   low=0, high=100)
    max_obs_age_s: float = params.param(1.0, "refuse an observation older than this on the node clock [s]; 0: any",
                                        low=0.0, high=3600.0)
    max_skew_s: float = params.param(0.02, "largest stamp difference between the two camera images [s]",
                                     low=0.0, high=1.0)
    max_obs_wait_s: float = params.param(
        1.0, "longest wait for an observation at or after a request's header.stamp, counted from that stamp"
        " where it lies ahead (then the request fails), and for a task when a request comes before it [s]",
        low=0.0, high=10.0)
    joint_state_buffer: int = params.param(200, "joint states kept to match the image stamp", low=1, high=10000)
    max_state_skew_s: float = params.param(
        0.1, "largest stamp difference between the observation's joint state and its image [s]: the policy's"
        " state (and the chunk's start) would be from another time", low=0.001, high=10.0)
    max_request_lead_s: float = params.param(
        30.0, "a request stamped further ahead of this node's clock fails at once [s]: waiting for it would"
        " block every request after it (latency hiding leads by one VLA latency)", low=0.0, high=3600.0)


INCOMPLETE_RETRY_S = 0.1  # a failing observation is tried again this long before its error is raised


@dataclass
class Request:
    kind: str  # CHUNK or FEATURES
    request_id: str
    received: float  # time.monotonic()
    not_before: float = 0.0  # earliest observation stamp accepted [s, node clock]


class VlaNode(Node):
    def __init__(self):
        super().__init__("vla")
        self.p = params.declare(self, VlaParams)
        self.backend = self._make_backend()
        self.token_layout = self.backend.token_layout()
        unknown = set(self.backend.cameras) - set(CAMERA_TOPICS)
        if unknown:
            raise ValueError(f"the policy reads cameras {sorted(unknown)}; this node has {sorted(CAMERA_TOPICS)}")
        if self.backend.action_dim != len(robot_model.ALL_JOINTS):
            raise ValueError(f"the policy's actions have {self.backend.action_dim} values; the arm takes"
                             f" {len(robot_model.ALL_JOINTS)} ({', '.join(robot_model.ALL_JOINTS)})")
        self.k = min(self.p.chunk_size or self.backend.chunk_size, self.backend.chunk_size)

        self.lock = threading.Lock()
        self.images = {cam: deque(maxlen=8) for cam in self.backend.cameras}
        self.joint_states: deque[tuple[float, JointState]] = deque(maxlen=self.p.joint_state_buffer)
        self.task = self.p.task
        self.mode = ""                    # the arbiter's, last seen
        self.episode_began = False        # the backend is reset before the next request (worker thread)
        self.objects: deque[MarkerArray] = deque(maxlen=64)  # scripted stand-in: /sim/objects, newest last
        self.counts = {"chunk_queries": 0, "features_queries": 0, "errors": 0, "refused": 0, "episodes": 0}
        self.rejected: Counter = Counter()
        self.last_rejection = ""
        self.latency = {CHUNK: deque(maxlen=100), FEATURES: deque(maxlen=100)}
        self.last = {"compute_ms": 0.0, "wait_ms": 0.0, "error": ""}
        self.pending = 0  # requests accepted and not yet answered (running + queued)
        self.requests: queue.Queue[Request | None] = queue.Queue()

        self.chunk_pub = self.create_publisher(JointTrajectory, topics.VLA_ACTION_CHUNK, topics.qos("events"))
        self.latent_pub = self.create_publisher(Float32MultiArray, topics.VLA_LATENT, topics.qos("events"))
        self.status_pub = self.create_publisher(DiagnosticStatus, topics.VLA_STATUS, topics.qos("events"))
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        for cam in self.backend.cameras:
            self.create_subscription(Image, CAMERA_TOPICS[cam], lambda m, c=cam: self._on_image(c, m),
                                     topics.qos("sensor"))
        self.create_subscription(JointState, topics.JOINT_STATES, self._on_joint_state, topics.qos("state"))
        self.create_subscription(String, topics.TASK, self._on_task, topics.qos("latched"))
        self.create_subscription(String, topics.MODE, self._on_mode, topics.qos("latched"))
        if self.p.backend == "scripted":
            self.create_subscription(MarkerArray, topics.SIM_OBJECTS, self._on_objects, topics.qos("latched"))
        self.create_subscription(Header, topics.VLA_REQUEST, lambda m: self._on_request(CHUNK, m),
                                 topics.qos("events"))
        self.create_subscription(Header, topics.VLA_FEATURES_REQUEST, lambda m: self._on_request(FEATURES, m),
                                 topics.qos("events"))
        self.create_timer(1.0, self._publish_diagnostics)
        self.worker = rosnode.start_thread(self._work, "vla_inference")
        self.get_logger().info(f"VLA up: {self.backend.describe()}; K={self.k} of {self.backend.chunk_size},"
                               f" A={self.backend.action_dim}, cameras {list(self.backend.cameras)},"
                               f" task {self.task!r}")

    def _make_backend(self) -> backends.Backend:
        p = self.p
        common = {"feature_map": backends.parse_feature_map(p.feature_map), "device": p.device,
                  "torch_threads": p.torch_threads, "resize_images": p.resize_images, "vlm_path": p.vlm_path}
        if p.backend == "lerobot":
            if not p.policy_path:
                raise ValueError("parameter policy_path: the lerobot backend needs a checkpoint folder")
            return backends.make_backend("lerobot", policy_path=p.policy_path, **common)
        if not p.feature_policy_path:
            raise ValueError("parameter feature_policy_path: the scripted stand-in reads VL tokens from a lerobot"
                             " checkpoint (e.g. `skipvla make-tiny-policy DIR`)")
        return backends.make_backend(
            "scripted", feature_policy_path=p.feature_policy_path, latency_s=p.latency_s,
            features_latency_frac=p.features_latency_frac, chunk_size=p.chunk_size or 50,
            control_rate_hz=p.control_rate_hz, expert_options={"speed": p.expert_speed}, **common)

    # ---- inputs (executor thread) ----
    def _reject(self, kind: str, reason: str) -> None:
        with self.lock:
            self.rejected[kind] += 1
            self.last_rejection = f"{kind}: {reason}"
        self.get_logger().warn(f"ignored {kind}: {reason}", throttle_duration_sec=1.0)

    def _on_image(self, camera: str, msg: Image) -> None:
        stamp = conversions.from_time(msg.header.stamp)
        if stamp == 0.0:
            self._reject("image", f"{CAMERA_TOPICS[camera]}: no header.stamp: it cannot be matched to a request")
            return
        valid = True
        try:
            conversions.check_image(msg, "rgb8")
        except conversions.ConversionError as exc:  # kept: the request that would use it says why it fails
            self._reject("image", f"{CAMERA_TOPICS[camera]}: {exc}")
            valid = False
        with self.lock:
            buffer = self.images[camera]
            back = conversions.from_time(buffer[-1].header.stamp) - stamp if buffer else 0.0
            if back > 1.0 and valid:  # a clock reset (a restarted driver on sim time), not a late frame: start over
                buffer.clear()
            if 0.0 < back <= 1.0:
                reason = f"{CAMERA_TOPICS[camera]}: stamped {back * 1e3:.0f} ms before the last image"
            else:
                buffer.append(msg)
                return
        self._reject("out_of_order", reason)

    def _on_joint_state(self, msg: JointState) -> None:
        try:
            conversions.joint_positions(msg, robot_model.ALL_JOINTS)
        except conversions.ConversionError as exc:
            self._reject("joint_state", str(exc))
            return
        with self.lock:
            self.joint_states.append((conversions.from_time(msg.header.stamp), msg))

    def _on_task(self, msg: String) -> None:
        if not msg.data.strip():
            self._reject("task", "empty task")
            return
        with self.lock:
            changed = msg.data != self.task
            self.task = msg.data
        if changed:
            self.get_logger().info(f"task: {msg.data!r}")

    def _on_mode(self, msg: String) -> None:
        # An episode begins where the arbiter's mode enters an episode's modes from none of them (idle, done,
        # estop): the backend starts it afresh (the scripted stand-in's expert kept its last plan, across
        # episodes of the same task text, and once started a new layout from the last one's hold).
        with self.lock:
            began = msg.data in ACTIVE_MODES and self.mode not in ACTIVE_MODES
            self.mode = msg.data
            if began:
                self.episode_began = True
                self.counts["episodes"] += 1

    def _on_objects(self, msg: MarkerArray) -> None:
        if msg.markers:
            with self.lock:
                self.objects.append(msg)

    def _on_request(self, kind: str, msg: Header) -> None:
        if not msg.frame_id:
            self._reject("request", f"{kind} request without an id (header.frame_id): its answer could not be"
                                    " matched")
            return
        request = Request(kind, msg.frame_id, time.monotonic(), conversions.from_time(msg.stamp))
        lead = request.not_before - conversions.from_time(self.get_clock().now().to_msg())
        if lead > self.p.max_request_lead_s:
            reason = (f"{kind} request {msg.frame_id!r} stamped {lead:.1f} s ahead of this node's clock"
                      f" (max_request_lead_s {self.p.max_request_lead_s:.0f}): is the requester's clock synced?")
            self._error(request, reason)     # answered: an error of that request, not an ignored message
            return
        with self.lock:
            accept = self.pending < self.p.queue_size + 1
            if accept:
                self.pending += 1
            else:
                self.counts["refused"] += 1
        if not accept:
            reason = f"busy: one request running, {self.p.queue_size} queued (queue_size {self.p.queue_size})"
            self.get_logger().warn(f"{kind} request {msg.frame_id!r} refused: {reason}")
            self._status(request, DiagnosticStatus.WARN, f"refused: {reason}", {})
            return
        self.requests.put(request)

    # ---- observation ----
    def _newest(self) -> tuple[dict, list, str, list, object, float]:
        """What an observation is built from (images per camera, joint states, task, objects), the newest
        reference image and its stamp [s]; ObservationError where there is no task, no image or it is too old."""
        with self.lock:
            images = {cam: list(buf) for cam, buf in self.images.items()}
            states = list(self.joint_states)
            task, objects = self.task, list(self.objects)
        if not task:
            raise backends.ObservationError("no task: publish one on /skipvla/task or set the task parameter")
        ref = self.backend.cameras[0]
        if not images[ref]:
            raise backends.ObservationError(f"no {ref} image received on {CAMERA_TOPICS[ref]}")
        ref_msg = images[ref][-1]
        stamp = conversions.from_time(ref_msg.header.stamp)
        if self.p.max_obs_age_s > 0:
            age = conversions.from_time(self.get_clock().now().to_msg()) - stamp
            if age > self.p.max_obs_age_s:
                raise backends.ObservationError(f"stale observation: the newest {ref} image is {age:.2f} s old"
                                                f" (max_obs_age_s {self.p.max_obs_age_s})")
        return images, states, task, objects, ref_msg, stamp

    def _observation(self) -> tuple[backends.Observation, str, object]:
        """The newest synchronised observation, the task and the observation's stamp (as received);
        ObservationError says what is wrong."""
        images, states, task, objects, ref_msg, stamp = self._newest()
        ref = self.backend.cameras[0]
        arrays = {}
        for cam, msgs in images.items():
            match = min(msgs, key=lambda m: abs(conversions.from_time(m.header.stamp) - stamp), default=None)
            if match is None or abs(conversions.from_time(match.header.stamp) - stamp) > self.p.max_skew_s:
                raise backends.ObservationError(f"no {cam} image within {self.p.max_skew_s} s of the {ref} image"
                                                f" (stamp {stamp:.3f}) on {CAMERA_TOPICS[cam]}")
            try:
                arrays[cam] = conversions.msg_to_image(match, "rgb8")
            except conversions.ConversionError as e:
                raise backends.ObservationError(f"{cam} image on {CAMERA_TOPICS[cam]}: {e}") from None
        if not states:
            raise backends.ObservationError(f"no joint state received on {topics.JOINT_STATES}")
        js_stamp, js = min(states, key=lambda s: abs(s[0] - stamp))
        if abs(js_stamp - stamp) > self.p.max_state_skew_s:
            raise backends.ObservationError(
                f"no joint state within {self.p.max_state_skew_s} s of the {ref} image (stamp {stamp:.3f}): the"
                f" nearest is {js_stamp - stamp:+.3f} s from it (is {topics.JOINT_STATES} stalled?)")
        try:
            named = conversions.joint_state_dict(js)
            state = np.array([named[n] for n in robot_model.ALL_JOINTS], dtype=float)
        except (conversions.ConversionError, KeyError) as e:
            raise backends.ObservationError(f"joint state lacks {e} (needs {', '.join(robot_model.ALL_JOINTS)})") \
                from None
        sim_objects = None
        if self.p.backend == "scripted" and objects:
            from skipvla_ros.standins.ground_truth import objects_from_markers

            # The objects as they were at the observation's stamp, like its joint state: the newest ones
            # with an older state would put a carried block away from the gripper.
            sim_objects = objects_from_markers(
                min(objects, key=lambda m: abs(conversions.from_time(m.markers[0].header.stamp) - stamp)))
        return backends.Observation(arrays, state, stamp, sim_objects), task, ref_msg.header.stamp

    def _observation_after(self, not_before: float):
        """:meth:`_observation`, waiting up to ``max_obs_wait_s`` for one taken at or after ``not_before``; then
        an ObservationError (an older one shows the scene before the switch the request is for: the chunk would
        act on it, the planner's scorer read it; until 2026-12-23 the newest was used, with a warning). A failing one is tried again for ``INCOMPLETE_RETRY_S`` (the wrist
        image of the newest pair may not be in yet) before its error is raised. Without a task it waits up
        to ``max_obs_wait_s`` for one: the operator's task reaches the arbiter, whose requests can come
        first, and this node over separate connections. A stamp that lies ahead (latency hiding asks before
        the arm arrives) starts the wait there: the request's lead is not taken out of it."""
        ahead = max(0.0, not_before - conversions.from_time(self.get_clock().now().to_msg()))
        deadline = time.monotonic() + ahead + self.p.max_obs_wait_s
        ref = self.backend.cameras[0]
        failing_since = None
        while True:
            with self.lock:
                newest = self.images[ref][-1].header.stamp if self.images[ref] else None
                waiting_for_task = not self.task
            now = time.monotonic()
            if waiting_for_task and now < deadline:
                time.sleep(0.005)
                continue
            if newest is not None and conversions.from_time(newest) >= not_before:
                try:
                    return self._observation()
                except backends.ObservationError:
                    failing_since = failing_since or now
                    if now - failing_since >= INCOMPLETE_RETRY_S:
                        raise
            elif now >= deadline:
                break
            time.sleep(0.005)
        stamp = self._newest()[-1]      # its own reason first, where there is one (no task, no image, too old)
        raise backends.ObservationError(f"no observation at or after the request's stamp within"
                                        f" {self.p.max_obs_wait_s} s: the newest is {not_before - stamp:.3f} s"
                                        " older (a camera stalled?)")

    # ---- inference (worker thread) ----
    def _work(self) -> None:
        while True:
            request = self.requests.get()
            if request is None:
                return
            try:
                self._serve(request)
            finally:
                with self.lock:
                    self.pending -= 1

    def _serve(self, request: Request) -> None:
        queued_ms = (time.monotonic() - request.received) * 1e3
        with self.lock:
            began, self.episode_began = self.episode_began, False
        if began:
            self.backend.reset()
        try:
            obs, task, stamp_msg = self._observation_after(request.not_before)
            if request.kind == CHUNK:
                result = self.backend.chunk(obs, task)
                tokens, timing = result.tokens, result.timing
            else:
                result = self.backend.features(obs, task)
                tokens, timing = result.tokens, result.timing
        except (backends.ObservationError, backends.NoFeaturesError) as e:
            self._error(request, str(e))
            return
        except Exception as e:  # a failed inference must not take the node down
            self._error(request, f"inference failed: {type(e).__name__}: {e}")
            return
        if request.kind == CHUNK:
            actions = result.actions[: self.k]
            if actions.shape != (self.k, len(robot_model.ALL_JOINTS)) or not np.all(np.isfinite(actions)):
                self._error(request, f"backend returned actions of shape {list(actions.shape)} or non-finite values")
                return
            times = (np.arange(self.k) + 1) / self.p.control_rate_hz
            self.chunk_pub.publish(conversions.trajectory_msg(robot_model.ALL_JOINTS, times, actions,
                                                              stamp=stamp_msg, frame_id=request.request_id))
        if tokens is not None:
            self.latent_pub.publish(conversions.latent_msg(tokens, request.request_id,
                                                           conversions.time_ns(stamp_msg), self.token_layout))
        total_ms = (time.monotonic() - request.received) * 1e3
        with self.lock:
            self.counts[f"{request.kind}_queries"] += 1
            self.latency[request.kind].append(total_ms)
            self.last.update(compute_ms=timing.compute_s * 1e3, wait_ms=timing.wait_s * 1e3)
        values = {"compute_ms": f"{timing.compute_s * 1e3:.1f}", "emulated_wait_ms": f"{timing.wait_s * 1e3:.1f}",
                  "queued_ms": f"{queued_ms:.1f}", "total_ms": f"{total_ms:.1f}"}
        if tokens is not None:
            values["tokens"] = f"{tokens.shape[0]}x{tokens.shape[1]}"
        self._status(request, DiagnosticStatus.OK, f"{request.kind} done", values)

    def _error(self, request: Request, reason: str) -> None:
        self.get_logger().error(f"{request.kind} request {request.request_id!r}: {reason}")
        with self.lock:
            self.counts["errors"] += 1
            self.last["error"] = reason
        status = self._status(request, DiagnosticStatus.ERROR, reason, {})
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def _status(self, request: Request, level: int, message: str, values: dict) -> DiagnosticStatus:
        status = DiagnosticStatus(level=level, name="vla: request", message=message,
                                  hardware_id=request.request_id,
                                  values=conversions.key_values({"request_id": request.request_id, "kind": request.kind, **values}))
        self.status_pub.publish(status)
        return status

    # ---- diagnostics (executor thread) ----
    def _publish_diagnostics(self) -> None:
        with self.lock:
            values = {**self.counts, "rejected_total": sum(self.rejected.values()),
                      **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())},
                      "last_rejection": self.last_rejection,
                      "queue_depth": max(self.pending - 1, 0), "busy": self.pending > 0,
                      "queue_size": self.p.queue_size, "last_compute_ms": f"{self.last['compute_ms']:.1f}",
                      "last_emulated_wait_ms": f"{self.last['wait_ms']:.1f}", "last_error": self.last["error"]}
            for kind, samples in self.latency.items():
                if samples:
                    values[f"{kind}_latency_ms_p50"] = f"{np.percentile(samples, 50):.1f}"
                    values[f"{kind}_latency_ms_max"] = f"{max(samples):.1f}"
        values.update(backend=self.backend.describe(), K=self.k, A=self.backend.action_dim, task=self.task)
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name="vla", message="running", hardware_id=self.p.backend,
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def destroy_node(self):
        self.requests.put(None)
        self.worker.join(timeout=5.0)
        super().destroy_node()


def main(args=None) -> int:
    return rosnode.run(VlaNode, "vla", args)


if __name__ == "__main__":
    sys.exit(main())
