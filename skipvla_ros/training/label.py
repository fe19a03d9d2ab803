"""``skipvla label DIR``: target labels of a recorded dataset (:mod:`skipvla_ros.core.labels`), written to
``DIR/meta/skipvla_labels.npz``, with a report of segments and label counts per episode.

Boxes come from the detector core exactly as the ``box_detector`` node makes them online: the
``box_detector`` section of a params file (``--params``, default config/sim.yaml: geometric mask source,
pixel stride 1 at 320x240) over :class:`~skipvla_ros.core.detection.DetectorConfig`'s defaults, the
arm's links cut out at the recorded joint state, the recorded depth and the sidecar's camera. The
end-effector at an event is the FK of the recorded joints (:class:`~skipvla_ros.core.kinematics.Kinematics`).

The labels file (numpy ``.npz``), one row per labelled frame (frames inside a segment, every
``--frame-stride``-th):

- ``index`` [N] the dataset's global frame index; ``episode`` [N]; ``frame`` [N] (within the episode);
- ``segment`` [N] row of the segment table; ``target`` [N] box index, -1: the target was not found
  among the frame's boxes (not used for training);
- ``boxes`` [N, M, 6] float32 (centre, extents [m], base frame; rows past ``n_boxes`` are zero),
  ``n_boxes`` [N]; ``box_rgb`` [N, M, 3] float32: the auxiliary target (mean colour in [0, 1] of the
  object under each box; NaN where unknown);
- the segment table ``seg_episode``, ``seg_start``, ``seg_end`` (the event frame), ``seg_kind``
  (``grasp`` | ``release``), ``seg_ee`` [S, 3];
- ``meta``: JSON text (the detector settings, thresholds, the dataset's fingerprint, counts).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from skipvla_ros.core import indicator

LABELS = "meta/skipvla_labels.npz"
SQUEEZE_RANGE_SLACK = 0.005   # [m] an action's gripper this far outside the travel is still an opening


@dataclasses.dataclass
class LabelConfig:
    close_below: float = indicator.CLOSE_BELOW   # [m] gripper closed below this opening
    open_above: float = indicator.OPEN_ABOVE     # [m] open above this
    squeeze_m: float = indicator.SQUEEZE_M       # [m] closed too while the fingers rest this far above the
                                                 # action's opening (the arbiter's gripper_squeeze_m); 0: off
    margin: float = 0.03          # [m] p_ee_event within the nearest box grown by this, or no label
    frame_stride: int = 1         # label every N-th frame of a segment
    params: str = "sim.yaml"      # ROS params file whose box_detector section sets the detector


def make_detector(params_file: str):
    """(Detector, remove_arm, arm_margin, settings dict) from a params file's ``box_detector`` section."""
    from skipvla_ros.core import detection
    from skipvla_ros.runner import node_params

    p = node_params(params_file, "box_detector")
    names = {f.name for f in dataclasses.fields(detection.DetectorConfig)}
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in p.items() if k in names}
    config = detection.DetectorConfig(**kwargs)
    source_name = p.get("mask_source", "geometric")
    source_args = {"weights": Path(p["fastsam_weights"]).expanduser()} if source_name == "fastsam" else {}
    detector = detection.Detector(detection.make_mask_source(source_name, **source_args), config)
    settings = {"params": params_file, "mask_source": source_name, **dataclasses.asdict(config),
                "remove_arm": bool(p.get("remove_arm", True)), "arm_margin": float(p.get("arm_margin", 0.02))}
    return detector, settings["remove_arm"], settings["arm_margin"], settings


def label_dataset(root: str | Path, config: LabelConfig = LabelConfig(), progress: bool = True) -> dict:
    """Label every episode of the dataset at ``root``; write the labels file; return the report."""
    from tqdm import tqdm

    from skipvla_ros.core import labels as core
    from skipvla_ros.core import robot_model
    from skipvla_ros.core.arm_boxes import ArmBoxes
    from skipvla_ros.core.detection import DetectionError
    from skipvla_ros.core.kinematics import Kinematics
    from skipvla_ros.training.dataset import DemoDataset

    ds = DemoDataset(root)
    detector, remove_arm, arm_margin, settings = make_detector(config.params)
    cam = ds.workspace_camera
    reading = core.GripperReading(config.close_below, config.open_above, config.squeeze_m, ds.fps)
    grip = ds.action[:, 6]
    travel = (-SQUEEZE_RANGE_SLACK, robot_model.GRIPPER_MAX_OPENING + SQUEEZE_RANGE_SLACK)
    if config.squeeze_m > 0 and len(grip) and not travel[0] <= grip.min() <= grip.max() <= travel[1]:
        raise ValueError(f"{ds.root}: the action's gripper spans [{grip.min():.4f}, {grip.max():.4f}], not an opening"
                         f" in m within the gripper's travel [0, {robot_model.GRIPPER_MAX_OPENING:.4f}]: the squeeze"
                         " reads it as the opening commanded (label with --squeeze-m 0 to read the opening alone)")
    arm = ArmBoxes() if remove_arm else None
    kin = Kinematics()
    rows, segs, episodes = [], [], []
    detect_errors = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(ds), desc="label", unit="frame", disable=not progress)
    try:
        for episode, (first, end) in ds.episodes.items():
            state = ds.state[first:end]
            found: dict[int, tuple[np.ndarray, np.ndarray]] = {}

            def boxes_at(frame: int):
                nonlocal detect_errors
                rgb, depth = ds.workspace(first + frame)
                exclude = arm.at(dict(zip(robot_model.ALL_JOINTS, state[frame])), arm_margin) if arm else ()
                try:
                    boxes = detector.detect(depth, cam, ds.T_base_camera, rgb=rgb, exclude_boxes=exclude)
                except DetectionError as e:
                    detect_errors += 1
                    bar.write(f"[label] episode {episode} frame {frame}: {e}")
                    boxes = []
                boxes = np.array([np.r_[b.center, b.extents] for b in boxes], dtype=np.float32).reshape(-1, 6)
                rgb_mean = core.box_colours(rgb, depth, boxes, cam, ds.T_base_camera)
                found[frame] = (boxes, rgb_mean.astype(np.float32))
                bar.update(1)
                return boxes

            segments = core.label_episode(state[:, 6], lambda f: kin.fk(state[f, :6])[0], boxes_at, reading,
                                          config.margin, config.frame_stride, setpoint=ds.action[first:end, 6])
            for seg in segments:
                for frame, target in zip(seg.frames, seg.targets):
                    boxes, rgb_mean = found[int(frame)]
                    rows.append({"index": first + int(frame), "episode": episode, "frame": int(frame),
                                 "segment": len(segs), "target": int(target), "boxes": boxes, "rgb": rgb_mean})
                segs.append({"episode": episode, "start": seg.start, "end": seg.end, "kind": seg.event.kind,
                             "ee": seg.ee})
            bar.update(end - first - len(found))
            episodes.append(_episode_report(episode, ds.tasks[first], end - first, segments))
    finally:
        bar.close()
        kin.close()
        if arm:
            arm.close()
    report = {"dataset": str(ds.root), "labels": str(ds.root / LABELS), "episodes": episodes,
              "frames": len(ds), "labelled": sum(r["target"] >= 0 for r in rows), "boxed": len(rows),
              "detector_errors": detect_errors, "wall_s": round(time.perf_counter() - t0, 1)}
    meta = {"dataset_fingerprint": ds.fingerprint(), "sidecar": ds.sidecar_hash(), "detector": settings,
            "label": dataclasses.asdict(config),
            "report": report}
    _write(ds.root / LABELS, rows, segs, meta)
    return report


def _episode_report(episode: int, task: str, n_frames: int, segments) -> dict:
    return {"episode": episode, "task": task, "frames": n_frames,
            "segments": [{"kind": s.event.kind, "squeeze": s.event.squeeze, "frames": f"{s.start}-{s.end}",
                          "labelled": int(np.sum(s.targets >= 0)),
                          "boxed": len(s.frames),
                          "target_box_counts": {int(t): int(c) for t, c in zip(*np.unique(s.targets, return_counts=True))}}
                         for s in segments]}


def _write(path: Path, rows: list[dict], segs: list[dict], meta: dict) -> None:
    m = max([len(r["boxes"]) for r in rows], default=0)
    m = max(m, 1)
    boxes = np.zeros((len(rows), m, 6), np.float32)
    rgb = np.full((len(rows), m, 3), np.nan, np.float32)
    for k, r in enumerate(rows):
        boxes[k, : len(r["boxes"])] = r["boxes"]
        rgb[k, : len(r["boxes"])] = r["rgb"]
    ints = lambda key: np.array([r[key] for r in rows], dtype=np.int64)  # noqa: E731
    np.savez_compressed(
        path, index=ints("index"), episode=ints("episode"), frame=ints("frame"), segment=ints("segment"),
        target=ints("target"), boxes=boxes, n_boxes=np.array([len(r["boxes"]) for r in rows], np.int64), box_rgb=rgb,
        seg_episode=np.array([s["episode"] for s in segs], np.int64), seg_start=np.array([s["start"] for s in segs], np.int64),
        seg_end=np.array([s["end"] for s in segs], np.int64), seg_kind=np.array([s["kind"] for s in segs], dtype=str),
        seg_ee=np.array([s["ee"] for s in segs], np.float64).reshape(-1, 3), meta=np.array(json.dumps(meta)))


def labelled_rows(ds, labels: dict) -> np.ndarray:
    """The rows of ``labels`` with a target and boxes; ValueError if the labels are not of this recording and
    its cameras (labelled before a change of either), or if there are none."""
    meta = labels["meta"]
    if meta["dataset_fingerprint"] != ds.fingerprint() or meta.get("sidecar", ds.sidecar_hash()) != ds.sidecar_hash():
        raise ValueError(f"{ds.root}: the labels are of another recording or other cameras (meta/skipvla.json);"
                         f" run `skipvla label {ds.root}` again")
    rows = np.flatnonzero((labels["target"] >= 0) & (labels["n_boxes"] > 0))
    if len(rows) == 0:
        raise ValueError(f"{ds.root}: no labelled frames with boxes (see the report of `skipvla label`)")
    return rows


def load_labels(root: str | Path) -> dict:
    """The labels file of the dataset at ``root`` as a dict of arrays (``meta`` parsed)."""
    path = Path(root).expanduser() / LABELS
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no labels; run `skipvla label {root}` first")
    with np.load(path) as f:
        out = {k: f[k] for k in f.files}
    out["meta"] = json.loads(str(out["meta"]))
    return out


def labels_fingerprint(root: str | Path) -> str | None:
    """A short hash of the labels of the dataset at ``root`` (their arrays, not ``meta``: the same labels
    written again have the same one); None without labels."""
    if not (Path(root).expanduser() / LABELS).is_file():
        return None
    labels = load_labels(root)
    digest = hashlib.sha256()
    for key in sorted(k for k in labels if k != "meta"):
        digest.update(key.encode() + np.ascontiguousarray(labels[key]).tobytes())
    return digest.hexdigest()[:16]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = LabelConfig()
    parser.add_argument("dir", help="a dataset folder (skipvla record, or a LeRobotDataset of the same schema)")
    parser.add_argument("--close-below", type=float, default=d.close_below,
                        help="gripper closed below this opening [m] (grasp event)")
    parser.add_argument("--open-above", type=float, default=d.open_above,
                        help="gripper open above this opening [m] (release event)")
    parser.add_argument("--squeeze-m", type=float, default=d.squeeze_m,
                        help="closed too while the fingers rest this far above the action's gripper opening [m]"
                             " (an object wider than --close-below; the arbiter's gripper_squeeze_m); 0: the"
                             " opening alone (a dataset whose action is not the commanded opening)")
    parser.add_argument("--margin", type=float, default=d.margin,
                        help="the end-effector at the event must lie within the nearest box grown by this [m]")
    parser.add_argument("--frame-stride", type=int, default=d.frame_stride, help="label every N-th frame")
    parser.add_argument("--params", default=d.params, help="ROS params file whose box_detector section is used")


def run_cli(args) -> int:
    config = LabelConfig(args.close_below, args.open_above, args.squeeze_m, args.margin, args.frame_stride, args.params)
    report = label_dataset(args.dir, config)
    for ep in report["episodes"]:
        segs = ", ".join(f"{s['kind']}{' (squeeze)' if s['squeeze'] else ''} @{s['frames']}:"
                         f" {s['labelled']}/{s['boxed']} labelled"
                         f" (targets {s['target_box_counts']})" for s in ep["segments"])
        print(f"episode {ep['episode']} ({ep['task']}, {ep['frames']} frames): {len(ep['segments'])} segments; {segs}")
    print(f"{report['labels']}: {report['labelled']} labelled frames of {report['boxed']} boxed, {report['frames']}"
          f" in all; detector errors {report['detector_errors']} ({report['wall_s']} s)")
    return 0
