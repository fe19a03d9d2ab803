"""Build-once assets for the demo and the scorer benchmark: the tiny SmolVLA, recorded demonstrations,
their labels and a trained scorer, each made when missing (with progress bars) and reused after.

    assets = ensure_demo_assets()      # {"policy": ..., "scorer": ..., "dataset": ...}

Each step leaves a marker (``.skipvla_built.json``, with the step's parameters) once it finished; a
folder without it, or built with other parameters, is built again. The demo cache lives under
``~/.cache/skipvla_ros/demo/v<DEMO_VERSION>`` (bump the version when what the assets are changes).
Everything is a STAND-IN: random policy weights, scripted sim expert demonstrations.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

DEMO_VERSION = "2"
DEMO_CACHE = "~/.cache/skipvla_ros/demo"
MARKER = ".skipvla_built.json"

# The demo's sizes: the first `make demo` builds in about 30 min on 2 cores (recording about 20 of them).
# The tiny SmolVLA sees 512 px images (a 16 x 16 grid of 256 VL tokens per camera): its random tokens tell
# a block's colour only at a fine grid. At 128 px (16 tokens per camera) a linear probe's held-out R^2 of
# the colour was ~0.1, at 256 px (8 x 8) ~0.55; the scorer picked the reach target at a segment's start
# in 0.5 of held-out frames at 256 px, 1.0 at 512 px (README, Benchmarks).
DEMO_POLICY_SPEC = {"vision_image_size": 512}
DEMO_TASKS = ("single",)
# The scorer's reach target at a segment's start is the instruction's colour matched in the random tokens, and
# it needs many episodes: with 60 it reached 0.82 held-out, with 120 1.0 (2026-12-21, b9ea5d5); on the stand-in
# expert's demonstrations of 2026-12-22 (the code of 1acc5cc; the expert's grasp yaw changed in a0ba007, not isolated as the
# cause) 120 gave 0.916 / 0.851 (seeds 0 / 1; 0.85 / 0.75 at segment starts), 180 gave 1.000 (72 of 72 starts).
DEMO_EPISODES = 180
DEMO_FRAME_STRIDE = 10     # 3 fps: neighbouring frames of a segment add little
DEMO_EPOCHS = 40


def _marked(folder: Path) -> dict | None:
    marker = folder / MARKER
    return json.loads(marker.read_text()) if marker.is_file() else None


def _built(folder: Path, params: dict) -> bool:
    return _marked(folder) == json.loads(json.dumps(params))  # tuples: lists


def _mark(folder: Path, params: dict) -> None:
    (folder / MARKER).write_text(json.dumps(params, indent=1))


def ensure_policy(folder: str | Path, spec: dict | None = None) -> Path:
    """The tiny SmolVLA (``skipvla make-tiny-policy``'s builder; ``spec``: TinySpec fields other than the
    defaults) under ``folder``; returns its checkpoint folder."""
    folder = Path(folder).expanduser().resolve()
    params = {"step": "make-tiny-policy", "spec": dict(spec or {})}
    if not _built(folder, params):
        from skipvla_ros.vla.tiny_policy import TinySpec, build_tiny_smolvla

        print(f"[assets] building the tiny SmolVLA (random weights, a stand-in) in {folder}", flush=True)
        shutil.rmtree(folder, ignore_errors=True)
        build_tiny_smolvla(folder, TinySpec(**(spec or {})))
        _mark(folder, params)
    return folder / "policy"


def ensure_dataset(folder: str | Path, tasks, episodes: int, seed: int = 0, frame_stride: int = DEMO_FRAME_STRIDE,
                   progress: bool = True) -> Path:
    """A recorded and labelled dataset (``skipvla record`` + ``skipvla label``) at ``folder``: recorded again
    when what the recording depends on changed, labelled again when that or what the labels depend on did."""
    from skipvla_ros.bench.detector import sim_camera
    from skipvla_ros.training.label import LABELS, LabelConfig, label_dataset, make_detector
    from skipvla_ros.training.record import record

    folder = Path(folder).expanduser().resolve()
    # What they depend on in config/sim.yaml too: the camera (the recording), the detector (the labels).
    camera = {k: np.asarray(v).round(9).tolist() for k, v in sim_camera().items()}
    detector = {k: v for k, v in make_detector(LabelConfig().params)[3].items() if k != "params"}
    params = json.loads(json.dumps({
        "step": "record+label",
        "record": {"tasks": list(tasks), "episodes": int(episodes), "seed": int(seed),
                   "frame_stride": int(frame_stride), "camera": camera},
        "label": {"config": LabelConfig().__dict__, "detector": detector}}))
    marked = _marked(folder) or {}
    if marked.get("record") != params["record"]:
        print(f"[assets] recording {episodes} episode(s) of {', '.join(tasks)} with the scripted sim expert"
              f" (stand-in) in {folder}", flush=True)
        record(list(tasks), episodes, folder, seed=seed, frame_stride=frame_stride, overwrite=True, progress=progress)
    elif marked.get("label") != params["label"]:
        print(f"[assets] labelling {folder} again (the labels' settings changed)", flush=True)
    if marked != params:
        label_dataset(folder, progress=progress)
        assert (folder / LABELS).is_file()
        _mark(folder, params)
    return folder


def policy_key(policy: str | Path) -> str:
    """A short name of a checkpoint's content (for cache folder names)."""
    from skipvla_ros.training.train_scorer import policy_fingerprint

    return policy_fingerprint(policy)[:8]


def ensure_scorer(folder: str | Path, dataset: str | Path, policy: str | Path, progress: bool = True,
                  **train) -> Path:
    """A scorer trained (``skipvla train-scorer``) on ``dataset`` with ``policy``'s tokens at ``folder``."""
    from skipvla_ros.training.dataset import DemoDataset
    from skipvla_ros.training.label import labels_fingerprint
    from skipvla_ros.training.train_scorer import TrainConfig, policy_fingerprint, train_scorer

    folder = Path(folder).expanduser().resolve()
    config = TrainConfig(**train)
    params = {"step": "train-scorer", "dataset": DemoDataset(dataset).fingerprint(),
              "labels": labels_fingerprint(dataset), "policy": policy_fingerprint(policy), "config": config.__dict__}
    if not _built(folder, params):
        print(f"[assets] training the target scorer in {folder}", flush=True)
        shutil.rmtree(folder, ignore_errors=True)
        summary = train_scorer(dataset, str(policy), folder, config, progress=progress)
        val = summary["val_eval"]
        if val:
            print(f"[assets] scorer: validation top-1 {val['accuracy']:.3f} {val['per_task']} (held-out episodes;"
                  " the best epoch was chosen on them)", flush=True)
        _mark(folder, params)
    return folder


def ensure_demo_assets(cache_dir: str | Path | None = None, progress: bool = True) -> dict:
    """Build (once) and return the demo's assets: ``policy`` (the tiny SmolVLA checkpoint whose VL tokens
    the scorer was trained on: give the same one to the vla node), ``scorer`` (the trained scorer
    folder) and ``dataset`` (the labelled demonstrations)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    root = Path(cache_dir or DEMO_CACHE).expanduser().resolve() / f"v{DEMO_VERSION}"
    policy = ensure_policy(root / "tiny_smolvla", DEMO_POLICY_SPEC)
    dataset = ensure_dataset(root / "dataset", DEMO_TASKS, DEMO_EPISODES, progress=progress)
    scorer = ensure_scorer(root / "scorer", dataset, policy, progress=progress, epochs=DEMO_EPOCHS)
    return {"policy": policy, "scorer": scorer, "dataset": dataset}
