"""Run episodes of a live graph from outside, the way an operator or a benchmark does: reset the stand-in
(``/sim/reset``), give the arbiter a task on ``/skipvla/task`` (which starts an episode), watch
``/skipvla/metrics`` until the episode has a result (``result`` other than ``running``: success, failure,
timeout, fault, estop, aborted; a fault the arbiter recovers from is no end), and keep its final metrics."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import String
from std_srvs.srv import Trigger

from skipvla_ros import topics
from skipvla_ros.client import RosClient
from skipvla_ros.core.episode import PLANNER, RUNNING, VLA


class EpisodeTimeout(TimeoutError):
    """An episode that began (the arbiter had its task) and gave no result in time."""


@dataclass
class EpisodeRecord:
    success: bool
    result: str
    metrics: dict
    modes: list[str] = field(default_factory=list)   # /skipvla/mode as seen on the wire, in order
    layout: str = ""

    @property
    def wall_s(self) -> float:
        return float(self.metrics.get("wall_time_s", "nan"))

    @property
    def vla_queries(self) -> int:
        return int(self.metrics.get("vla_queries", 0))


def metrics_values(msg: DiagnosticArray) -> dict | None:
    for status in msg.status:
        if status.name == "skipvla: episode":
            return {kv.key: kv.value for kv in status.values}
    return None


class EpisodeRunner:
    """``readers``: the nodes that must have the task before it counts as given (:func:`task_readers`).
    ``check``: called about once a second while an episode runs; what it raises (a node of the graph has
    exited) ends the wait at once instead of at the episode's timeout."""

    def __init__(self, ros: RosClient, readers=(), check: Callable[[], None] | None = None):
        self.ros, self.readers, self.check = ros, tuple(readers), check
        self.modes = ros.subscribe(topics.MODE, String, qos="latched", maxlen=1000)
        self.metrics = ros.subscribe(topics.METRICS, DiagnosticArray, qos="events", maxlen=100)
        self.task_pub = ros.publisher(topics.TASK, String, qos="latched")

    def run(self, task: str, timeout_s: float = 120.0, reset: bool = True) -> EpisodeRecord:
        layout = self.ros.call(topics.SIM_RESET, Trigger).message if reset else ""
        time.sleep(0.5)  # let the detector and the cameras see the new layout
        last = self.metrics.last()
        previous = int(metrics_values(last)["episode"]) if last is not None and metrics_values(last) else 0
        self.modes.clear()
        self.ros.wait_for_subscribers(self.task_pub, nodes=self.readers)
        self.task_pub.publish(String(data=task))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.check is not None:
                self.check()
            try:
                msg = self.metrics.wait(timeout=min(1.0, max(0.1, deadline - time.monotonic())), new=True)
            except TimeoutError:
                continue
            values = metrics_values(msg)
            if values and int(values["episode"]) > previous and values["result"] != RUNNING:
                modes = [m.data for m in self.modes.messages]
                # From the episode's first phase: a mode still in flight from before it (the last episode's
                # "done", the latched "idle") is not this episode's.
                first = next((k for k, m in enumerate(modes) if m in (PLANNER, VLA)), len(modes))
                modes = modes[first:]
                return EpisodeRecord(values["result"] == "success", values["result"], values, modes, layout)
        raise EpisodeTimeout(f"episode of {task!r} not finished within {timeout_s:.0f} s")


def task_readers(graph) -> list[str]:
    """The nodes of a running :class:`~skipvla_ros.runner.Graph` that read the task."""
    return [name for name in graph.nodes if name in topics.TASK_READERS]
