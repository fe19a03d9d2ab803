"""``skipvla demo`` (README's first command, via ``make demo``): run the graph on the PyBullet stand-in and
print what happened.

Today it starts ``sim_arm`` (the PyBullet YAM stand-in) and drives it with the scripted sim expert (a
stand-in for a VLA) through the topics, episode after episode, printing each episode and a summary. The
arbiter issue replaces the expert loop with the full SkipVLA graph against the VLA-only baseline.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="single", choices=("single", "multi", "stack"))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--timeout", type=float, default=60.0, help="per episode [s]")
    parser.add_argument("--config", default="sim.yaml", help="params file of the graph")
    parser.add_argument("--log-dir", default=None, help="node logs (default: a temporary folder)")


def run_cli(args) -> int:
    from skipvla_ros.runner import Graph
    from skipvla_ros.standins.expert_driver import ExpertDriver

    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="skipvla_demo_"))
    print(f"skipvla demo: PyBullet YAM stand-in driven by the scripted sim expert (a stand-in for a VLA),"
          f" task {args.task!r}, {args.episodes} episodes; node logs in {log_dir}", flush=True)
    results = []
    with Graph(args.config, log_dir=log_dir, overrides={"sim_arm": {"task": args.task}}) as graph:
        graph.start("sim_arm")
        with graph.client("skipvla_demo") as ros:
            driver = ExpertDriver(ros, task=args.task)
            for i in range(args.episodes):
                r = driver.run_episode(timeout_s=args.timeout)
                results.append(r)
                print(f"  episode {i + 1}: {'success' if r.success else 'FAILED '}  {r.wall_s:6.1f} s"
                      f"  {r.chunks:3d} chunks  ({r.reset_message})", flush=True)
    ok = [r for r in results if r.success]
    walls = [r.wall_s for r in ok]
    summary = f"success {len(ok)}/{len(results)}"
    if walls:
        std = statistics.stdev(walls) if len(walls) > 1 else 0.0
        summary += (f", wall time {statistics.mean(walls):.1f} ± {std:.1f} s"
                    f" (median {statistics.median(walls):.1f} s) over successful episodes")
    print(f"scripted expert on the stand-in: {summary}", flush=True)
    return 0 if ok else 1
