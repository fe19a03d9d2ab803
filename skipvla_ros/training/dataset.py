"""The demonstration dataset's schema: a LeRobotDataset (v3.0, lerobot 0.4.4, PNG images, no videos)
with the features below and a sidecar ``meta/skipvla.json`` with the cameras. No rclpy.

Features (per frame, at ``fps``):

- ``observation.images.workspace``: the workspace camera, rgb uint8 [H, W, 3] (the policy's camera);
- ``observation.images.wrist``: the wrist camera, rgb uint8 [h, w, 3];
- ``observation.depth.workspace``: the workspace depth registered to its colour image, as millimetres
  (uint16, 0 = no return) packed into a lossless 3-channel PNG: R = mm // 256, G = mm % 256, B = 0
  (lerobot 0.4.4 stores 3-channel images only; :func:`encode_depth` / :func:`decode_depth`);
- ``observation.state`` [7] float32: ``joint1``..``joint6`` [rad], ``gripper`` opening [m];
- ``action`` [7] float32: the joint-position target of the same joints (where the arm is commanded to
  be at the next frame);
- the task string (lerobot's ``task``), e.g. "put the red block in the box".

``meta/skipvla.json``: ``cameras.workspace`` = {width, height, fx, fy, cx, cy, T_base_camera_optical
(4x4, row-major lists)}, ``cameras.wrist`` = {width, height, fx, fy, cx, cy} (it moves with the
gripper: no fixed extrinsics), ``depth`` = {feature, encoding, unit}, ``state_names``, and what
recorded it (``source``, ``control_rate_hz``, ``frame_stride``). A user's dataset needs the same
features (other names through :class:`Schema`) and this file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SIDECAR = "meta/skipvla.json"
SCHEMA_VERSION = "skipvla_ros/1"
DEPTH_ENCODING = "uint16 millimetres packed into RGB: R = mm // 256, G = mm % 256, B = 0; 0 = no return"
STATE_NAMES = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper"]


@dataclass(frozen=True)
class Schema:
    """Feature names (a user's dataset may name them differently)."""
    workspace: str = "observation.images.workspace"
    wrist: str = "observation.images.wrist"
    depth: str = "observation.depth.workspace"
    state: str = "observation.state"
    action: str = "action"


def features(workspace_hw: tuple[int, int], wrist_hw: tuple[int, int], schema: Schema = Schema()) -> dict:
    """The LeRobotDataset ``features`` of the schema."""
    def image(hw):
        return {"dtype": "image", "shape": (int(hw[0]), int(hw[1]), 3), "names": ["height", "width", "channels"]}

    return {
        schema.workspace: image(workspace_hw),
        schema.wrist: image(wrist_hw),
        schema.depth: image(workspace_hw),
        schema.state: {"dtype": "float32", "shape": (7,), "names": list(STATE_NAMES)},
        schema.action: {"dtype": "float32", "shape": (7,), "names": list(STATE_NAMES)},
    }


def create(out: str | Path, fps: float, workspace_hw: tuple[int, int], wrist_hw: tuple[int, int],
           overwrite: bool = False):
    """A new, empty LeRobotDataset of the schema at ``out`` (PNG images, no videos); an existing ``out`` is
    an error unless ``overwrite``."""
    import shutil

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out).expanduser().resolve()
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists (pass --overwrite to replace it)")
        shutil.rmtree(out)
    return LeRobotDataset.create(repo_id=f"local/{out.name}", fps=int(round(fps)), root=out, robot_type="yam",
                                 features=features(workspace_hw, wrist_hw), use_videos=False, image_writer_threads=2)


def encode_depth(depth_m: np.ndarray) -> np.ndarray:
    """float metres [H, W] (0 or NaN = unknown) -> the 3-channel uint8 image of the schema."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0)
    mm = np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16)
    out = np.zeros(mm.shape + (3,), dtype=np.uint8)
    out[..., 0] = mm >> 8
    out[..., 1] = mm & 0xFF
    return out


def decode_depth(image: np.ndarray) -> np.ndarray:
    """The schema's depth image (uint8 [H, W, 3]) -> float32 metres [H, W], 0 where unknown."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"depth image must be uint8 [H, W, 3] ({DEPTH_ENCODING}), got {image.dtype} {list(image.shape)}")
    if image[..., 2].any():     # a colour image or a colour-mapped depth: no millimetres in it
        raise ValueError(f"depth image has a non-zero blue channel: not {DEPTH_ENCODING}")
    mm = image[..., 0].astype(np.uint16) << 8 | image[..., 1].astype(np.uint16)
    return mm.astype(np.float32) / 1000.0


def write_sidecar(root: str | Path, workspace: dict, wrist: dict, schema: Schema = Schema(), **recorded) -> Path:
    """Write ``meta/skipvla.json``: cameras (see the module docstring) and what recorded the data."""
    path = Path(root) / SIDECAR
    T = np.asarray(workspace["T_base_camera_optical"], dtype=float).reshape(4, 4)
    body = {
        "schema": SCHEMA_VERSION,
        "features": schema.__dict__,
        "cameras": {"workspace": {**workspace, "T_base_camera_optical": T.tolist()}, "wrist": dict(wrist)},
        "depth": {"feature": schema.depth, "encoding": DEPTH_ENCODING, "unit": "mm"},
        "state_names": list(STATE_NAMES),
        **recorded,
    }
    path.write_text(json.dumps(body, indent=1))
    return path


def _decode_png(cell: dict) -> np.ndarray:
    """A stored image (lerobot's {bytes, path} struct) -> uint8 RGB [H, W, 3] (PIL wrote it as RGB)."""
    import cv2

    data = cell.get("bytes")
    if data is None:
        raise ValueError(f"image {cell.get('path')!r} is not embedded in the dataset's parquet files")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("an image of the dataset could not be decoded")
    return np.ascontiguousarray(image[..., ::-1])


class DemoDataset:
    """Read side of a dataset of the schema: per-frame arrays, images on demand.

    ``state`` [N, 7], ``episode`` [N], ``frame`` [N] (index within the episode), ``tasks`` [N] (str);
    ``episodes``: {episode index: (first row, end row)}; ``workspace_camera`` (a detection.CameraModel)
    and ``T_base_camera`` (4x4) from the sidecar. Rows are the dataset's global frame ``index`` order.
    """

    def __init__(self, root: str | Path):
        os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local folder: nothing is fetched
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from skipvla_ros.core.detection import CameraModel

        self.root = Path(root).expanduser().resolve()
        sidecar = self.root / SIDECAR
        if not (self.root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"{self.root}: not a LeRobotDataset (no meta/info.json); record one with"
                                    " `skipvla record --task single --episodes N --out DIR`")
        if not sidecar.is_file():
            raise FileNotFoundError(f"{self.root}: no {SIDECAR} (camera intrinsics and extrinsics); see"
                                    " skipvla_ros/training/dataset.py for its fields")
        self.meta = json.loads(sidecar.read_text())
        names = self.meta.get("features", {})
        unknown = sorted(set(names) - set(Schema.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{sidecar}: unknown features {unknown} (known: {sorted(Schema.__dataclass_fields__)})")
        self.schema = Schema(**names)
        self.lerobot = LeRobotDataset(repo_id=f"local/{self.root.name}", root=self.root)
        missing = [k for k in self.schema.__dict__.values() if k not in self.lerobot.features]
        if missing:
            raise ValueError(f"{self.root}: features {missing} missing (has {sorted(self.lerobot.features)})")
        hf = self.lerobot.hf_dataset
        for key in (self.schema.workspace, self.schema.wrist, self.schema.depth):
            if self.lerobot.features[key].get("dtype") != "image" or key not in hf.column_names:
                raise ValueError(f"{self.root}: {key} is stored as {self.lerobot.features[key].get('dtype')!r}, not"
                                 " as images: record with use_videos=False (PNG frames; videos need FFmpeg for"
                                 " torchcodec, which this install lacks)")
        cols = hf.with_format("numpy", columns=[self.schema.state, self.schema.action, "episode_index", "frame_index",
                                                "index", "task_index"])[:]
        order = np.argsort(cols["index"], kind="stable")
        if not np.array_equal(cols["index"][order], np.arange(len(order))):
            raise ValueError(f"{self.root}: frame indices are not 0..N-1")
        self._rows = order                                   # global index -> hf row
        self.state = np.asarray(cols[self.schema.state], dtype=np.float64)[order]
        names = (self.lerobot.features[self.schema.state].get("names") or STATE_NAMES)
        names = list(names.values())[0] if isinstance(names, dict) else list(names)   # lerobot: list, or {axis: list}
        if self.state.ndim != 2 or self.state.shape[1] != len(STATE_NAMES) or names != STATE_NAMES:
            raise ValueError(f"{self.root}: {self.schema.state} must be {STATE_NAMES} (gripper opening in m), got"
                             f" {list(self.state.shape[1:])} values named {names}: the labels read the gripper and"
                             " the kinematics from those columns")
        self.action = np.asarray(cols[self.schema.action], dtype=np.float64)[order]
        if self.action.shape != self.state.shape:
            raise ValueError(f"{self.root}: {self.schema.action} must be {STATE_NAMES} as the state, got"
                             f" {list(self.action.shape[1:])} values: the labels read the gripper's commanded"
                             " opening from it")
        self.episode = np.asarray(cols["episode_index"], dtype=np.int64)[order]
        self.frame = np.asarray(cols["frame_index"], dtype=np.int64)[order]
        task_names = {int(i): t for t, i in zip(self.lerobot.meta.tasks.index, self.lerobot.meta.tasks["task_index"])}
        self.tasks = np.array([task_names[int(i)] for i in np.asarray(cols["task_index"])[order]], dtype=object)
        self.episodes: dict[int, tuple[int, int]] = {}
        for e in np.unique(self.episode):
            rows = np.flatnonzero(self.episode == e)
            if not np.array_equal(self.frame[rows], np.arange(len(rows))) or rows[-1] - rows[0] + 1 != len(rows):
                raise ValueError(f"{self.root}: episode {int(e)}'s frames are not one run of frame_index 0..n-1")
            self.episodes[int(e)] = (int(rows[0]), int(rows[-1]) + 1)
        try:
            ws = self.meta["cameras"]["workspace"]
            self.workspace_camera = CameraModel(int(ws["width"]), int(ws["height"]), float(ws["fx"]),
                                                float(ws["fy"]), float(ws["cx"]), float(ws["cy"]))
            self.T_base_camera = np.asarray(ws["T_base_camera_optical"], dtype=float).reshape(4, 4)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{sidecar}: cameras.workspace needs width, height, fx, fy, cx, cy and"
                             f" T_base_camera_optical (16 values): {type(exc).__name__} {exc}") from None
        self.fps = int(self.lerobot.fps)

    def __len__(self) -> int:
        return len(self.state)

    def fingerprint(self) -> str:
        """Changes when the data does: info.json and the episodes' metadata (their stats included)."""
        import hashlib

        h = hashlib.sha256((self.root / "meta" / "info.json").read_bytes())
        for path in sorted((self.root / "meta" / "episodes").rglob("*.parquet")):
            h.update(path.read_bytes())
        return h.hexdigest()[:16]

    def sidecar_hash(self) -> str:
        """Changes with meta/skipvla.json (the cameras' intrinsics and extrinsics the labels' boxes depend on)."""
        import hashlib

        return hashlib.sha256((self.root / SIDECAR).read_bytes()).hexdigest()[:16]

    def _item(self, i: int, keys: list[str]) -> dict:
        # straight from the Arrow table and cv2 (about 1 ms a frame; the torch-formatted rows take ~50 ms)
        table = self.lerobot.hf_dataset.data
        row = int(self._rows[i])
        return {k: _decode_png(table.column(k)[row].as_py()) for k in keys}

    def workspace(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 [H, W, 3], depth float32 metres [H, W]) of frame ``i``."""
        item = self._item(i, [self.schema.workspace, self.schema.depth])
        return item[self.schema.workspace], decode_depth(item[self.schema.depth])

    def images(self, i: int) -> dict[str, np.ndarray]:
        """The policy cameras of frame ``i``: {"workspace": rgb, "wrist": rgb} (uint8 [H, W, 3])."""
        item = self._item(i, [self.schema.workspace, self.schema.wrist])
        return {"workspace": item[self.schema.workspace], "wrist": item[self.schema.wrist]}
