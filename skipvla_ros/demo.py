"""``skipvla demo`` (README's first command, via ``make demo``): SkipVLA against the VLA alone on the whole
graph on the PyBullet stand-in, and what happened.

It brings up ``sim_arm`` (the PyBullet YAM stand-in), ``camera_bridge``, ``box_detector``, ``vla`` (the
``scripted`` backend: the scripted sim expert as a STAND-IN for the VLA's actions, with an emulated
latency, and VL tokens from a tiny SmolVLA built offline), ``planner`` (with a scorer trained on recorded
stand-in demonstrations) and ``arbiter``; runs episodes of ``single`` in ``skipvla`` mode and in
``vla_only`` mode; prints a table like the paper's and writes a CDF plot of success against wall-clock
budget. The first run builds the tiny policy, records demonstrations, labels and trains the scorer (with
progress bars; about 30 min on 2 cores) and caches them; later runs reuse the cache.

``--expert``: only ``sim_arm``, driven by the scripted sim expert (a stand-in for a VLA) through the
topics, episode after episode (no assets to build).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--expert", action="store_true", help="only the stand-in arm, driven by the scripted expert")
    parser.add_argument("--task", default="single", choices=("single", "multi", "stack"))
    parser.add_argument("--episodes", type=int, default=3, help="episodes per mode")
    parser.add_argument("--modes", default="skipvla,vla_only", type=_modes,
                        help="arbiter modes to compare (comma-separated)")
    parser.add_argument("--latency", type=float, default=0.25, help="emulated VLA latency of the stand-in [s]")
    parser.add_argument("--seed", type=int, default=1000,
                        help="layout seed before the first episode (the demo scorer trained on seeds from 0)")
    parser.add_argument("--out", default="out/demo", help="folder for the CDF plot and the node logs")
    parser.add_argument("--cache", default=None, help="asset cache (default ~/.cache/skipvla_ros/demo)")


def _modes(text: str) -> list[str]:
    """``--modes``, each checked when the arguments are read (not after the assets are built)."""
    from skipvla_ros.experiment import arbiter_params

    modes = text.split(",")
    for mode in modes:
        try:
            arbiter_params(mode)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return modes


def run_cli(args) -> int:
    return run_expert(args) if args.expert else run_full(args)


def run_expert(args) -> int:
    import statistics

    from skipvla_ros.runner import Graph
    from skipvla_ros.standins.expert_driver import ExpertDriver

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_dir = Path(tempfile.mkdtemp(prefix="logs_", dir=out))
    print(f"skipvla demo: the PyBullet YAM stand-in driven by the scripted sim expert (a stand-in for a VLA)"
          f" through the topics, task {args.task!r}, {args.episodes} episodes; node logs in {log_dir}", flush=True)
    results = []
    with Graph("sim.yaml", log_dir=log_dir, overrides={"sim_arm": {"task": args.task, "seed": args.seed}}) as graph:
        graph.start("sim_arm")
        with graph.client("skipvla_demo") as ros:
            driver = ExpertDriver(ros, task=args.task)
            for i in range(args.episodes):
                r = driver.run_episode(timeout_s=90.0)
                results.append(r)
                print(f"  episode {i + 1}: {'success' if r.success else 'FAILED '}  {r.wall_s:6.1f} s"
                      f"  {r.chunks:3d} chunks  ({r.reset_message})", flush=True)
    walls = [r.wall_s for r in results if r.success]
    summary = f"success {len(walls)}/{len(results)}"
    if walls:
        std = statistics.stdev(walls) if len(walls) > 1 else 0.0
        summary += (f", wall time {statistics.mean(walls):.1f} ± {std:.1f} s (median {statistics.median(walls):.1f} s)"
                    " over successful episodes")
    print(f"scripted expert on the PyBullet stand-in: {summary}", flush=True)
    return 0 if walls else 1


def run_full(args) -> int:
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
        try:
            rows, aborted = experiment.run_modes(graph, args.task, args.modes, args.episodes, args.latency), None
        except experiment.ExperimentAborted as exc:
            rows, aborted = exc.rows, exc
    print()
    print(experiment.table(rows))
    plot = experiment.cdf_plot(rows, out / f"cdf_{args.task}.png",
                               f"PyBullet YAM stand-in, scripted-expert VLA stand-in, latency {args.latency:.2f} s")
    if plot is not None:
        print(f"\nCDF of success against wall-clock budget: {plot}")
    if aborted is not None:
        print(f"\nskipvla demo: ABORTED {aborted}", flush=True)
        return 1
    return 0 if all(row.successes for row in rows) else 1
