"""``skipvla bench e2e``: SkipVLA against the VLA alone (and the height ablation) on the whole graph, on the
PyBullet YAM stand-in with the scripted-expert VLA stand-in.

Full mode: the three tasks and the three modes at an emulated VLA latency of 0.25 s, >= 20 episodes each;
``single`` and ``multi`` also at 0.05 and 1.0 s, >= 5 episodes each (speedup against latency). Goal at
0.25 s: VLA-only over SkipVLA median wall time >= 3x on ``single`` and >= 2x on ``multi``, median VLA
queries >= 2.5x fewer, success rate not lower on any task. ``--quick``: ``single`` only, 0.25 s, 3 episodes
per mode. Last line: ``{"bench": "e2e", "hover_clearance_m": ..., "latency_s": {"0.25": {"single":
{"skipvla": {"sr": ..., "wall_s_median": ..., "queries_median": ..., "planner_share": ...}, ...}}}, "aborted":
[...]}``. A task whose graph lost a node (or whose episode never ended) is listed under ``aborted`` with the
reason; its rows hold the episodes it finished, the other tasks still run, and the exit code is 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

MODES = ("skipvla", "vla_only", "height")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench e2e", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per task and mode at 0.25 s")
    parser.add_argument("--sweep-episodes", type=int, default=5, help="episodes per task and mode at 0.05 / 1.0 s")
    parser.add_argument("--tasks", default=None, help="only these tasks (comma-separated; a partial run)")
    parser.add_argument("--modes", default=None, help="these modes instead (comma-separated; e.g. skipvla+hiding,"
                        "skipvla-hiding measures latency hiding)")
    parser.add_argument("--latencies", default=None, help="only these emulated latencies [s] (comma-separated)")
    parser.add_argument("--out", default="out/bench_e2e", help="CDF plots and node logs")
    parser.add_argument("--cache", default=None, help="asset cache (default ~/.cache/skipvla_ros/demo)")
    parser.add_argument("--policy", default=None, help="the VLA checkpoint the VL tokens come from, with --scorer"
                        " (default: the demo's tiny SmolVLA)")
    parser.add_argument("--scorer", default=None, help="a scorer trained on --policy's tokens (skipvla train-scorer;"
                        " default: the demo's, trained on single), or one per task: single=DIR,multi=DIR,stack=DIR")
    args = parser.parse_args(argv)

    from skipvla_ros import experiment
    from skipvla_ros.assets import ensure_demo_assets
    from skipvla_ros.runner import Graph, node_params

    if args.quick:
        plan = [(0.25, ("single",), ("skipvla", "vla_only"), args.episodes or 3)]
    else:
        n = args.episodes or 20
        plan = [(0.25, ("single", "multi", "stack"), MODES, n),
                (0.05, ("single", "multi"), MODES, args.sweep_episodes),
                (1.0, ("single", "multi"), MODES, args.sweep_episodes)]
    if args.tasks or args.modes or args.latencies:     # a partial run
        tasks_only = args.tasks.split(",") if args.tasks else None
        latencies = [float(x) for x in args.latencies.split(",")] if args.latencies else None
        plan = [(latency, tuple(t for t in tasks if tasks_only is None or t in tasks_only),
                 tuple(args.modes.split(",")) if args.modes else modes, n)
                for latency, tasks, modes, n in plan if latencies is None or latency in latencies]
        plan = [step for step in plan if step[1]]
    for mode in {m for _, _, modes, _ in plan for m in modes}:
        try:
            experiment.arbiter_params(mode)
        except ValueError as exc:
            parser.error(f"--modes: {exc}")
    if (args.policy is None) != (args.scorer is None):
        parser.error("--policy and --scorer go together (a scorer reads the tokens of the policy it was trained on)")
    planned_tasks = {t for _, tasks, _, _ in plan for t in tasks}
    if args.policy:
        policy = Path(args.policy).expanduser()
        try:
            scorers = scorers_by_task(args.scorer, planned_tasks)
        except ValueError as exc:
            parser.error(str(exc))
    else:
        demo = ensure_demo_assets(args.cache)
        policy, scorers = demo["policy"], {t: demo["scorer"] for t in planned_tasks}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict = {}
    aborted = []
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731  (stdout ends with the JSON line)
    for latency, tasks, modes, episodes in plan:
        for task in tasks:
            log_dir = Path(tempfile.mkdtemp(prefix=f"logs_{task}_{latency}_", dir=out))
            overrides = experiment.graph_overrides({"policy": policy, "scorer": scorers[task]}, task, latency,
                                                   seed=2000)
            with Graph("sim.yaml", log_dir=log_dir, overrides=overrides) as graph:
                graph.start_all([n for n in experiment.NODES if n != "arbiter"], timeout=180.0)
                experiment.wait_ready(graph)
                try:
                    rows = experiment.run_modes(graph, task, list(modes), episodes, latency, log=log)
                except experiment.ExperimentAborted as exc:   # the next task gets a graph of its own
                    rows = exc.rows
                    aborted.append({"latency_s": latency, "task": task, "reason": str(exc).split("\n")[0]})
                    log(f"ABORTED {exc}")
            log(experiment.table(rows))
            result.setdefault(f"{latency:g}", {})[task] = {row.mode: row.summary() for row in rows}
            experiment.cdf_plot(rows, out / f"cdf_{task}_{latency:g}.png",
                                f"PyBullet stand-in, scripted VLA stand-in, latency {latency:.2f} s")
    from skipvla_ros.nodes.planner import PlannerParams

    section = node_params("sim.yaml", "planner")
    defaults = PlannerParams()
    clearance = section.get("clearance", defaults.clearance)
    scales = {k: section.get(k, getattr(defaults, k)) for k in ("velocity_scale", "acceleration_scale")}
    print(json.dumps({"bench": "e2e", "hover_clearance_m": clearance, "planner": scales,
                      "scorer": {t: str(d) for t, d in scorers.items()}, "latency_s": result, "aborted": aborted,
                      "note": "PyBullet YAM stand-in, scripted-expert VLA stand-in with emulated latency"}), flush=True)
    return 1 if aborted else 0


def scorers_by_task(arg: str, tasks: set[str]) -> dict[str, Path]:
    """``--scorer``: one folder for every task, or ``task=DIR`` entries, comma-separated, covering ``tasks``."""
    entries = [entry.split("=", 1) for entry in arg.split(",")]
    if not all(len(entry) == 2 for entry in entries):
        return {task: Path(arg).expanduser() for task in tasks}
    scorers = {task: Path(folder).expanduser() for task, folder in entries}
    missing = sorted(tasks - set(scorers))
    if missing:
        raise ValueError(f"--scorer has no scorer for {missing}")
    return scorers


if __name__ == "__main__":
    sys.exit(main())
