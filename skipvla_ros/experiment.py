"""SkipVLA against the VLA alone on the PyBullet stand-in: run episodes of the whole graph in each indicator
mode, tabulate them like the paper's tables, and plot success against wall-clock budget (the paper's CDF
figure). ``skipvla demo`` and ``skipvla bench e2e`` are thin over it.

Fairness: every mode runs on the same graph with the same stand-in VLA (the scripted expert behind the
``vla`` node's ``scripted`` backend: same emulated latency, chunk size, n_action_steps, control rate and
expert speed) and the same layouts (the stand-in restarts at the same seed for each mode); only the
arbiter's ``mode`` differs. A VLA query is any forward pass: chunk requests and
features-only requests (the planner's) both count.
"""

from __future__ import annotations

import re
import statistics
from dataclasses import dataclass
from pathlib import Path

from skipvla_ros import topics
from skipvla_ros.episodes import EpisodeRecord, EpisodeRunner, task_readers
from skipvla_ros.runner import Graph

TASKS = {"single": "put the red block in the box", "multi": "put the red block and the blue block in the box",
         "stack": "stack the blocks into a tower"}
TIMEOUTS = {"single": 90.0, "multi": 120.0, "stack": 120.0}   # the paper's real-world timeouts [s]
NODES = ("sim_arm", "camera_bridge", "box_detector", "vla", "planner", "arbiter")


def graph_overrides(assets: dict, task: str, latency_s: float, seed: int) -> dict[str, dict]:
    """Parameters that make config/sim.yaml the experiment's graph (assets: ``policy`` and ``scorer``)."""
    return {
        "sim_arm": {"task": task, "seed": seed},
        "vla": {"backend": "scripted", "feature_policy_path": str(assets["policy"]), "latency_s": float(latency_s)},
        "planner": {"scorer_path": str(assets["scorer"])},
        "arbiter": {"timeout_s": TIMEOUTS[task]},
    }


@dataclass
class Row:
    task: str
    mode: str
    latency_s: float | None      # the emulated VLA latency [s]; None: not emulated (recorded episodes)
    records: list[EpisodeRecord]

    @property
    def successes(self) -> list[EpisodeRecord]:
        return [r for r in self.records if r.success]

    @property
    def sr(self) -> float:
        return len(self.successes) / len(self.records) if self.records else 0.0

    def _stat(self, values: list[float], fn) -> float | None:
        return fn(values) if values else None

    @property
    def wall(self) -> list[float]:
        return [r.wall_s for r in self.successes]

    @property
    def queries(self) -> list[int]:
        return [r.vla_queries for r in self.successes]

    @property
    def planner_share(self) -> float | None:
        shares = [float(r.metrics.get("planner_share", 0.0)) for r in self.successes]
        return statistics.mean(shares) if shares else None

    def _median_of(self, key: str) -> float | None:
        return self._stat([float(r.metrics.get(key, "nan")) for r in self.successes], statistics.median)

    def summary(self) -> dict:
        return {"sr": round(self.sr, 3), "n": len(self.records),
                "wall_s_median": _round(self._stat(self.wall, statistics.median)),
                "wall_s_mean": _round(self._stat(self.wall, statistics.mean)),
                "queries_median": _round(self._stat(self.queries, statistics.median)),
                "planner_share": _round(self.planner_share),
                # the emulated latency plus the stand-in's real compute (its VL tokens) and the transport
                "chunk_latency_s_median": _round(self._median_of("vla_chunk_latency_mean_s")),
                "time_planner_s_median": _round(self._median_of("time_planner_s")),
                "time_vla_s_median": _round(self._median_of("time_vla_s"))}


def _round(x, n=3):
    return None if x is None else round(float(x), n)


def wait_ready(graph: Graph, nodes=("vla", "box_detector", "planner"), timeout: float = 180.0) -> None:
    """Wait until each node has published its first ``/diagnostics`` status: a node is in the ROS graph
    before it has loaded its model (the VLA policy takes 10-20 s here)."""
    import time

    from diagnostic_msgs.msg import DiagnosticArray

    with graph.client("experiment_ready") as ros:
        diagnostics = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events")
        deadline = time.monotonic() + timeout
        waiting = set(nodes)
        while waiting:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no /diagnostics from {sorted(waiting)} within {timeout:.0f} s; see {graph.log_dir}")
            check_alive(graph)
            try:
                msg = diagnostics.wait(timeout=1.0, new=True)
            except TimeoutError:
                continue
            waiting -= {s.name.split(":")[0].strip() for s in msg.status}


def arbiter_params(mode: str) -> dict:
    """The arbiter's parameters of an experiment mode: an indicator mode (``skipvla``, ``vla_only``,
    ``height``), with ``+hiding`` for latency hiding on or ``-hiding`` for it off (else the default)."""
    from skipvla_ros.core.indicator import KINDS

    for suffix, on in (("+hiding", True), ("-hiding", False)):
        if mode.endswith(suffix) and mode[: -len(suffix)] in KINDS:
            return {"mode": mode[: -len(suffix)], "latency_hiding": on}
    if mode not in KINDS:
        raise ValueError(f"unknown mode {mode!r}: one of {KINDS}, optionally with +hiding or -hiding")
    return {"mode": mode}


class ExperimentAborted(RuntimeError):
    """A run that could not go on: a node of the graph exited, a node did not come back up, or an episode
    never ended. ``rows``: what was measured before it (the mode it happened in holds the episodes it
    finished)."""

    def __init__(self, reason: str, rows: list[Row]):
        super().__init__(reason)
        self.rows = rows


def check_alive(graph: Graph) -> None:
    """Raise when a node of ``graph`` has exited, with the end of its log."""
    crashed = graph.crashed()
    if crashed:
        logs = "".join(f"\n----- {name} (exit code {code}), last lines -----\n" + _log_tail(graph, name)
                       for name, code in crashed.items())
        raise RuntimeError(f"node(s) exited: {crashed}; logs in {graph.log_dir}{logs}")


def _log_tail(graph: Graph, name: str, lines: int = 15) -> str:
    path = graph.nodes[name].log_path
    if path is None or not path.is_file():
        return "(no log file)\n"
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) + "\n"


def run_modes(graph: Graph, task: str, modes: list[str], episodes: int, latency_s: float, log=print) -> list[Row]:
    """Episodes of ``task`` in each mode (:func:`arbiter_params`) on a running graph; the arbiter is
    restarted per mode with that mode's parameters alone (on top of the graph's own overrides: none of one
    mode's carry over into the next), and so is the stand-in arm (at its first seed again): every mode gets
    the same layouts. Every mode is checked before the first episode. A node that exits, or an episode
    that never ends, raises :class:`ExperimentAborted` with the rows measured so far."""
    mode_params = {mode: arbiter_params(mode) for mode in modes}
    base = dict(graph.overrides.get("arbiter", {}))
    rows: list[Row] = []
    for k, mode in enumerate(modes):
        records: list[EpisodeRecord] = []
        where = f"{task} {mode} latency {latency_s:g} s"
        try:
            graph.stop("arbiter")
            graph.overrides["arbiter"] = {**base, **mode_params[mode]}
            if k:
                graph.stop("sim_arm")
                graph.start("sim_arm")
            graph.start("arbiter")
            rows.append(Row(task, mode, latency_s, records))
            with graph.client("experiment_" + re.sub(r"\W", "_", mode)) as ros:
                runner = EpisodeRunner(ros, task_readers(graph), check=lambda: check_alive(graph))
                for i in range(episodes):
                    where = f"{task} {mode} latency {latency_s:g} s, episode {i + 1}/{episodes}"
                    record = runner.run(TASKS[task], timeout_s=TIMEOUTS[task] + 30.0)
                    records.append(record)
                    log(f"  {task:6s} {mode:8s} latency {latency_s:.2f} s  episode {i + 1}/{episodes}:"
                        f" {record.result:8s} {record.wall_s:6.1f} s  {record.vla_queries:3d} VLA queries"
                        f"  planner share {float(record.metrics.get('planner_share', 0)):.2f}  ({record.layout})")
        except (TimeoutError, RuntimeError) as exc:
            raise ExperimentAborted(f"{where}: {exc}", rows) from exc
    return rows


def table(rows: list[Row]) -> str:
    """The paper's table: SR, wall time mean ± std (median) and VLA queries over successful episodes."""
    lines = [f"{'task':8s} {'policy':10s} {'SR':>7s}  {'wall clock time (s)':>24s}  {'VLA queries':>18s}"
             f"  {'planner share':>13s}", "-" * 90]
    for row in rows:
        wall, q = row.wall, row.queries
        wall_s = (f"{statistics.mean(wall):6.2f} ± {statistics.stdev(wall) if len(wall) > 1 else 0:5.2f}"
                  f" ({statistics.median(wall):5.2f})") if wall else "-"
        q_s = (f"{statistics.mean(q):5.1f} ± {statistics.stdev(q) if len(q) > 1 else 0:4.1f}"
               f" ({statistics.median(q):4.1f})") if q else "-"
        share = f"{row.planner_share:.2f}" if row.planner_share is not None else "-"
        lines.append(f"{row.task:8s} {row.mode:10s} {len(row.successes):3d}/{len(row.records):<3d}  {wall_s:>24s}"
                     f"  {q_s:>18s}  {share:>13s}")
    return "\n".join(lines)


def cdf_plot(rows: list[Row], path: str | Path, title: str) -> Path | None:
    """Success rate against wall-clock budget, one panel per task, one line per mode; None without rows (a
    run aborted before its first mode ran)."""
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(dict.fromkeys(r.task for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for row in (r for r in rows if r.task == task):
            wall = sorted(row.wall)
            if not wall:
                continue
            budgets = np.linspace(0, max(wall) * 1.1, 200)
            rate = [100.0 * sum(w <= b for w in wall) / len(row.records) for b in budgets]
            ax.plot(budgets, rate, label=f"{row.mode} ({len(row.successes)}/{len(row.records)})")
        ax.set_title(f"{task}: {TASKS[task]}" if task in TASKS else task, fontsize=9)
        ax.set_xlabel("wall-clock budget (s)")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
