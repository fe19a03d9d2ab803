"""``recorder``: every episode on disk, as an MCAP rosbag2 and a summary JSON (``skipvla_ros.recording``).

It subscribes to the topics of ``full_rate_topics`` and to those of ``downsampled_topics`` (``topic=rate_hz``)
at most at their rate, as serialized messages (no conversion on the way), and cuts them into episodes
from the arbiter's ``/skipvla/metrics`` (a new episode number opens a bag; the episode's result, once it is
no longer ``running``, closes it ``postroll_s`` later) and ``/skipvla/mode``. While no bag is open it
keeps the last ``preroll_s`` of messages and writes them first, so a bag starts with the task and the
first mode switch (the post-roll of the previous episode ends early when a new task or an active mode
comes; a task that comes while an episode runs, which the arbiter aborts for it, goes into the old bag and
again first into the next). One folder per episode under ``output_dir``: ``ep<number>_<start time>/`` holds the
bag (``metadata.yaml``, ``*.mcap``) and ``summary.json`` (task, result, reason, times, the final metrics,
the mode switches, message counts).

A fault never loses the record: the bag is flushed to disk every ``flush_period_s`` and the summary
rewritten (atomically) on every metrics message; SIGINT/SIGTERM close both cleanly; a bag left by a killed
recorder (no ``metadata.yaml``) is repaired when the recorder starts again (``recording.repair``), keeping
everything up to its last flush. Bags are closed when the arbiter falls silent for ``silence_timeout_s``.
"""

from __future__ import annotations

import sys
import json
import time
from collections import deque
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Bool, Header, String
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from skipvla_ros import conversions, params, recording, rosnode, topics
from skipvla_ros.core.episode import ACTIVE_MODES, RUNNING
from skipvla_ros.episodes import metrics_values

# The topics the recorder knows: type and QoS kind (the contract of skipvla_ros/topics.py).
KNOWN = {
    topics.ARM_COMMAND: (JointTrajectory, "state"), topics.GRIPPER_COMMAND: (JointTrajectory, "state"),
    topics.JOINT_STATES: (JointState, "state"), topics.MODE: (String, "latched"),
    topics.METRICS: (DiagnosticArray, "events"), topics.DIAGNOSTICS: (DiagnosticArray, "events"),
    topics.TASK: (String, "latched"), topics.ESTOP: (Bool, "events"),
    topics.SIM_TASK_SUCCESS: (Bool, "latched"), topics.SIM_OBJECTS: (MarkerArray, "latched"),
    topics.BOXES: (MarkerArray, "latched"),
    topics.PLANNER_REQUEST: (JointState, "events"), topics.PLANNER_TRAJECTORY: (JointTrajectory, "events"),
    topics.PLANNER_STATUS: (DiagnosticStatus, "events"),
    topics.VLA_REQUEST: (Header, "events"), topics.VLA_FEATURES_REQUEST: (Header, "events"),
    topics.VLA_ACTION_CHUNK: (JointTrajectory, "events"), topics.VLA_STATUS: (DiagnosticStatus, "events"),
    topics.OBS_WORKSPACE_RGB: (Image, "sensor"), topics.OBS_WORKSPACE_DEPTH: (Image, "sensor"),
    topics.OBS_WORKSPACE_INFO: (CameraInfo, "sensor"), topics.OBS_WRIST_RGB: (Image, "sensor"),
}


@dataclass
class RecorderParams:
    output_dir: str = params.param("~/.cache/skipvla_ros/episodes", "one folder per episode is written here")
    full_rate_topics: list = params.param(
        [topics.ARM_COMMAND, topics.GRIPPER_COMMAND, topics.MODE, topics.METRICS, topics.TASK, topics.ESTOP,
         topics.SIM_TASK_SUCCESS, topics.PLANNER_REQUEST, topics.PLANNER_TRAJECTORY, topics.PLANNER_STATUS,
         topics.VLA_REQUEST, topics.VLA_FEATURES_REQUEST, topics.VLA_ACTION_CHUNK, topics.VLA_STATUS,
         topics.DIAGNOSTICS, topics.BOXES],
        "topics recorded at full rate (each one of skipvla_ros.nodes.recorder.KNOWN)")
    downsampled_topics: list = params.param(
        [f"{topics.JOINT_STATES}=20", f"{topics.OBS_WORKSPACE_RGB}=1", f"{topics.OBS_WRIST_RGB}=1"],
        "topic=rate_hz: recorded at most at that rate")
    compress: bool = params.param(True, "zstd-compress the MCAP chunks")
    flush_period_s: float = params.param(1.0, "the bag is flushed to disk this often: at most this much is lost"
                                         " if the recorder is killed [s]", low=0.05, high=60.0)
    preroll_s: float = params.param(3.0, "messages kept while no bag is open, written first [s] (more than the"
                                    " arbiter's metrics period, which tells the episode number)",
                                    low=0.0, high=60.0)
    postroll_s: float = params.param(1.0, "recording goes on this long after the episode's end [s]",
                                     low=0.0, high=60.0)
    silence_timeout_s: float = params.param(10.0, "a bag is closed when no metrics came for this long [s]",
                                            low=1.0, high=3600.0)
    diagnostics_period_s: float = params.param(1.0, "/diagnostics publish period [s]", low=0.1, high=60.0)


def parse_rates(entries: list[str]) -> dict[str, float]:
    out = {}
    for entry in entries:
        topic, sep, rate = entry.partition("=")
        try:
            out[topic.strip()] = float(rate)
        except ValueError:
            raise ValueError(f"downsampled_topics entry {entry!r}: expected topic=rate_hz") from None
        if not sep or out[topic.strip()] <= 0:
            raise ValueError(f"downsampled_topics entry {entry!r}: expected topic=rate_hz with a rate > 0")
    return out


class Episode:
    """The bag being written and what its summary says."""

    def __init__(self, folder: Path, number: int, compress: bool, started: float):
        self.folder, self.number, self.started = folder, number, started
        self.bag = recording.EpisodeBag(folder, compress=compress)
        self.summary = {"episode": number, "folder": folder.name, "started": datetime.now().isoformat(),
                        "task": "", "result": RUNNING, "reason": "", "closed": "", "metrics": {},
                        "modes": [], "messages": {}}
        self.close_at: float | None = None
        self.last_metrics = started

    def write_summary(self) -> None:
        self.summary["messages"] = dict(sorted(self.bag.counts.items()))
        recording.write_json(self.folder / "summary.json", self.summary)


class Recorder(Node):
    def __init__(self):
        super().__init__("recorder")
        self.p = params.declare(self, RecorderParams)
        rates = parse_rates(self.p.downsampled_topics)
        unknown = [t for t in list(self.p.full_rate_topics) + list(rates) if t not in KNOWN]
        if unknown:
            raise ValueError(f"unknown topics {unknown}; the recorder knows {sorted(KNOWN)}")
        self.out = Path(self.p.output_dir).expanduser()
        self.out.mkdir(parents=True, exist_ok=True)
        self._repair_unfinished()
        self.episode: Episode | None = None
        self.last_number = None          # the episode number of the last metrics, and its result
        self.last_result: str | None = None
        self.recorded = 0                # bags closed
        self.preroll: deque[tuple[int, str, str, bytes]] = deque()
        self.last_task: tuple[int, str, str, bytes] | None = None   # (t_ns, topic, type, raw) of the last task
        self.period = {t: 1.0 / r for t, r in rates.items()}
        self.last_write: dict[str, float] = {}
        self.written = 0
        self.skipped = 0                 # downsampled away
        self.errors = 0
        self.last_error = ""
        self.last_flush = time.monotonic()
        self.diag_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, topics.qos("events"))
        for topic in dict.fromkeys(list(self.p.full_rate_topics) + list(rates)):
            cls, qos = KNOWN[topic]
            self.create_subscription(cls, topic, lambda raw, t=topic, c=cls: self._on_message(t, c, raw),
                                     topics.qos(qos), raw=True)
        self.create_timer(0.1, self._tick)
        self.create_timer(self.p.diagnostics_period_s, self._publish_diagnostics)
        self.get_logger().info(f"recording episodes to {self.out}: {len(self.p.full_rate_topics)} topics at full rate,"
                               f" {', '.join(f'{t} at {r:g} Hz' for t, r in rates.items())}")

    def _repair_unfinished(self) -> None:
        for folder in sorted(p for p in self.out.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if any(folder.glob("*.mcap")) and not recording.is_complete(folder):
                try:
                    recording.repair(folder)
                    summary = folder / "summary.json"
                    if summary.is_file():
                        data = json.loads(summary.read_text())
                        data["closed"] = "repaired: the recorder was killed; kept up to its last flush"
                        data["messages"] = recording.message_counts(folder)   # what the bag kept, not what it was given
                        recording.write_json(summary, data)
                    self.get_logger().warn(f"repaired {folder} (left by a killed recorder)")
                except Exception as exc:  # a broken leftover must not stop the recorder
                    self.get_logger().error(f"could not repair {folder}: {exc}")

    # ---- messages ----
    def _on_message(self, topic: str, cls, raw: bytes) -> None:
        now = time.monotonic()
        period = self.period.get(topic)
        if period is not None:
            if now - self.last_write.get(topic, -1e9) < period:
                self.skipped += 1
                return
            self.last_write[topic] = now
        t_ns = self.get_clock().now().nanoseconds
        name = recording.msgtype_name(cls)
        mode = deserialize_message(raw, cls).data if topic == topics.MODE else None
        ep = self.episode
        if ep is not None and ep.close_at is not None and (topic == topics.TASK or mode in ACTIVE_MODES):
            self._close("episode ended: " + ep.summary["result"])   # the post-roll ends where the next episode begins
        if topic == topics.METRICS:
            self._on_metrics(deserialize_message(raw, cls), now)
        elif mode is not None:
            self._on_mode(mode, now)
        if topic == topics.TASK:
            self.last_task = (t_ns, topic, name, raw)
        if self.episode is not None:
            self._write(topic, name, raw, t_ns)
        else:
            self.preroll.append((t_ns, topic, name, raw))
            while self.preroll and t_ns - self.preroll[0][0] > self.p.preroll_s * 1e9:
                self.preroll.popleft()

    def _write(self, topic: str, name: str, raw: bytes, t_ns: int) -> None:
        try:
            self.episode.bag.write(topic, name, raw, t_ns)
            self.written += 1
        except Exception as exc:  # a full disk, a bad type: count it, keep recording the rest
            self._failed(f"write {topic}: {exc}")

    def _write_summary(self, ep: Episode) -> None:
        try:
            ep.write_summary()
        except Exception as exc:  # a full disk must not take the node down: the next write may succeed
            self._failed(f"summary {ep.folder}: {exc}")

    def _failed(self, reason: str) -> None:
        self.errors += 1
        self.last_error = reason
        self.get_logger().error(f"recording: {reason}", throttle_duration_sec=5.0)

    def _on_metrics(self, msg: DiagnosticArray, now: float) -> None:
        values = metrics_values(msg)
        if values is None:
            return
        number, result = int(values["episode"]), values["result"]
        first = self.last_number is None
        # Another number is another episode, and so is one running again after it ended: a restarted arbiter
        # numbers from 1 again (with `>` its episodes went unrecorded and the old bag took in their messages).
        again = self.last_result not in (None, RUNNING) and result == RUNNING
        self.last_result = result
        if self.last_number is None or number != self.last_number or again:
            self.last_number = number
            if self.episode is not None:
                self._close("a new episode began")
            # The first metrics a late recorder sees may be of an episode that is already over: not recorded.
            if not (first and result != RUNNING):
                self._open(number)
        ep = self.episode
        if ep is None or number != ep.number:
            return
        ep.last_metrics = now
        ep.summary.update(task=values.get("task", ""), result=result, reason=values.get("reason", ""),
                          metrics=values)
        if result != RUNNING and ep.close_at is None:
            ep.close_at = now + self.p.postroll_s
        self._write_summary(ep)

    def _on_mode(self, mode: str, now: float) -> None:
        if self.episode is not None:
            self.episode.summary["modes"].append(
                {"t_s": round(now - self.episode.started, 3), "mode": mode})

    def _open(self, number: int) -> None:
        now = time.monotonic()
        folder = self.out / f"ep{number:04d}_{datetime.now().strftime('%Y%m%d-%H%M%S')}"
        k = 1
        while folder.exists():
            k += 1
            folder = folder.with_name(f"{folder.name.split('+')[0]}+{k}")
        try:
            self.episode = Episode(folder, number, self.p.compress, now)
        except Exception as exc:  # a full disk, no permission: count it, record the next episode
            self._failed(f"open {folder}: {exc}")
            return
        task = self.last_task
        if task is not None and all(m[1] != topics.TASK for m in self.preroll) \
                and self.get_clock().now().nanoseconds - task[0] < self.p.preroll_s * 1e9:
            self._write(task[1], task[2], task[3], task[0])   # a task that came mid-episode (into the old bag)
        for t_ns, topic, name, raw in self.preroll:
            self._write(topic, name, raw, t_ns)
            if topic == topics.MODE:  # the switches before the bag opened (episode start)
                mode = deserialize_message(raw, String).data
                self.episode.summary["modes"].append({"t_s": round((t_ns - self.get_clock().now().nanoseconds)
                                                                   * 1e-9, 3), "mode": mode})
        self.preroll.clear()
        self._write_summary(self.episode)
        self.get_logger().info(f"episode {number}: recording to {folder}")

    def _close(self, why: str) -> None:
        ep, self.episode = self.episode, None
        ep.summary["closed"] = why
        ep.summary["recorded_s"] = round(time.monotonic() - ep.started, 3)
        try:
            ep.bag.close()
        except Exception as exc:
            self._failed(f"close {ep.folder}: {exc}")
        self._write_summary(ep)
        self.recorded += 1
        self.get_logger().info(f"episode {ep.number} ({ep.summary['result']}): {sum(ep.bag.counts.values())}"
                               f" messages in {ep.folder} ({why})")

    # ---- housekeeping ----
    def _tick(self) -> None:
        ep = self.episode
        if ep is None:
            return
        now = time.monotonic()
        if ep.close_at is not None and now >= ep.close_at:
            self._close(f"episode ended: {ep.summary['result']}")
            return
        if now - ep.last_metrics > self.p.silence_timeout_s:
            self._close(f"no metrics for {self.p.silence_timeout_s:.0f} s (the arbiter is silent)")
            return
        if now - self.last_flush >= self.p.flush_period_s:
            self.last_flush = now
            try:
                ep.bag.flush()
            except Exception as exc:
                self._failed(f"flush: {exc}")

    def _publish_diagnostics(self) -> None:
        ep = self.episode
        values = {"output_dir": str(self.out), "recording": ep.folder.name if ep else "",
                  "episodes_recorded": self.recorded, "messages_written": self.written,
                  "messages_downsampled_away": self.skipped, "write_errors": self.errors,
                  "last_error": self.last_error}
        level = DiagnosticStatus.ERROR if self.errors else DiagnosticStatus.OK
        status = DiagnosticStatus(level=level, name="recorder", hardware_id="disk",
                                  message=f"recording {ep.folder.name}" if ep else "idle",
                                  values=conversions.key_values(values))
        array = conversions.diagnostic_array(self.get_clock().now().to_msg(), status)
        self.diag_pub.publish(array)

    def destroy_node(self):
        if self.episode is not None:
            self._close("the recorder was stopped before the episode ended")
        super().destroy_node()


def main(args=None) -> int:
    return rosnode.run(Recorder, "recorder", args)


if __name__ == "__main__":
    sys.exit(main())
