"""``skipvla bench detector``: the box detector against sim ground truth (stand-in scenes).

Filled in below; ``random_fastsam_weights`` is shared with the tests.
"""

from __future__ import annotations

from pathlib import Path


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
