"""``skipvla demo`` (README's first command, via ``make demo``): the whole graph on the PyBullet stand-in,
SkipVLA against the VLA alone, and what happened.

It brings up ``sim_arm`` (the PyBullet YAM stand-in), ``camera_bridge``, ``box_detector``, ``vla`` (the
``scripted`` backend: the scripted sim expert as a STAND-IN for the VLA's actions, with an emulated
latency, and VL tokens from a tiny SmolVLA built offline), ``planner`` (with a scorer trained on recorded
stand-in demonstrations) and ``arbiter``; runs episodes of ``single`` in ``skipvla`` mode and in
``vla_only`` mode; prints a table like the paper's and writes a CDF plot of success against wall-clock
budget. The first run builds the tiny policy, records demonstrations, labels and trains the scorer (with
progress bars) and caches them; later runs reuse the cache.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="single", choices=("single", "multi", "stack"))
    parser.add_argument("--episodes", type=int, default=3, help="episodes per mode")
    parser.add_argument("--modes", default="skipvla,vla_only", help="arbiter modes to compare")
    parser.add_argument("--latency", type=float, default=0.25, help="emulated VLA latency of the stand-in [s]")
    parser.add_argument("--seed", type=int, default=100, help="layout seed before the first episode")
    parser.add_argument("--out", default="out/demo", help="folder for the CDF plot and the node logs")
    parser.add_argument("--cache", default=None, help="asset cache (default ~/.cache/skipvla_ros/demo)")


def run_cli(args) -> int:
    from skipvla_ros import experiment
    from skipvla_ros.assets import ensure_demo_assets
    from skipvla_ros.runner import Graph

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("skipvla demo on the PyBullet YAM stand-in. The VLA's actions come from the scripted sim expert"
          f" (a stand-in, emulated latency {args.latency:.2f} s); its VL tokens from a tiny SmolVLA built offline."
          " Nothing here is a result of the real arm or of a real VLA.", flush=True)
    assets = ensure_demo_assets(args.cache)
    log_dir = Path(tempfile.mkdtemp(prefix="logs_", dir=out))
    overrides = experiment.graph_overrides(assets, args.task, args.latency, args.seed)
    with Graph("sim.yaml", log_dir=log_dir, overrides=overrides) as graph:
        print(f"starting {', '.join(experiment.NODES)} (ROS_DOMAIN_ID {graph.domain_id}; logs in {log_dir})",
              flush=True)
        graph.start_all([n for n in experiment.NODES if n != "arbiter"], timeout=180.0)
        experiment.wait_ready(graph)
        rows = experiment.run_modes(graph, args.task, args.modes.split(","), args.episodes, args.latency)
    print()
    print(experiment.table(rows))
    plot = experiment.cdf_plot(rows, out / f"cdf_{args.task}.png",
                               f"PyBullet YAM stand-in, scripted-expert VLA stand-in, latency {args.latency:.2f} s")
    print(f"\nCDF of success against wall-clock budget: {plot}")
    return 0 if all(row.successes for row in rows) else 1
