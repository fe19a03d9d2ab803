"""One episode's book-keeping: the arbiter's modes (``/skipvla/mode``) and the metrics of the paper's
evaluation (wall-clock time to success, VLA queries, the planner's share of the time), from the mode switches
and the queries the arbiter reports. Times are seconds on the caller's clock; no ROS here."""

from __future__ import annotations

from dataclasses import dataclass, field

IDLE, PLANNER, VLA, DONE, FAULT, ESTOP = "idle", "planner", "vla", "done", "fault", "estop"
ACTIVE_MODES = (PLANNER, VLA, FAULT)   # /skipvla/mode while an episode runs
RUNNING = "running"                    # an episode's result until it ends


@dataclass
class Episode:
    number: int
    task: str
    start: float
    mode: str = IDLE                   # the arbiter's mode, as last told by switch()
    mode_since: float = 0.0
    time_in: dict = field(default_factory=lambda: {PLANNER: 0.0, VLA: 0.0, FAULT: 0.0})
    chunk_queries: int = 0
    feature_queries: int = 0
    planner_calls: int = 0
    planner_fallbacks: int = 0
    switches: int = 0                  # planner <-> VLA hand-overs (not those into or out of a fault)
    last_switch: str = ""
    vla_compute_s: float = 0.0
    vla_wait_s: float = 0.0
    chunk_latency_s: float = 0.0       # summed over the chunks received: request sent -> chunk here
    chunks_received: int = 0
    planner_compute_ms: float = 0.0
    chunks_out_of_reach: int = 0
    faults: int = 0
    recoveries: int = 0
    last_fault: str = ""
    result: str = RUNNING
    reason: str = ""
    end: float | None = None

    def __post_init__(self):
        self.mode_since = self.start

    def account(self, now: float) -> None:
        """Charge the time since the last call to the current mode (nothing once the episode has ended)."""
        if self.end is None:
            if self.mode in self.time_in:
                self.time_in[self.mode] += now - self.mode_since
            self.mode_since = now

    def switch(self, mode: str, reason: str, now: float) -> None:
        if mode == self.mode:
            return
        self.account(now)
        if mode in (PLANNER, VLA) and self.mode in (PLANNER, VLA):
            self.switches += 1
        self.last_switch = f"{self.mode} -> {mode}: {reason}"
        self.mode = mode

    def finish(self, result: str, reason: str, now: float) -> None:
        self.account(now)
        self.result, self.reason, self.end = result, reason, now

    def wall_time(self, now: float) -> float:
        return (self.end if self.end is not None else now) - self.start

    def planner_share(self, now: float) -> float:
        total = self.wall_time(now)
        return self.time_in[PLANNER] / total if total > 0 else 0.0

    def metrics(self, now: float) -> dict:
        """The values of the arbiter's ``skipvla: episode`` status (``/skipvla/metrics``), up to ``now``."""
        self.account(now)
        return {
            "episode": self.number, "task": self.task, "mode": self.mode, "result": self.result,
            "reason": self.reason, "wall_time_s": self.wall_time(now), "time_planner_s": self.time_in[PLANNER],
            "time_vla_s": self.time_in[VLA], "time_fault_s": self.time_in[FAULT], "faults": self.faults,
            "recoveries": self.recoveries, "last_fault": self.last_fault, "planner_share": self.planner_share(now),
            "vla_queries": self.chunk_queries + self.feature_queries, "vla_chunk_queries": self.chunk_queries,
            "vla_features_queries": self.feature_queries, "vla_chunks_out_of_reach": self.chunks_out_of_reach,
            "planner_calls": self.planner_calls, "planner_fallbacks": self.planner_fallbacks,
            "switches": self.switches, "last_switch": self.last_switch, "vla_compute_s": self.vla_compute_s,
            "vla_emulated_wait_s": self.vla_wait_s, "planner_compute_ms": self.planner_compute_ms,
            "vla_chunk_latency_mean_s": self.chunk_latency_s / self.chunks_received if self.chunks_received else 0.0,
        }
