"""Episode records: the bag format on its own (flush, a killed writer, repair), and the recorder node cutting
a live arbiter's episodes into bags with summaries, through a clean stop and a SIGKILL."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool

from skipvla_ros import conversions, recording, topics

STRING = "std_msgs/msg/String"


def cdr_string(text: str) -> bytes:
    return recording.TYPESTORE.serialize_cdr(recording.TYPESTORE.types[STRING](data=text), STRING).tobytes()


def read_bag(folder: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([folder], default_typestore=recording.TYPESTORE) as reader:
        for connection, t_ns, raw in reader.messages():
            out.setdefault(connection.topic, []).append((t_ns, reader.deserialize(raw, connection.msgtype)))
    return out


def test_a_killed_writer_keeps_everything_up_to_its_last_flush(tmp_path):
    bag = recording.EpisodeBag(tmp_path / "ep")
    for i in range(300):
        bag.write("/chatter", STRING, cdr_string(f"m{i}"), 1_000_000_000 + i * 1_000_000)
        if i == 199:
            bag.flush()
    # The process dies here: no close, no metadata.yaml, no MCAP summary or footer.
    assert not recording.is_complete(tmp_path / "ep")
    recording.repair(tmp_path / "ep")
    messages = read_bag(tmp_path / "ep")["/chatter"]
    assert [m.data for _, m in messages] == [f"m{i}" for i in range(200)]
    assert recording.message_counts(tmp_path / "ep") == {"/chatter": 200}
    # A complete bag is left as it is.
    done = recording.EpisodeBag(tmp_path / "done")
    done.write("/chatter", STRING, cdr_string("x"), 1)
    done.close()
    before = sorted(p.stat().st_mtime_ns for p in (tmp_path / "done").iterdir())
    recording.repair(tmp_path / "done")
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "done").iterdir()) == before


@pytest.mark.parametrize("killed_at", [".mcap", "metadata.yaml"])
def test_a_repair_killed_half_way_loses_nothing_and_is_done_again(tmp_path, monkeypatch, killed_at):
    """Killed as the rebuilt MCAP replaces the old one, or after it but before metadata.yaml: the next repair
    still has every message."""
    import pathlib

    bag = recording.EpisodeBag(tmp_path / "ep")
    for i in range(50):
        bag.write("/chatter", STRING, cdr_string(f"m{i}"), 1_000_000_000 + i * 1_000_000)
    bag.flush()
    replace = pathlib.Path.replace

    def killed(self, target):
        if self.name.endswith(killed_at):
            raise KeyboardInterrupt("killed")
        return replace(self, target)

    monkeypatch.setattr(pathlib.Path, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        recording.repair(tmp_path / "ep")
    monkeypatch.setattr(pathlib.Path, "replace", replace)
    assert not recording.is_complete(tmp_path / "ep") and list((tmp_path / "ep").glob("*.mcap"))
    recording.repair(tmp_path / "ep")
    assert [m.data for _, m in read_bag(tmp_path / "ep")["/chatter"]] == [f"m{i}" for i in range(50)]


def test_a_writer_killed_before_its_first_record_reached_the_disk_leaves_an_empty_readable_bag(tmp_path):
    folder = tmp_path / "ep"
    folder.mkdir()
    (folder / "ep.mcap").write_bytes(b"\x89MCAP0\r\n")     # seen: a recorder stopped while it opened the bag
    recording.repair(folder)
    assert recording.is_complete(folder) and read_bag(folder) == {}
    assert sorted(p.name for p in folder.iterdir()) == ["ep.mcap", "metadata.yaml"]


ARBITER = {"mode": "vla_only", "timeout_s": 60.0, "chunk_timeout_s": 1.0, "chunk_retries": 100}


@pytest.fixture
def live(graph, tmp_path):
    out = tmp_path / "episodes"
    graph.start("sim_arm", params={"camera_rate_hz": 0.0, "seed": 4})
    # No VLA answers: the arbiter asks again every second (a first request can precede the discovery match of
    # its writer with the recorder on a loaded machine), and never gives up (no fault in these episodes).
    graph.start("arbiter", params=ARBITER)
    graph.start("recorder", params={"output_dir": str(out)})
    with graph.client("test_recorder") as ros:
        ros.task_pub = ros.publisher(topics.TASK, String, qos="latched")
        ros.image_pub = ros.publisher(topics.OBS_WORKSPACE_RGB, Image, qos="sensor")
        ros.modes = ros.subscribe(topics.MODE, String, qos="latched")
        ros.subscribe(topics.JOINT_STATES, JointState).wait(timeout=10)
        ros.wait_for_subscribers(ros.task_pub, nodes=("arbiter", "recorder"))
        ros.wait_for_subscribers(ros.image_pub)
        # The recorder's subscriptions to the arbiter's outputs are in the graph (discovery is slow on a loaded
        # machine: a request published before the match would be missing from the bag).
        # Subscribers besides the recorder: sim_arm on the commands, this test on the mode.
        for topic, others in ((topics.VLA_REQUEST, 0), (topics.METRICS, 0), (topics.ARM_COMMAND, 1),
                              (topics.GRIPPER_COMMAND, 1), (topics.MODE, 1)):
            wait_for(lambda: ros.node.count_subscribers(topic) >= others + 1, timeout=30)
        yield graph, ros, out


def start_episode(ros, out: Path, task: str) -> None:
    """Publish a task; return once the arbiter runs it and the recorder has opened its bag.

    The arbiter's metrics writer can match the recorder seconds after this test saw the recorder's subscription
    (a CI run: an episode ended 1.5 s after its start, before any metrics reached the recorder, went unrecorded).
    """
    before = len(episode_folders(out))
    ros.modes.clear()                     # the switch to "vla" that this task brings, not an earlier one
    ros.task_pub.publish(String(data=task))
    ros.modes.wait(lambda m: m.data == "vla", timeout=5)
    wait_for(lambda: len(episode_folders(out)) == before + 1, timeout=30, describe=lambda: summaries(out))


def publish_images(ros, seconds: float, rate_hz: float = 10.0) -> None:
    frame = np.zeros((24, 32, 3), np.uint8)
    for _ in range(int(seconds * rate_hz)):
        ros.image_pub.publish(conversions.image_to_msg(frame, "rgb8", ros.now().to_msg(), "cam"))
        time.sleep(1.0 / rate_hz)


def episode_folders(out: Path) -> list[Path]:
    return sorted(p for p in out.iterdir() if p.is_dir() and p.name.startswith("ep"))


def wait_for(condition, timeout=10.0, describe=lambda: ""):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"not in time {describe()}"
        time.sleep(0.1)


def summaries(out: Path) -> list[dict]:
    """What the episode folders' summaries say, for a failure message."""
    return [{"folder": f.name, **{k: v for k, v in json.loads((f / "summary.json").read_text()).items()
                                  if k in ("episode", "result", "closed", "modes")}}
            for f in episode_folders(out) if (f / "summary.json").is_file()]


def test_an_episode_is_one_bag_with_its_summary(live):
    graph, ros, out = live
    start_episode(ros, out, "put the red block in the box")
    publish_images(ros, 3.0)
    assert ros.call(topics.EPISODE_END, SetBool, SetBool.Request(data=True)).success
    wait_for(lambda: episode_folders(out) and recording.is_complete(episode_folders(out)[0]))
    wait_for(lambda: json.loads((episode_folders(out)[0] / "summary.json").read_text())["closed"])
    folder = episode_folders(out)[0]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["episode"] == 1 and summary["result"] == "success"
    assert summary["reason"] == "ended by the operator" and summary["task"] == "put the red block in the box"
    assert summary["closed"].startswith("episode ended") and float(summary["metrics"]["wall_time_s"]) > 2.5
    assert [m["mode"] for m in summary["modes"]][-2:] == ["vla", "done"]
    bag = read_bag(folder)
    assert {topics.MODE, topics.METRICS, topics.TASK, topics.VLA_REQUEST, topics.GRIPPER_COMMAND,
            topics.ARM_COMMAND, topics.JOINT_STATES, topics.OBS_WORKSPACE_RGB} <= set(bag)
    assert [m.data for _, m in bag[topics.MODE]][-2:] == ["vla", "done"]
    # Downsampled: joint states at about 20 Hz (100 published), images at about 1 Hz (10 published).
    span = (bag[topics.JOINT_STATES][-1][0] - bag[topics.JOINT_STATES][0][0]) * 1e-9
    assert 15 < len(bag[topics.JOINT_STATES]) / span < 22
    assert 2 <= len(bag[topics.OBS_WORKSPACE_RGB]) <= 5
    assert summary["messages"][topics.JOINT_STATES] == len(bag[topics.JOINT_STATES])


def test_back_to_back_episodes_each_get_their_own_start(live):
    graph, ros, out = live
    for k in range(2):      # the second task comes within the first episode's post-roll
        start_episode(ros, out, f"put the red block in the box {k}")
        time.sleep(0.5)
        assert ros.call(topics.EPISODE_END, SetBool, SetBool.Request(data=True)).success
        time.sleep(0.3)
    wait_for(lambda: len(episode_folders(out)) == 2 and all(
        json.loads((f / "summary.json").read_text())["closed"] for f in episode_folders(out)),
        describe=lambda: summaries(out))
    for k, folder in enumerate(episode_folders(out)):
        summary = json.loads((folder / "summary.json").read_text())
        modes = [m["mode"] for m in summary["modes"]]
        if k == 0 and modes[0] == "idle":  # the arbiter's latched start-up mode, in the first pre-roll
            modes = modes[1:]
        assert modes == ["vla", "done"], summary["modes"]
        bag = read_bag(folder)
        assert [m.data for _, m in bag[topics.TASK]] == [f"put the red block in the box {k}"]


def test_a_task_in_mid_episode_starts_the_next_bag(live):
    """The arbiter aborts the running episode for the new task: the task is the next bag's first message (it
    came while the old bag was open, before the metrics that open the next one)."""
    graph, ros, out = live
    start_episode(ros, out, "put the red block in the box")
    time.sleep(0.5)
    start_episode(ros, out, "put the blue block in the box")
    assert ros.call(topics.EPISODE_END, SetBool, SetBool.Request(data=True)).success
    wait_for(lambda: len(episode_folders(out)) == 2 and all(
        json.loads((f / "summary.json").read_text())["closed"] for f in episode_folders(out)),
        describe=lambda: summaries(out))
    first, second = episode_folders(out)
    assert json.loads((first / "summary.json").read_text())["result"] == "aborted"
    bag = read_bag(second)
    assert [m.data for _, m in bag[topics.TASK]] == ["put the blue block in the box"]
    assert min(t for messages in bag.values() for t, _ in messages) == bag[topics.TASK][0][0]


def test_a_restarted_arbiters_episodes_are_recorded(live):
    """A restarted arbiter numbers its episodes from 1 again: its first is an episode of its own (it was taken
    for an old one: not recorded, and its messages went into the last bag)."""
    graph, ros, out = live
    start_episode(ros, out, "before the restart")
    assert ros.call(topics.EPISODE_END, SetBool, SetBool.Request(data=True)).success
    graph.stop("arbiter")
    graph.start("arbiter", params=ARBITER)       # it takes up the latched task: its episode 1
    wait_for(lambda: len(episode_folders(out)) == 2, timeout=60, describe=lambda: summaries(out))
    assert [json.loads((f / "summary.json").read_text())["episode"] for f in episode_folders(out)] == [1, 1]

def test_stopped_and_killed_recorders_leave_readable_records(live):
    graph, ros, out = live
    start_episode(ros, out, "put the red block in the box")
    publish_images(ros, 2.0)
    graph.stop("recorder")                       # SIGINT mid-episode: the bag is closed cleanly
    stopped = episode_folders(out)[0]
    assert recording.is_complete(stopped)
    summary = json.loads((stopped / "summary.json").read_text())
    assert summary["closed"] == "the recorder was stopped before the episode ended"
    # A recorder started late records the running episode from its next metrics. This restart follows a clean
    # stop: a participant restarted after a SIGKILL can receive nothing over FastDDS shared memory for over 50 s
    # (seen in CI; eProsima/Fast-DDS#5053), which is not what this test is about.
    graph.start("recorder", params={"output_dir": str(out)})
    wait_for(lambda: len(episode_folders(out)) == 2, timeout=40, describe=lambda: summaries(out))
    # Until the bag has taken in two seconds of joint states (the restarted recorder can match sim_arm's
    # publisher seconds after the arbiter's on a loaded machine: a CI run kept 19 of 4 s), then two flushes
    # more (flush_period_s 1); SIGKILL mid-episode.
    killed = episode_folders(out)[1]
    deadline = time.monotonic() + 30.0

    def joint_states_kept() -> int:              # the folder comes before its first summary (its first flush)
        summary = killed / "summary.json"
        return json.loads(summary.read_text())["messages"].get(topics.JOINT_STATES, 0) if summary.is_file() else 0

    while joint_states_kept() < 40:
        assert time.monotonic() < deadline, summaries(out)
        publish_images(ros, 0.5)
    publish_images(ros, 2.2)
    graph.kill("recorder")
    assert not recording.is_complete(killed)
    graph.start("recorder", params={"output_dir": str(out)})   # repairs what it finds on start
    # The bag is repaired first, then its summary marked.
    wait_for(lambda: recording.is_complete(killed)
             and json.loads((killed / "summary.json").read_text())["closed"].startswith("repaired"),
             timeout=60)  # a restart is seconds of imports on a loaded machine
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["result"] == "running"
    assert summary["messages"] == recording.message_counts(killed)   # what the bag kept
    bag = read_bag(killed)
    assert topics.MODE in bag and len(bag[topics.JOINT_STATES]) >= 20  # at least the first second and more
