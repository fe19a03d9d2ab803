"""``skipvla report EPISODES [--out DIR]``: the paper's table and CDF figure from the recorder's episodes
(the ``summary.json`` of each episode folder): how a lab compares SkipVLA with the VLA alone on its own arm.

Episodes are grouped by task and by the arbiter's indicator mode (``indicator`` in the episode's final
metrics); success is the episode's result (``/sim/task_success`` on the stand-in, the operator's
``/skipvla/episode/end`` on the robot). An episode without a final result (its recorder killed before the
episode ended) is left out and counted. Prints the table, the speedup of each mode over ``vla_only``
(median wall time over the successes), and one JSON line last.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from skipvla_ros.core.episode import RUNNING
from skipvla_ros.episodes import EpisodeRecord
from skipvla_ros.experiment import TASKS, Row, cdf_plot, table

MODE_ORDER = ("skipvla", "vla_only", "height")


def load(root: str | Path) -> tuple[list[Row], list[str]]:
    """(rows, folders left out) of the episode folders under ``root``."""
    short = {text: name for name, text in TASKS.items()}
    groups: dict[tuple[str, str], list[EpisodeRecord]] = {}
    left_out = []
    for path in sorted(Path(root).expanduser().glob("*/summary.json")):
        try:
            summary = json.loads(path.read_text())
        except (OSError, ValueError):   # cut short (a full disk): left out, named
            left_out.append(path.parent.name)
            continue
        metrics = summary.get("metrics") or {}
        result = summary.get("result") or metrics.get("result") or RUNNING
        if result == RUNNING or "wall_time_s" not in metrics:
            left_out.append(path.parent.name)
            continue
        task = summary.get("task") or metrics.get("task", "")
        record = EpisodeRecord(result == "success", result, metrics,
                               [m["mode"] for m in summary.get("modes", [])], path.parent.name)
        groups.setdefault((short.get(task, task), metrics.get("indicator", "unknown")), []).append(record)

    def order(key):
        task, mode = key
        return task, MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER), mode

    return [Row(task, mode, None, groups[task, mode]) for task, mode in sorted(groups, key=order)], left_out


def speedups(rows: list[Row]) -> dict[str, dict[str, float]]:
    """{task: {mode: median wall time of vla_only over the mode's}} for the tasks with a vla_only row."""
    out: dict[str, dict[str, float]] = {}
    for base in (r for r in rows if r.mode == "vla_only" and r.wall):
        for row in (r for r in rows if r.task == base.task and r.mode != "vla_only" and r.wall):
            median = statistics.median(row.wall)
            if median > 0:
                out.setdefault(base.task, {})[row.mode] = round(statistics.median(base.wall) / median, 3)
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episodes", help="the recorder's output_dir (one folder per episode)")
    parser.add_argument("--out", default=None, help="folder for the CDF plot (cdf.png); none: no plot")
    parser.add_argument("--title", default=None, help="the plot's title (default: the episodes folder)")


def run_cli(args) -> int:
    rows, left_out = load(args.episodes)
    if not rows:
        print(f"{args.episodes}: no finished episode (summary.json with a result) under it")
        return 1
    print(table(rows))
    gains = speedups(rows)
    for task, modes in gains.items():
        gains_text = ", ".join(f"{mode} {x:.2f}x" for mode, x in modes.items())
        print(f"{task}: speedup over vla_only (median wall time) {gains_text}")
    if left_out:
        print(f"left out (no final result): {', '.join(left_out)}")
    result = {"report": str(Path(args.episodes).expanduser()), "left_out": len(left_out), "speedup": gains,
              "rows": {}}
    for row in rows:
        result["rows"].setdefault(row.task, {})[row.mode] = row.summary()
    if args.out:
        path = cdf_plot(rows, Path(args.out) / "cdf.png", args.title or f"recorded episodes: {args.episodes}")
        result["cdf"] = str(path)
    print(json.dumps(result), flush=True)
    return 0
