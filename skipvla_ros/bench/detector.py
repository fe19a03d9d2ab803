"""``skipvla bench detector``: the box detector on seeded scenes of the PyBullet YAM STAND-IN
(``YamSim``: three 4 cm blocks and the open box on the table, the arm at home) against the sim's ground
truth, with the workspace camera of ``config/sim.yaml`` (the same extrinsics and field of view).

Per scene: recall (every block and the box matched by a box whose centroid is within ``--match-mm``),
phantoms (boxes matching no object), centroid error of the matches; an empty table (objects moved
away) must give no box. Time per frame of each mask source, arm removal (link boxes at the joint state)
included: ``geometric`` on every scene; ``fastsam`` on a few with a RANDOMLY INITIALISED model of the
FastSAM-s architecture (yolov8s-seg, one class; nothing is downloaded), so its time is real and its
masks are not (its recall is not measured). Last line: one JSON object.

``--figure PATH`` also draws the boxes of the first scene over its camera frame (PNG).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def random_fastsam_weights(path: str | Path, scale: str = "s", seed: int = 0) -> Path:
    """Save a randomly initialised FastSAM-like model (the yolov8-seg architecture that ships inside
    ultralytics, one class, as FastSAM-s is at scale ``s``) to ``path``: it loads and runs through the
    same code as real FastSAM weights, for offline tests and timing. Nothing is downloaded."""
    from skipvla_ros.core.detection import _ultralytics_offline

    _ultralytics_offline()
    import torch
    from ultralytics import YOLO
    from ultralytics.nn.tasks import SegmentationModel, yaml_model_load

    torch.manual_seed(seed)
    model = YOLO(f"yolov8{scale}-seg.yaml")
    args = getattr(model.model, "args", {})
    model.model = SegmentationModel(yaml_model_load(f"yolov8{scale}-seg.yaml"), nc=1, verbose=False)
    model.model.names = {0: "object"}
    model.model.task, model.model.args = "segment", args
    model.save(str(path))
    return Path(path)


def sim_camera() -> dict:
    """The workspace camera of config/sim.yaml's sim_arm section, as a YamSim camera_config."""
    import yaml

    from skipvla_ros import rosenv
    from skipvla_ros.core import transforms

    p = yaml.safe_load(rosenv.config_path("sim.yaml").read_text())["sim_arm"]["ros__parameters"]
    return {"T_base_camera": transforms.pose_matrix(p["workspace_camera_translation"],
                                                    p["workspace_camera_quaternion"]),
            "fov_deg": float(p["workspace_fov_deg"])}


def match(boxes, truth: np.ndarray, radius: float) -> tuple[np.ndarray, int]:
    """(centroid error [m] per ground-truth object, NaN where unmatched; number of unmatched boxes).
    Greedy, closest pairs first."""
    errors = np.full(len(truth), np.nan)
    if not boxes:
        return errors, 0
    d = np.linalg.norm(np.array([b.center for b in boxes])[:, None] - truth[None], axis=2)
    used_b, used_t = set(), set()
    for flat in np.argsort(d, axis=None):
        i, j = np.unravel_index(flat, d.shape)
        if d[i, j] > radius:
            break
        if i not in used_b and j not in used_t:
            used_b.add(i)
            used_t.add(j)
            errors[j] = d[i, j]
    return errors, len(boxes) - len(used_b)


def draw(rgb: np.ndarray, boxes, camera, T_base_cam: np.ndarray, path: Path, truth=None) -> None:
    """Boxes (edges of each AABB projected into the frame, with its id) over the frame; PNG at ``path``."""
    import cv2

    img = np.ascontiguousarray(rgb[..., ::-1])  # BGR for cv2
    T_cam_base = np.linalg.inv(T_base_cam)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / 2
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]

    def project(p):
        pc = p @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        return np.stack([camera.fx * pc[:, 0] / pc[:, 2] + camera.cx, camera.fy * pc[:, 1] / pc[:, 2] + camera.cy], 1)

    for k, box in enumerate(boxes):
        uv = project(box.center + corners * box.extents).round().astype(int)
        for a, b in edges:
            cv2.line(img, tuple(uv[a]), tuple(uv[b]), (255, 230, 0), 1, cv2.LINE_AA)
        top = uv[[1, 3, 5, 7]]
        cv2.putText(img, f"box {k}", (int(top[:, 0].min()), int(top[:, 1].min()) - 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (255, 255, 255), 1, cv2.LINE_AA)
    for c in truth if truth is not None else []:
        u, v = project(np.asarray(c)[None])[0].round().astype(int)
        cv2.drawMarker(img, (u, v), (0, 0, 255), cv2.MARKER_CROSS, 8, 1)
    cv2.putText(img, "detected boxes (axis-aligned, base frame); red +: ground-truth centres (PyBullet stand-in)",
                (6, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (40, 40, 40), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def _percentiles(values) -> tuple[float, float]:
    values = np.asarray(values, float)
    return (float(np.percentile(values, 50)), float(np.percentile(values, 95))) if values.size else (np.nan, np.nan)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="skipvla bench detector", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 scenes, fastsam on 2 frames")
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--stride", type=int, default=2, help="detector pixel stride (2 for 640x480)")
    ap.add_argument("--fastsam-frames", type=int, default=5, help="frames timed with the random-init FastSAM")
    ap.add_argument("--match-mm", type=float, default=20.0, help="a box within this of an object finds it")
    ap.add_argument("--figure", type=Path, help="write the first scene's boxes over its frame here (PNG)")
    args = ap.parse_args(argv)
    n_scenes = 10 if args.quick else args.scenes
    n_fastsam = 2 if args.quick else args.fastsam_frames

    from skipvla_ros.core import robot_model
    from skipvla_ros.core.arm_boxes import ArmBoxes
    from skipvla_ros.core.detection import CameraModel, Detector, DetectorConfig, make_mask_source
    from skipvla_ros.standins.yam_sim import YamSim

    W, H = args.width, args.height
    sim = YamSim("single", seed=0, camera_config=sim_camera())
    camera = CameraModel(W, H, *sim.intrinsics(W, H))
    T = sim.workspace_extrinsics()
    arm = ArmBoxes()
    config = DetectorConfig(stride=args.stride)
    geometric = Detector(make_mask_source("geometric"), config)

    def frame(detector, rgb, depth):
        tic = time.perf_counter()
        exclude = arm.at(dict(zip(robot_model.ALL_JOINTS, sim.joint_positions())))
        boxes = detector.detect(depth, camera, T, rgb=rgb, exclude_boxes=exclude)
        return boxes, (time.perf_counter() - tic) * 1e3

    errors, phantoms, ms = [], 0, {"geometric": [], "fastsam": []}
    frames = []
    rgb0, depth0 = sim.render_workspace(W, H)
    frame(geometric, rgb0, depth0)  # first call: Open3D start-up, not counted
    for seed in range(n_scenes):
        sim.reset(seed)
        rgb, depth = sim.render_workspace(W, H)
        truth = np.array([o.position for o in sim.objects()])
        boxes, dt = frame(geometric, rgb, depth)
        e, extra = match(boxes, truth, args.match_mm / 1e3)
        errors.append(e)
        phantoms += extra
        ms["geometric"].append(dt)
        if len(frames) < n_fastsam:
            frames.append((rgb, depth))
        if seed == 0 and args.figure:
            draw(rgb, boxes, camera, T, args.figure, truth)

    # The empty table: every object moved far below it.
    snap = sim.snapshot()
    for name in snap["objects"]:
        snap["objects"][name][0] = [5.0, 5.0, -5.0]
    sim.apply_snapshot(snap)
    empty_boxes, _ = frame(geometric, *sim.render_workspace(W, H))

    with tempfile.TemporaryDirectory() as tmp:
        weights = random_fastsam_weights(Path(tmp) / "random-fastsam-s.pt", scale="s")
        source = make_mask_source("fastsam", weights=weights, conf=0.0, max_det=32)  # random: low scores
        source.warm_up(W, H)
        fastsam = Detector(source, config)
        for rgb, depth in frames:
            ms["fastsam"].append(frame(fastsam, rgb, depth)[1])

    errors = np.concatenate(errors)
    found = errors[np.isfinite(errors)] * 1e3
    p50, p95 = _percentiles(found)
    result = {
        "bench": "detector",
        "stand_in": "PyBullet YamSim scenes (3 blocks + open box), camera of config/sim.yaml",
        "scenes": n_scenes, "frame": f"{W}x{H}", "stride": args.stride,
        "recall": round(float(np.isfinite(errors).mean()), 4),
        "phantoms": int(phantoms), "empty_table_boxes": len(empty_boxes),
        "centroid_err_mm_p50": round(p50, 2), "centroid_err_mm_p95": round(p95, 2),
        "centroid_err_mm_max": round(float(found.max()), 2) if found.size else None,
        "ms_p50": {k: round(_percentiles(v)[0], 1) for k, v in ms.items()},
        "ms_p95": {k: round(_percentiles(v)[1], 1) for k, v in ms.items()},
        "fastsam_frames": len(ms["fastsam"]),
        "fastsam_weights": "random-init yolov8s-seg, 1 class (FastSAM-s architecture): time only",
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
