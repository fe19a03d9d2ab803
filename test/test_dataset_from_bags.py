"""The recorder's episode bags -> a LeRobotDataset of the schema -> labels. The bags are written as the recorder
writes them (``recording.EpisodeBag``, serialized messages of the observation topics and /joint_states, a
summary.json beside them) from a scripted-expert (stand-in) episode on the PyBullet YAM stand-in."""

import json
import shutil

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import String

from skipvla_ros import cli, conversions, recording, topics
from skipvla_ros.core import robot_model

CAMERA_EVERY = 6          # control steps (30 Hz) per observation: 5 Hz, as a recorder downsampled to 5 Hz keeps
COMMANDED: dict[str, set] = {}   # per episode folder: the gripper openings commanded


def write_episode_bag(folder, seed: int, drop_wrist_at: int, bgr_wrist_at: int) -> int:
    """One `single` episode of the stand-in expert as a recorder bag, with a pre-roll (an observation before
    the first mode of the episode) and a post-roll (observations after "done", the stand-in reset); returns
    the observations written while the episode ran. The wrist image of the ``drop_wrist_at``-th of those is
    left out (the recorder downsamples each topic on its own), the ``bgr_wrist_at``-th's is bgr8."""
    from skipvla_ros.bench.detector import sim_camera
    from skipvla_ros.standins.expert import ScriptedExpert, run_episode
    from skipvla_ros.standins.yam_sim import YamSim

    sim = YamSim("single", seed=seed, colour="red", camera_config=sim_camera())
    expert = ScriptedExpert("single", colour="red", control_rate_hz=30.0)
    bag = recording.EpisodeBag(folder)
    step = {"n": 0, "obs": 0}
    commanded = COMMANDED.setdefault(folder.name, set())

    def write(topic, msg, t):
        bag.write(topic, recording.msgtype_name(type(msg)), serialize_message(msg), int(t * 1e9))

    def joint_state(t):
        msg = conversions.joint_state_msg(robot_model.ALL_JOINTS, sim.joint_positions(), np.zeros(7),
                                          conversions.to_time(t))
        write(topics.JOINT_STATES, msg, t)

    def observe(t, wrist="rgb8"):
        stamp = conversions.to_time(t)
        joint_state(t)
        rgb, depth = sim.render_workspace(320, 240)
        fx, fy, cx, cy = sim.intrinsics(320, 240)
        write(topics.OBS_WORKSPACE_INFO, conversions.camera_info_msg(320, 240, fx, fy, cx, cy, stamp, "ws"), t)
        write(topics.OBS_WORKSPACE_RGB, conversions.image_to_msg(rgb, "rgb8", stamp, "ws"), t)
        write(topics.OBS_WORKSPACE_DEPTH, conversions.image_to_msg(np.nan_to_num(depth), "32FC1", stamp, "ws"), t)
        if wrist:
            write(topics.OBS_WRIST_RGB, conversions.image_to_msg(sim.render_wrist(160, 120), wrist, stamp, "wr"), t)

    def grip(opening, t):
        write(topics.GRIPPER_COMMAND, conversions.trajectory_msg([robot_model.GRIPPER_JOINT], [1 / 30], [[opening]],
                                                                 stamp=conversions.to_time(t)), t)

    def on_action(action):
        t = 100.0 + sim.time
        if step["n"]:                  # none at the first step: the first frame has no command of this episode
            grip(float(action[6]), t)
            commanded.add(float(action[6]))
        if step["n"] % CAMERA_EVERY == 0:
            observe(t, wrist={drop_wrist_at: None, bgr_wrist_at: "bgr8"}.get(step["obs"], "rgb8"))
            step["obs"] += 1
        else:
            joint_state(t)
        step["n"] += 1

    write(topics.MODE, String(data="idle"), 99.0)
    grip(0.0, 99.2)                                  # the episode before ended squeezing: not this one's
    observe(99.5)                                    # pre-roll: before the episode
    write(topics.TASK, String(data=sim.task_text()), 99.9)
    write(topics.MODE, String(data="vla"), 99.99)
    try:
        result = run_episode(sim, expert, timeout_s=40.0, on_action=on_action, stop_at_success=False)
        end = 100.0 + sim.time + 0.01
        write(topics.MODE, String(data="done"), end)
        sim.reset(seed)                              # post-roll: the next layout, the arm home, fingers open
        for k in range(3):
            observe(end + 0.2 * (k + 1))
    finally:
        expert.close()
        sim.close()
        bag.close()
    assert result["success"]
    recording.write_json(folder / "summary.json", {"episode": 1, "task": "put the red block in the box",
                                                   "result": "success", "reason": "/sim/task_success"})
    return step["obs"]


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    episodes = tmp_path_factory.mktemp("episodes")
    observations = write_episode_bag(episodes / "ep1_20261218T000000", seed=0, drop_wrist_at=3, bgr_wrist_at=5)
    failed = episodes / "ep2_20261218T000100"
    shutil.copytree(episodes / "ep1_20261218T000000", failed)
    summary = json.loads((failed / "summary.json").read_text())
    recording.write_json(failed / "summary.json", {**summary, "episode": 2, "result": "timeout"})
    # Two that cannot be used, skipped with the rest written: a summary cut short, a bag cut short.
    shutil.copytree(episodes / "ep1_20261218T000000", episodes / "ep3_20261218T000200")
    (episodes / "ep3_20261218T000200" / "summary.json").write_text('{"episode": 3, "task": "put the')
    shutil.copytree(episodes / "ep1_20261218T000000", episodes / "ep4_20261218T000300")
    mcap = next((episodes / "ep4_20261218T000300").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    out = tmp_path_factory.mktemp("ds") / "ds"
    assert cli.main(["dataset-from-bags", str(episodes), "--out", str(out), "--params", "sim.yaml"]) == 0
    assert cli.main(["label", str(out)]) == 0
    assert not (out.parent / ".ds.partial").exists()
    return out, observations, episodes


def test_bags_become_a_dataset_of_the_schema(converted):
    from skipvla_ros.training.dataset import SIDECAR, DemoDataset

    out, observations, _ = converted
    ds = DemoDataset(out)
    assert ds.fps == 5 and len(ds.episodes) == 1                      # the timed-out episode is skipped
    assert len(ds) == observations - 2        # without its wrist image, with a bgr8 one; pre- and post-roll cut
    assert set(ds.tasks) == {"put the red block in the box"}
    rgb, depth = ds.workspace(0)
    assert rgb.shape == (240, 320, 3) and 0.3 < np.median(depth[depth > 0]) < 1.5
    assert ds.images(0)["wrist"].shape == (120, 160, 3)
    # actions: the next frame's state; the gripper's the opening commanded then (squeezing the block carried)
    actions = np.stack(ds.lerobot.hf_dataset.with_format("numpy", columns=["action"])[:]["action"])
    assert np.allclose(actions[:-1, :6], ds.state[1:, :6], atol=1e-6)
    commanded = np.array(sorted(COMMANDED["ep1_20261218T000000"]))
    assert np.all(np.min(np.abs(actions[1:, 6, None] - commanded[None]), axis=1) < 1e-6)
    assert actions[0, 6] == pytest.approx(ds.state[1, 6])   # no command of its episode yet: the next state
    assert np.sum(actions[:, 6] < ds.state[:, 6] - 0.005) >= 5
    meta = json.loads((out / SIDECAR).read_text())
    T = np.asarray(meta["cameras"]["workspace"]["T_base_camera_optical"])
    assert np.allclose(T[:3, 3], [0.58, -0.25, 0.55])               # sim.yaml's box_detector calibration
    assert meta["cameras"]["workspace"]["width"] == 320 and meta["cameras"]["workspace"]["fx"] > 0


def test_labels_of_the_converted_bags_find_the_grasp_and_the_release(converted):
    from skipvla_ros.training.label import load_labels

    labels = load_labels(converted[0])
    assert list(labels["seg_kind"]) == ["grasp", "release"]
    assert np.mean(labels["target"] >= 0) > 0.6
    for seg, kind in enumerate(labels["seg_kind"]):
        rows = np.flatnonzero((labels["segment"] == seg) & (labels["target"] >= 0))
        width = labels["boxes"][rows, labels["target"][rows], 3]
        assert np.all(width > 0.12) if kind == "release" else np.all(width < 0.07)


def test_no_episode_bag_is_a_clear_error(tmp_path):
    from skipvla_ros.training.from_bags import convert

    (tmp_path / "episodes").mkdir()
    with pytest.raises(FileNotFoundError, match="no episode bags"):
        convert(tmp_path / "episodes", tmp_path / "ds", params_file="sim.yaml")


def test_an_out_folder_over_the_bags_is_refused_and_the_bags_stay(converted, capsys):
    _, _, episodes = converted
    before = sorted(p.name for p in episodes.iterdir())
    for out in (episodes, episodes.parent, episodes / "ep1_20261218T000000"):
        assert cli.main(["dataset-from-bags", str(episodes), "--out", str(out), "--overwrite"]) == 2
        assert "overlap" in capsys.readouterr().err
    assert sorted(p.name for p in episodes.iterdir()) == before


def test_a_conversion_stopped_half_way_leaves_no_dataset_and_keeps_the_old_one(converted, tmp_path, monkeypatch):
    from skipvla_ros.training import from_bags

    out, _, episodes = converted
    old = tmp_path / "ds"
    shutil.copytree(out, old)
    calls = []

    def stopped(*args):   # the second episode read: Ctrl-C
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return read(*args)

    read = from_bags.read_episode
    monkeypatch.setattr(from_bags, "read_episode", stopped)
    with pytest.raises(KeyboardInterrupt):
        from_bags.convert(episodes, old, params_file="sim.yaml", include_failures=True, overwrite=True,
                          progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"], list((tmp_path / ".ds.partial").rglob("*"))
    assert (old / "meta" / "info.json").read_bytes() == (out / "meta" / "info.json").read_bytes()
