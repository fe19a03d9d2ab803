"""``skipvla dataset-from-bags EPISODES --out DIR``: the recorder's episode bags (on the robot: its own
demonstrations or the base VLA's rollouts) as a LeRobotDataset of the schema in
:mod:`skipvla_ros.training.dataset`, for ``skipvla label`` and ``skipvla train-scorer``.

The bags must hold camera_bridge's synchronised observation (``/skipvla/obs/workspace/rgb``, ``.../depth``,
``.../camera_info``, ``/skipvla/obs/wrist/rgb``) and ``/joint_states``: the recorder keeps them when its
``downsampled_topics`` name them (README, "Training the scorer on your own demonstrations"). For each
episode folder (``metadata.yaml`` and ``summary.json``, as the recorder writes them; a bag of a killed
recorder is repaired when the recorder starts again):

- a frame is an observation whose three images carry the same stamp (an incomplete one is dropped and
  counted: the recorder downsamples each topic on its own), at most ``fps`` a second, received while the
  episode ran: from the first ``/skipvla/mode`` of a running episode (planner, vla, fault) to the first after
  it that is not (the bag's pre- and post-roll hold the scene before and after: the stand-in's reset, the arm
  going home), the whole bag when it holds no mode; one whose image cannot be read (another encoding than
  rgb8 and a depth one, data not matching the size) is dropped and counted;
- its state is the joint state nearest that stamp (none within ``max_state_gap_s``: the frame is dropped and
  counted), its action the next frame's state (where the arm was at the next frame: the bags hold the arm's
  commands as trajectories, not as targets per frame) but for the gripper: the opening its last command
  (``/gripper_controller/joint_trajectory``, where the bag holds it) has then, by which ``skipvla label``
  reads fingers squeezing an object wider than its ``--close-below`` as a grasp; its task the episode's
  (``summary.json``);
- an episode whose result is not ``success`` is skipped unless ``include_failures``; so is one that cannot be
  used (its summary or bag unreadable, no camera_info in it before the first episode written, images of
  another size than the first's), with the reason in the returned summary; the rest are written.

The dataset is written beside ``out`` and moved there once complete (a conversion that stops half way leaves
none); ``out`` may not overlap the episodes' folder.

The sidecar: the workspace camera's intrinsics from its camera_info, its extrinsics from the
``box_detector`` section of a params file (``camera_translation``, ``camera_quaternion``: the calibration
the detector uses online), the wrist camera's image size (no wrist camera_info reaches the observation).
"""

from __future__ import annotations

import argparse
import bisect
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from skipvla_ros.training import dataset as schema

OBSERVATION = ("workspace", "depth", "wrist")


def _topics():
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from skipvla_ros import topics

    return {topics.OBS_WORKSPACE_RGB: ("workspace", Image), topics.OBS_WORKSPACE_DEPTH: ("depth", Image),
            topics.OBS_WRIST_RGB: ("wrist", Image), topics.OBS_WORKSPACE_INFO: ("info", CameraInfo),
            topics.JOINT_STATES: ("joints", JointState), topics.MODE: ("mode", String),
            topics.GRIPPER_COMMAND: ("gripper", JointTrajectory)}


def episode_folders(root: str | Path) -> list[Path]:
    """The episode folders under ``root`` (each with a bag's ``metadata.yaml``), in name order (the recorder
    names them ``ep<number>_<start time>``); ``root`` itself when it is one."""
    root = Path(root).expanduser()
    if (root / "metadata.yaml").is_file():
        return [root]
    return sorted(p.parent for p in root.glob("*/metadata.yaml"))


def episode_span(modes: list[tuple[int, str]]) -> tuple[float, float]:
    """(begin, end) in the bag's time of the episode from its ``/skipvla/mode`` messages (time, mode) in
    order: the first running mode to the first mode after it that is not running; (-inf, inf) without modes."""
    from skipvla_ros.core.episode import ACTIVE_MODES

    if not modes:
        return -np.inf, np.inf
    starts = [t for t, mode in modes if mode in ACTIVE_MODES]
    if not starts:
        return np.inf, np.inf
    ends = [t for t, mode in modes if t > starts[0] and mode not in ACTIVE_MODES]
    return starts[0], ends[0] if ends else np.inf


def read_episode(folder: Path, fps: float, max_state_gap_s: float) -> tuple[list[dict], dict]:
    """(frames, counts) of one bag: each frame {workspace, depth (float metres), wrist, state, stamp,
    setpoint (the gripper's commanded opening then [m], None before the first command)}, and the camera_info
    of the workspace as ``counts["info"]``."""
    from rclpy.serialization import deserialize_message
    from rosbags.rosbag2 import Reader

    from skipvla_ros import conversions
    from skipvla_ros.core import robot_model
    from skipvla_ros.core import trajectory as traj

    wanted = _topics()
    states_t, states, info, modes = [], [], None, []
    commands = []                           # gripper: (receipt [s], stamp [s], times [P], openings [P])
    images: dict[int, dict] = {}
    received: dict[int, int] = {}           # stamp -> the bag's time of its first image
    with Reader(folder) as reader:
        connections = [c for c in reader.connections if c.topic in wanted]
        for connection, t_bag, raw in reader.messages(connections=connections):
            kind, cls = wanted[connection.topic]
            msg = deserialize_message(raw, cls)
            if kind == "mode":
                modes.append((t_bag, msg.data))
            elif kind == "joints":
                try:
                    q = conversions.joint_positions(msg, robot_model.ALL_JOINTS)
                except conversions.ConversionError:
                    continue
                states_t.append(conversions.from_time(msg.header.stamp))
                states.append(q)
            elif kind == "gripper":
                try:
                    times, positions, _ = conversions.trajectory_arrays(msg)
                    j = list(msg.joint_names).index(robot_model.GRIPPER_JOINT)
                except (conversions.ConversionError, ValueError):
                    continue
                if len(times):
                    commands.append((t_bag * 1e-9, conversions.from_time(msg.header.stamp), times,
                                     np.array([p[j] for p in positions], float)))
            elif kind == "info":
                info = info or msg
            else:
                stamp_ns = conversions.time_ns(msg.header.stamp)
                images.setdefault(stamp_ns, {})[kind] = msg
                received.setdefault(stamp_ns, t_bag)
    begin, end = episode_span(modes)
    order = np.argsort(states_t)
    states_t, states = [states_t[k] for k in order], [states[k] for k in order]
    # The gripper's commands of this episode (one received before it belongs to the episode before, whose end
    # may have left the gripper squeezing), each from its stamp or its receipt, whichever is later (as the
    # drivers start them), in that order.
    commands = sorted((max(start, received), times, openings) for received, start, times, openings in commands
                      if received >= begin * 1e-9)
    starts = [c[0] for c in commands]
    counts = {"observations": len(images), "incomplete": 0, "no_state": 0, "outside": 0, "unreadable": 0,
              "info": info}
    frames, last = [], -np.inf
    for stamp_ns in sorted(images):
        observation = images.pop(stamp_ns)      # the messages go as their arrays come
        if not begin <= received[stamp_ns] < end:
            counts["outside"] += 1
            continue
        if any(k not in observation for k in OBSERVATION):
            counts["incomplete"] += 1
            continue
        t = stamp_ns * 1e-9
        if t - last < 0.9 / fps:             # at most fps a second, with room for the stamps' jitter
            continue
        k = bisect.bisect_left(states_t, t)
        near = [j for j in (k - 1, k) if 0 <= j < len(states_t)]
        j = min(near, key=lambda j: abs(states_t[j] - t)) if near else None
        if j is None or abs(states_t[j] - t) > max_state_gap_s:
            counts["no_state"] += 1
            continue
        # the set-point then: where the last gripper command started by then has the opening
        c = bisect.bisect_right(starts, t) - 1
        setpoint = traj.commanded(commands[c], t) if c >= 0 else None
        try:
            frames.append({"workspace": conversions.msg_to_image(observation["workspace"], "rgb8"),
                           "depth": conversions.depth_metres(observation["depth"]),
                           "wrist": conversions.msg_to_image(observation["wrist"], "rgb8"),
                           "state": states[j].astype(np.float32), "stamp": t, "setpoint": setpoint})
        except conversions.ConversionError:     # another encoding, data not matching the size
            counts["unreadable"] += 1
            continue
        last = t
    return frames, counts


def convert(episodes: str | Path, out: str | Path, params_file: str = "yam.yaml", fps: int = 5,
            include_failures: bool = False, max_state_gap_s: float = 0.05, overwrite: bool = False,
            progress: bool = True) -> dict:
    """Write the episodes under ``episodes`` to ``out``; returns a summary (episodes written and skipped, with
    the reasons, frames, dropped observations)."""
    from lerobot.utils.utils import SuppressProgressBars
    from tqdm import tqdm

    from skipvla_ros.core import transforms
    from skipvla_ros.nodes.box_detector import BoxDetectorParams
    from skipvla_ros.runner import node_params

    root, out = Path(episodes).expanduser().resolve(), Path(out).expanduser().resolve()
    if out == root or root in out.parents or out in root.parents:
        raise ValueError(f"--out {out} and the episodes {root} overlap: the dataset goes elsewhere (with"
                         " --overwrite it would delete the bags)")
    if int(fps) < 1:
        raise ValueError(f"fps {fps}: at least 1")
    folders = episode_folders(root)
    if not folders:
        raise FileNotFoundError(f"{episodes}: no episode bags (folders with metadata.yaml) under it")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
    # Written beside it and moved into place once complete: a conversion that stops half way (an error, Ctrl-C)
    # leaves no dataset that looks finished, and an --overwrite keeps the old one until then.
    partial = out.with_name(f".{out.name}.partial")
    extrinsics = {**{k: getattr(BoxDetectorParams(), k) for k in ("camera_translation", "camera_quaternion")},
                  **node_params(params_file, "box_detector")}
    T = transforms.pose_matrix(extrinsics["camera_translation"], extrinsics["camera_quaternion"])
    names = schema.Schema()
    ds, sizes = None, None
    summary = {"dataset": str(out), "fps": int(fps), "episodes": 0, "frames": 0,
               "skipped": {}, "incomplete": 0, "no_state": 0, "outside": 0, "unreadable": 0}
    skipped = summary["skipped"]
    try:
        for folder in tqdm(folders, desc="convert", unit="episode", disable=not progress):
            summary_file = folder / "summary.json"
            try:
                meta = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
            except (OSError, ValueError) as exc:   # a summary cut short (a full disk), not JSON
                skipped[folder.name] = f"summary.json unreadable: {exc}"
                continue
            if meta.get("result") != "success" and not include_failures:
                skipped[folder.name] = f"result {meta.get('result', 'unknown')!r}"
                continue
            if not meta.get("task"):
                skipped[folder.name] = "no task in summary.json"
                continue
            try:
                frames, counts = read_episode(folder, fps, max_state_gap_s)
            except Exception as exc:   # a broken bag (rosbags' errors are many): this episode only
                skipped[folder.name] = f"bag unreadable: {type(exc).__name__}: {exc}"
                continue
            for key in ("incomplete", "no_state", "outside", "unreadable"):
                summary[key] += counts[key]
            if len(frames) < 2:
                skipped[folder.name] = f"{len(frames)} complete observations"
                continue
            shape = (frames[0]["workspace"].shape[:2], frames[0]["wrist"].shape[:2])
            if ds is None:
                info = counts["info"]
                if info is None:
                    skipped[folder.name] = "no workspace camera_info in the bag (let the recorder keep it too)"
                    continue
                ds = schema.create(partial, fps, *shape, overwrite=True)
                sizes = shape
                (h, w), (rh, rw) = shape
                k = np.asarray(info.k, float)
                schema.write_sidecar(
                    partial, {"width": w, "height": h, "fx": k[0], "fy": k[4], "cx": k[2], "cy": k[5],
                              "T_base_camera_optical": T},
                    {"width": rw, "height": rh},
                    source=f"recorder bags of {root}", params_file=str(params_file), fps=int(fps))
            elif shape != sizes:
                skipped[folder.name] = f"images {shape} differ from the first episode's {sizes}"
                continue
            for k, frame in enumerate(frames):
                action = frames[min(k + 1, len(frames) - 1)]["state"].copy()
                if frame["setpoint"] is not None:
                    action[6] = frame["setpoint"]
                ds.add_frame({names.workspace: frame["workspace"], names.wrist: frame["wrist"],
                              names.depth: schema.encode_depth(frame["depth"]), names.state: frame["state"],
                              names.action: action, "task": meta["task"]})
            with SuppressProgressBars():
                ds.save_episode()
            summary["episodes"] += 1
            summary["frames"] += len(frames)
        if ds is not None:
            ds.stop_image_writer()
            ds.finalize()
    except BaseException:
        if ds is not None:   # closed first: lerobot writes its buffered metadata when the dataset is collected
            ds.stop_image_writer()
            ds.finalize()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if ds is None:
        raise ValueError(f"{episodes}: no episode to write ({skipped})")
    if out.exists():   # --overwrite: the old dataset goes only now
        shutil.rmtree(out)
    partial.replace(out)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episodes", help="the recorder's output_dir (or one episode folder)")
    parser.add_argument("--out", required=True, help="dataset folder to create (a LeRobotDataset)")
    parser.add_argument("--params", default="yam.yaml",
                        help="ROS params file whose box_detector section holds the camera extrinsics")
    parser.add_argument("--fps", type=int, default=5, help="frames per second at most (the recorded rate caps it)")
    parser.add_argument("--all", action="store_true", help="episodes of every result, not only successes")
    parser.add_argument("--max-state-gap", type=float, default=0.05,
                        help="largest gap between an observation's stamp and the nearest joint state [s]")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run_cli(args) -> int:
    try:
        summary = convert(args.episodes, args.out, params_file=args.params, fps=args.fps,
                          include_failures=args.all, max_state_gap_s=args.max_state_gap, overwrite=args.overwrite)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"skipvla dataset-from-bags: error: {exc}", file=sys.stderr)
        return 2
    for name, why in summary["skipped"].items():
        print(f"skipped {name}: {why}")
    print(f"{summary['dataset']}: {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps;"
          f" observations dropped: {summary['incomplete']} incomplete, {summary['no_state']} without a joint state,"
          f" {summary['outside']} before or after the episode, {summary['unreadable']} unreadable")
    return 0
