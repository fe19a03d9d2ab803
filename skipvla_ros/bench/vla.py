"""``skipvla bench vla``: per-query latency of the raw policy call against the same call through the node.

Raw: ``LeRobotBackend.chunk(obs, task)`` in this process (pre-processing, model, post-processing). Node:
a request on ``/skipvla/vla/request`` until its action chunk arrives (the request and the results over
DDS, the observation from ROS messages, the same backend call, the JointTrajectory and the latent). Raw
and node queries alternate, one at a time, so that both see the same machine load. Features-only
requests are measured the same way. Goal: node overhead (node p50 / raw p50 - 1) <= 10 %. Paired and
immune to load drift: ``node_added_ms_p50``, per query the node's end-to-end time minus the backend
compute it reports on ``/skipvla/vla/status`` (transport, message conversions, queueing). Default
policy: the tiny SmolVLA (random weights, built offline), or ``--policy`` a checkpoint folder.
Last line: ``{"bench": "vla", "raw_ms_p50": ..., "node_ms_p50": ..., "overhead": ..., "policy": "..."}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

TASK = "put the red block in the box"


def _observation(backend):
    """A random observation of the sizes the policy takes."""
    from skipvla_ros.vla.backends import Observation

    rng = np.random.default_rng(0)
    shapes = {key: shape for key, shape, is_image in backend.inputs.values() if is_image}
    return Observation({k: rng.integers(0, 256, (s[1], s[2], 3), dtype=np.uint8) for k, s in shapes.items()},
                       rng.uniform(-0.5, 0.5, 7))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench vla", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="10 queries of each kind instead of 50")
    parser.add_argument("--queries", type=int, default=None, help="queries of each kind")
    parser.add_argument("--policy", default="", help="lerobot checkpoint folder (default: build the tiny SmolVLA)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch threads of both the raw call and the node (0: torch's default; on a loaded"
                             " 2-core machine more than 1 thread oversubscribes and costs 5-10x)")
    args = parser.parse_args(argv)
    n = args.queries or (10 if args.quick else 50)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from diagnostic_msgs.msg import DiagnosticStatus
    from sensor_msgs.msg import Image, JointState
    from std_msgs.msg import Float32MultiArray, Header, String
    from trajectory_msgs.msg import JointTrajectory

    from skipvla_ros import conversions, topics
    from skipvla_ros.core import robot_model
    from skipvla_ros.nodes.vla import CAMERA_TOPICS
    from skipvla_ros.runner import Graph
    from skipvla_ros.vla.backends import make_backend
    from skipvla_ros.vla.tiny_policy import build_tiny_smolvla

    work = tempfile.mkdtemp(prefix="skipvla_bench_vla_")
    policy = args.policy or str(build_tiny_smolvla(os.path.join(work, "tiny")))
    raw = make_backend("lerobot", policy_path=policy, device=args.device, torch_threads=args.torch_threads)
    label = f"tiny SmolVLA (random weights, {raw.n_parameters} parameters)" if not args.policy else raw.describe()
    obs = _observation(raw)

    node_params = {"backend": "lerobot", "policy_path": policy, "device": args.device, "torch_threads": args.torch_threads,
                   "max_obs_age_s": 0.0, "task": TASK}
    times = {"raw": [], "node": [], "raw_features": [], "node_features": [], "in_node": [], "in_node_features": []}
    with Graph("sim.yaml", log_dir=os.path.join(work, "logs"), overrides={"vla": node_params}) as graph:
        graph.start("vla")
        with graph.client("bench_vla") as ros:
            pubs = {cam: ros.publisher(CAMERA_TOPICS[cam], Image, qos="sensor") for cam in raw.cameras}
            js_pub = ros.publisher(topics.JOINT_STATES, JointState)
            requests = {False: ros.publisher(topics.VLA_REQUEST, Header, qos="events"),
                        True: ros.publisher(topics.VLA_FEATURES_REQUEST, Header, qos="events")}
            chunks = ros.subscribe(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events", maxlen=4)
            latents = ros.subscribe(topics.VLA_LATENT, Float32MultiArray, qos="events", maxlen=4)
            status = ros.subscribe(topics.VLA_STATUS, DiagnosticStatus, qos="events", maxlen=8)
            ros.publisher(topics.TASK, String, qos="latched").publish(String(data=TASK))
            for pub in (*pubs.values(), js_pub, *requests.values()):
                ros.wait_for_subscribers(pub, timeout=60)

            def node_query(request_id: str, features: bool) -> tuple[float, float]:
                """(request to result [s], the node's own compute for it [s])"""
                stamp = ros.now().to_msg()  # a fresh observation before each query, as camera_bridge streams
                js_pub.publish(conversions.joint_state_msg(robot_model.ALL_JOINTS, obs.state, np.zeros(7), stamp))
                for cam, pub in pubs.items():
                    pub.publish(conversions.image_to_msg(obs.images[cam], "rgb8", stamp, cam))
                time.sleep(0.05)
                t0 = time.perf_counter()
                requests[features].publish(Header(frame_id=request_id, stamp=ros.now().to_msg()))
                if features:
                    latents.wait(lambda m: conversions.latent_arrays(m)[1] == request_id, timeout=60, new=True)
                else:
                    chunks.wait(lambda m: m.header.frame_id == request_id, timeout=60, new=True)
                elapsed = time.perf_counter() - t0
                done = status.wait(lambda m: m.hardware_id == request_id, timeout=10)
                compute_ms = next(float(kv.value) for kv in done.values if kv.key == "compute_ms")
                return elapsed, compute_ms * 1e-3

            for i in range(-2, n):  # two warm-up rounds
                line = []
                for features in (False, True):
                    t0 = time.perf_counter()
                    (raw.features if features else raw.chunk)(obs, TASK)
                    t_raw = time.perf_counter() - t0
                    t_node, t_compute = node_query(f"bench{i}{'f' if features else 'c'}", features)
                    if i >= 0:
                        suffix = "_features" if features else ""
                        times["raw" + suffix].append(t_raw * 1e3)
                        times["node" + suffix].append(t_node * 1e3)
                        times["in_node" + suffix].append((t_node - t_compute) * 1e3)
                    line.append(f"{'features' if features else 'chunk'} raw {t_raw * 1e3:.1f} ms node"
                                f" {t_node * 1e3:.1f} ms")
                print(f"[bench vla] {i + 1}/{n}: " + ", ".join(line), file=sys.stderr, flush=True)

    def p(key, q=50):
        return round(float(np.percentile(times[key], q)), 2)

    tokens = raw.features(obs, TASK).tokens
    print(json.dumps({
        "bench": "vla", "raw_ms_p50": p("raw"), "node_ms_p50": p("node"),
        "overhead": round(p("node") / p("raw") - 1.0, 4), "policy": label,
        "raw_ms_p95": p("raw", 95), "node_ms_p95": p("node", 95),
        "features_raw_ms_p50": p("raw_features"), "features_node_ms_p50": p("node_features"),
        "features_overhead": round(p("node_features") / p("raw_features") - 1.0, 4),
        # Paired, immune to load drift: per query, the node's end-to-end time minus its own backend compute.
        "node_added_ms_p50": p("in_node"), "features_node_added_ms_p50": p("in_node_features"),
        "K": raw.chunk_size, "A": raw.action_dim, "tokens": list(tokens.shape), "queries": n,
        "device": args.device, "torch_threads": args.torch_threads or "default",
    }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
