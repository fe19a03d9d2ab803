"""``skipvla bench soak``: the whole graph of config/sim.yaml (every node, the recorder included) running
episodes back to back for ``--minutes``, on the PyBullet stand-in with the scripted-expert VLA stand-in.

Reports per node the resident memory (RSS of the node's process and its children, psutil) at the start (after
a warm-up episode) and at the end, and its growth; node crashes (a crashed node is counted and started
again); camera frames that never became an observation set (sim_arm's frames against camera_bridge's sets,
and camera_bridge's rejections); episodes, successes, faults the arbiter recovered from, and the records the
recorder wrote. Goal: 30 minutes with RSS growth <= 5 % and no crash. ``--quick``: 3 minutes (``make bench``).
Last line: ``{"bench": "soak", "minutes": ..., "rss_growth_max": ..., "crashes": ..., "episodes": ..., ...}``.

The graph needs a tiny policy and a trained scorer: ``--policy``/``--scorer``, or the demo's assets
(``skipvla_ros.assets.ensure_demo_assets``, built once and cached).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

SAMPLE_PERIOD_S = 5.0


def node_rss(pid: int) -> int:
    """RSS [bytes] of a process and its children (sim_arm's render worker), 0 once it is gone."""
    import psutil

    try:
        proc = psutil.Process(pid)
        return proc.memory_info().rss + sum(c.memory_info().rss for c in proc.children(recursive=True))
    except psutil.Error:
        return 0


class Sampler(threading.Thread):
    """RSS of every node of a graph each SAMPLE_PERIOD_S, in the background."""

    def __init__(self, graph):
        super().__init__(daemon=True)
        self.graph, self.samples, self.stop = graph, {}, threading.Event()

    def run(self) -> None:
        while not self.stop.wait(SAMPLE_PERIOD_S):
            self.sample()

    def sample(self) -> None:
        now = time.monotonic()
        for name, node in list(self.graph.nodes.items()):
            rss = node_rss(node.process.pid)
            if rss:
                self.samples.setdefault(name, []).append((now, node.process.pid, rss))

    def growth(self, since: float) -> dict:
        """Per node: RSS [MB] at the start (the median of the first three samples after ``since``) and at the
        end (of the last three), of the node's last process, and the growth between them."""
        out = {}
        for name, samples in self.samples.items():
            pid = samples[-1][1]
            mine = [rss for t, p, rss in samples if p == pid and t >= since]
            if len(mine) < 2:
                continue
            start, end = statistics.median(mine[:3]), statistics.median(mine[-3:])
            out[name] = {"start_mb": round(start / 2**20, 1), "end_mb": round(end / 2**20, 1),
                         "growth": round(end / start - 1.0, 4), "samples": len(mine)}
        return out


def diagnostics_counts(values: dict[str, dict]) -> dict:
    sim, bridge, arbiter = (values.get(name, {}) for name in ("sim_arm", "camera_bridge", "arbiter"))
    return {"camera_frames": int(sim.get("camera_frames", 0)), "sets": int(bridge.get("published_sets", 0)),
            "rejected": int(bridge.get("rejected_total", 0)), "driver_rejected": int(sim.get("rejected_commands", 0)),
            "arbiter_rejected": int(arbiter.get("rejected_total", 0))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 minutes (make bench)")
    parser.add_argument("--minutes", type=float, default=None, help="how long (default 30, --quick 3)")
    parser.add_argument("--task", default="single", choices=("single", "multi", "stack"))
    parser.add_argument("--mode", default="skipvla", choices=("skipvla", "vla_only", "height"))
    parser.add_argument("--latency", type=float, default=0.25, help="emulated VLA latency of the stand-in [s]")
    parser.add_argument("--policy", default=None, help="tiny SmolVLA checkpoint folder (default: the demo's)")
    parser.add_argument("--scorer", default=None, help="trained scorer folder (default: the demo's)")
    parser.add_argument("--seed", type=int, default=500, help="layout seed of the first episode")
    parser.add_argument("--out", default=None, help="node logs and episode records here (default: a temp folder,"
                        " removed unless --keep)")
    parser.add_argument("--keep", action="store_true", help="keep the logs and records")
    args = parser.parse_args(argv)
    minutes = args.minutes if args.minutes is not None else (3.0 if args.quick else 30.0)

    from diagnostic_msgs.msg import DiagnosticArray

    from skipvla_ros import experiment, recording, topics
    from skipvla_ros.episodes import EpisodeRunner, EpisodeTimeout, task_readers
    from skipvla_ros.runner import Graph, node_names

    if bool(args.policy) != bool(args.scorer):
        parser.error("give both --policy and --scorer, or neither (the demo's assets)")
    if args.policy:
        assets = {"policy": Path(args.policy).expanduser(), "scorer": Path(args.scorer).expanduser()}
    else:
        from skipvla_ros.assets import ensure_demo_assets

        assets = ensure_demo_assets()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="skipvla_bench_soak_"))
    records = out / "episodes"
    overrides = experiment.graph_overrides(assets, args.task, args.latency, args.seed)
    overrides["arbiter"] = {**overrides.get("arbiter", {}), "mode": args.mode}
    overrides["recorder"] = {"output_dir": str(records)}
    log = lambda text: print(f"[soak] {text}", file=sys.stderr, flush=True)  # noqa: E731

    result = {"bench": "soak", "minutes": None, "rss_growth_max": None, "crashes": 0, "episodes": 0}
    crashes: dict[str, int] = {}
    episodes = []
    with Graph("sim.yaml", log_dir=out / "logs", overrides=overrides) as graph:
        names = node_names(graph.params_file)
        log(f"starting {', '.join(names)} (ROS_DOMAIN_ID {graph.domain_id}; logs in {out / 'logs'})")
        graph.start_all(names, timeout=180.0)
        experiment.wait_ready(graph)
        sampler = Sampler(graph)
        with graph.client("bench_soak") as ros:
            diagnostics = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=500)
            latest: dict[str, dict] = {}

            def snapshot() -> dict:
                for msg in diagnostics.messages:
                    for status in msg.status:
                        latest[status.name.split(":")[0].strip()] = {kv.key: kv.value for kv in status.values}
                diagnostics.clear()
                return diagnostics_counts(latest)

            runner = EpisodeRunner(ros, task_readers(graph))
            timeout = experiment.TIMEOUTS[args.task] + 30.0
            first = runner.run(experiment.TASKS[args.task], timeout_s=timeout)  # warm-up: caches, allocators
            log(f"warm-up episode: {first.result} in {first.wall_s:.1f} s")
            since = time.monotonic()
            sampler.sample()          # the start sample: at or after ``since``, so growth() counts it
            counts0 = snapshot()
            sampler.start()
            deadline = since + minutes * 60.0
            unended = 0
            while time.monotonic() < deadline:
                try:
                    record = runner.run(experiment.TASKS[args.task], timeout_s=timeout)
                except EpisodeTimeout as exc:   # begun, so recorded (not a task no node took)
                    log(f"episode did not end: {exc}")
                    record, unended = None, unended + 1
                except TimeoutError as exc:
                    log(f"episode did not begin: {exc}")
                    record = None
                if record is not None:
                    episodes.append(record)
                    log(f"episode {len(episodes)}: {record.result} in {record.wall_s:.1f} s,"
                        f" {record.vla_queries} VLA queries, faults {record.metrics.get('faults', 0)}"
                        f" ({(deadline - time.monotonic()) / 60:.1f} min to go)")
                for name, code in graph.crashed().items():
                    crashes[name] = crashes.get(name, 0) + 1
                    log(f"node {name} exited with code {code}: counted, started again")
                    graph.nodes.pop(name)
                    graph.start(name, timeout=180.0)
            elapsed = time.monotonic() - since
            sampler.stop.set()
            sampler.join()
            sampler.sample()
            counts1 = snapshot()
        growth = sampler.growth(since)

    frames = counts1["camera_frames"] - counts0["camera_frames"]
    sets = counts1["sets"] - counts0["sets"]
    folders = sorted(p for p in records.iterdir() if p.is_dir() and p.name.startswith("ep")) if records.is_dir() else []
    complete = [p for p in folders if recording.is_complete(p) and (p / "summary.json").is_file()]
    results = [r.result for r in episodes]
    successes = [r.wall_s for r in episodes if r.success]
    result.update({
        "minutes": round(elapsed / 60.0, 2),
        "rss_growth_max": max((g["growth"] for g in growth.values()), default=None),
        "crashes": sum(crashes.values()), "episodes": len(episodes),
        "successes": results.count("success"), "results": {r: results.count(r) for r in sorted(set(results))},
        "faults": sum(int(r.metrics.get("faults", 0)) for r in episodes),
        # over the successes, as the e2e table and report have it
        "wall_s_median": round(statistics.median(successes), 2) if successes else None,
        "camera_frames": frames, "dropped_frames": max(frames - sets, 0),
        "dropped_frame_rate": round(max(frames - sets, 0) / frames, 4) if frames else None,
        "camera_bridge_rejected": counts1["rejected"] - counts0["rejected"],
        # what the arbiter refused to forward (chunks starting away from the arm, ...) and what still reached
        # the driver and was rejected there
        "arbiter_rejected": counts1["arbiter_rejected"] - counts0["arbiter_rejected"],
        "driver_rejected": counts1["driver_rejected"] - counts0["driver_rejected"],
        # every episode the arbiter began, the warm-up and those that did not end in time included (the recorder
        # writes a folder for each)
        "records": len(folders), "records_expected": len(episodes) + unended + 1, "records_complete": len(complete),
        "crashed_nodes": crashes, "rss": growth,
        "task": args.task, "mode": args.mode, "latency_s": args.latency, "load_avg_1m": round(os.getloadavg()[0], 2),
        "note": "PyBullet arm and scripted-expert VLA are stand-ins",
    })
    if not args.keep and not args.out:
        shutil.rmtree(out, ignore_errors=True)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
