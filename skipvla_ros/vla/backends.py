"""VLA backends behind one interface (paper: pi_vla, its action chunk A_s (Eq. 3) and its VL tokens F_vl).

    backend = make_backend("lerobot", policy_path="/path/to/checkpoint")
    result = backend.chunk(obs, "put the red block in the box")   # actions [K, A], tokens [T, d], timing
    feats = backend.features(obs, "put the red block in the box") # tokens [T, d], timing

Backends, chosen by name from ``BACKENDS``:

- ``lerobot``: any lerobot policy checkpoint folder (SmolVLA, pi0, pi05, ACT, ...), loaded with its saved
  pre- and post-processors, exactly as lerobot's own inference does.
- ``scripted``: a SIM STAND-IN. Actions from the scripted sim expert (privileged physics state), charged an
  emulated inference latency; VL tokens from a real lerobot checkpoint (``feature_policy_path``).

Every call reports ``Timing``: ``compute_s`` (real computation) and ``wait_s`` (the stand-in's emulated
latency: the sleep that makes the call last that long, its own compute included). No rclpy here.
"""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

# Observation keys a backend reads (``Observation.images`` names and "state").
WORKSPACE = "workspace"
WRIST = "wrist"
STATE = "state"

# lerobot feature name -> observation key, for checkpoints that use skipvla_ros's schema
# (the tiny policy, and policies fine-tuned on datasets recorded by ``skipvla record``).
DEFAULT_FEATURE_MAP = {
    "observation.images.workspace": WORKSPACE,
    "observation.images.wrist": WRIST,
    "observation.state": STATE,
}

# Where each policy type's vision-language backbone lives, relative to the policy. Its prefix-only pass
# (``forward(inputs_embeds=[prefix, None], position_ids=...)``, the KV-cache fill before denoising) gives
# the VL tokens. SmolVLA is tested here. pi0/pi05 follow the same pattern in lerobot 0.4.4's source, but
# they need lerobot's patched transformers (``transformers.models.siglip.check``), which cannot be
# installed here: untested, listed so a real pi0/pi05 checkpoint needs no code change.
VL_BACKBONES = {
    "smolvla": "model.vlm_with_expert",
    "pi0": "model.paligemma_with_expert",
    "pi05": "model.paligemma_with_expert",
}


# lerobot 0.4.4's pi0 / pi05 / pi0_fast refuse to build without lerobot's patched transformers (the
# `fix/lerobot_openpi` branch that ``pip install "lerobot[pi]==0.4.4"`` installs from git, so it is not in
# the PyPI wheel's extras); checked before a multi-GB model is allocated.
NEEDS_PATCHED_TRANSFORMERS = ("pi0", "pi05", "pi0_fast")


def check_patched_transformers(policy_type: str) -> None:
    """Raise RuntimeError, with the fix, when ``policy_type`` needs the patched transformers and it is absent."""
    if policy_type not in NEEDS_PATCHED_TRANSFORMERS:
        return
    try:
        from transformers.models.siglip import check

        ok = check.check_whether_transformers_replace_is_installed_correctly()
    except ImportError:
        ok = False
    if not ok:
        import transformers

        raise RuntimeError(f"{policy_type} checkpoints need lerobot's patched transformers (branch"
                           f" fix/lerobot_openpi: pip install 'lerobot[pi]==0.4.4' from a checkout or git);"
                           f" this environment has transformers {transformers.__version__} from PyPI")


class ObservationError(ValueError):
    """An observation the backend cannot use (missing camera, wrong size or dtype); ``str()`` says why."""


class NoFeaturesError(RuntimeError):
    """The policy has no vision-language backbone to read tokens from (e.g. ACT)."""


def parse_feature_map(entries) -> dict[str, str]:
    """``feature=observation`` entries (the vla node's ``feature_map``, ``train-scorer --feature-map``) as a dict."""
    out = {}
    for entry in entries:
        name, sep, key = entry.partition("=")
        if not sep or not name.strip() or not key.strip():
            raise ValueError(f"feature_map entry {entry!r}: expected feature=observation")
        out[name.strip()] = key.strip()
    return out


@dataclass
class Observation:
    """One synchronised observation O_s, p_s."""

    images: dict[str, np.ndarray]  # camera name -> [H, W, 3] uint8 RGB
    state: np.ndarray  # [7]: joint1..joint6 [rad], gripper opening [m]
    stamp: float = 0.0  # seconds (the images' common stamp)
    objects: list | None = None  # sim ground truth (standins.yam_sim.SimObject), `scripted` backend only


@dataclass
class Timing:
    compute_s: float  # real computation (pre-processing, model, post-processing)
    wait_s: float = 0.0  # slept to make up the emulated latency (stand-ins only)

    @property
    def total_s(self) -> float:
        return self.compute_s + self.wait_s


@dataclass
class ChunkResult:
    actions: np.ndarray  # [K, A], post-processed (the robot's units)
    tokens: np.ndarray | None  # [T, d] from the same forward pass; None for a policy without VL tokens
    timing: Timing


@dataclass
class FeaturesResult:
    tokens: np.ndarray  # [T, d]
    timing: Timing


class Backend(ABC):
    """``chunk(obs, task)`` and ``features(obs, task)``, each timed; shapes known after construction."""

    chunk_size: int  # K
    action_dim: int  # A
    cameras: tuple[str, ...]  # the observation images it reads

    @abstractmethod
    def chunk(self, obs: Observation, task: str) -> ChunkResult: ...

    @abstractmethod
    def features(self, obs: Observation, task: str) -> FeaturesResult: ...

    def describe(self) -> str:
        return type(self).__name__

    def token_layout(self) -> str:
        """A short id of what the VL tokens mean ("" where unknown): a scorer reads only the tokens it was
        trained on (``skipvla train-scorer`` saves it, the planner compares it with the latents')."""
        return ""

    def reset(self) -> None:
        """A new episode begins: drop what the backend keeps from the last one (lerobot's
        ``predict_action_chunk`` keeps nothing between calls; the scripted stand-in keeps its expert's plan)."""


class _PrefixDone(Exception):
    """Raised by the prefix tap to end a features-only pass once the VL tokens are known."""


class PrefixTap:
    """Records the VL tokens of a policy's prefix pass: the VLM output over [image tokens per camera,
    language tokens, (state token)] after ``embed_prefix``, padding positions removed.

    lerobot calls the backbone as ``backbone.forward(...)`` (not ``backbone(...)``), so module hooks do
    not fire; the tap replaces ``forward`` on that one instance. With ``stop`` set, it ends the pass right
    after the prefix (a features-only request skips the denoising steps) by raising ``_PrefixDone``.
    """

    def __init__(self, backbone):
        self._forward = backbone.forward
        backbone.forward = self
        self.tokens: np.ndarray | None = None
        self.stop = False

    def __call__(self, *args, **kwargs):
        out = self._forward(*args, **kwargs)
        embeds = kwargs.get("inputs_embeds")
        if embeds is not None and len(embeds) == 2 and embeds[0] is not None and embeds[1] is None:
            import torch

            # position_ids = cumsum(pad_mask) - 1: a padding position repeats its predecessor's id.
            pos = kwargs["position_ids"][0]
            valid = torch.diff(pos, prepend=pos.new_full((1,), -1)) > 0
            self.tokens = out[0][0][0][valid].float().cpu().numpy()
            if self.stop:
                raise _PrefixDone
        return out


def _attr_path(obj, path: str):
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


class LeRobotBackend(Backend):
    """Any lerobot policy checkpoint folder with its saved processors.

    ``feature_map``: policy input feature -> observation key (``workspace``, ``wrist``, ``state`` or any
    camera name the caller supplies). ``vlm_path``: SmolVLA only, a local copy of its VLM (config,
    processor, tokenizer) replacing the checkpoint's ``vlm_model_name``. ``resize_images``: resize camera
    images to the policy's input size instead of rejecting a mismatch. ``torch_threads`` > 0 sets torch's
    (process-wide) intra-op thread count.
    """

    def __init__(self, policy_path: str, feature_map: dict[str, str] | None = None, device: str = "cpu",
                 torch_threads: int = 0, resize_images: bool = False, vlm_path: str = ""):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.configs.types import FeatureType
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        if torch_threads > 0:
            torch.set_num_threads(torch_threads)
        self.policy_path = os.path.expanduser(str(policy_path))
        if self.policy_path.startswith((os.sep, ".")) and not os.path.isdir(self.policy_path):
            raise FileNotFoundError(f"policy checkpoint folder {self.policy_path} not found (the tiny test policy:"
                                    f" `skipvla make-tiny-policy DIR` writes DIR/policy)")
        self.device = device
        self.resize_images = resize_images
        config = PreTrainedConfig.from_pretrained(self.policy_path)
        config.device = device
        pre_overrides = {"device_processor": {"device": device}}
        if vlm_path:
            vlm_path = os.path.expanduser(vlm_path)
            if config.type != "smolvla":
                raise ValueError(f"vlm_path applies to smolvla checkpoints only, not {config.type!r}")
            config.vlm_model_name = vlm_path
            pre_overrides["tokenizer_processor"] = {"tokenizer_name": vlm_path}
        self.policy_type = config.type
        check_patched_transformers(config.type)
        self.policy = get_policy_class(config.type).from_pretrained(self.policy_path, config=config)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            config, pretrained_path=self.policy_path, preprocessor_overrides=pre_overrides,
            postprocessor_overrides={"device_processor": {"device": "cpu"}})

        feature_map = dict(DEFAULT_FEATURE_MAP if feature_map is None else feature_map)
        self.inputs: dict[str, tuple[str, tuple[int, ...], bool]] = {}  # feature -> (obs key, shape, is image)
        for name, feature in config.input_features.items():
            if ".empty_camera_" in name:  # SmolVLA pads these itself
                continue
            if name not in feature_map:
                raise ValueError(f"policy input {name!r} has no observation in the feature map {feature_map}")
            if feature.type not in (FeatureType.VISUAL, FeatureType.STATE):
                raise ValueError(f"policy input {name!r} of type {feature.type.name} is not supported")
            self.inputs[name] = (feature_map[name], tuple(feature.shape), feature.type == FeatureType.VISUAL)
        self.cameras = tuple(key for key, _, is_image in self.inputs.values() if is_image)
        self.action_dim = int(config.output_features["action"].shape[0])
        self.chunk_size = int(getattr(config, "n_action_steps", None) or getattr(config, "chunk_size", 1))
        self.tap = PrefixTap(_attr_path(self.policy, VL_BACKBONES[config.type])) \
            if config.type in VL_BACKBONES else None

    def describe(self) -> str:
        import torch

        return f"lerobot {self.policy_type} {self.policy_path} ({self.device}, {torch.get_num_threads()} torch threads)"

    def token_layout(self) -> str:
        """The policy's config.json (content, not path: a checkpoint copied to the robot PC keeps it; a hub id
        where there is no folder), the observation fed to each input (two cameras swapped differ) and the
        resize. Not the weights: a fine-tune with the VLM frozen has the same tokens (one that trained it
        does not, unseen); nor ``vlm_path``: the config names the VLM, a local copy of it is the same one."""
        import hashlib
        import json

        from pathlib import Path

        config = Path(self.policy_path, "config.json")
        h = hashlib.sha256(config.read_bytes() if config.is_file() else self.policy_path.encode())
        h.update(json.dumps(sorted((name, key) for name, (key, _, _) in self.inputs.items())).encode())
        h.update(b"resize" if self.resize_images else b"")
        return h.hexdigest()[:12]

    @property
    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.policy.parameters())

    def _batch(self, obs: Observation, task: str) -> dict:
        import cv2
        from lerobot.policies.utils import prepare_observation_for_inference

        raw = {}
        for name, (key, shape, is_image) in self.inputs.items():
            if is_image:
                image = obs.images.get(key)
                if image is None:
                    raise ObservationError(f"camera {key!r} (policy input {name}) is missing")
                image = np.asarray(image)
                if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                    raise ObservationError(f"camera {key!r}: expected [H, W, 3] uint8 RGB, got {image.dtype}"
                                           f" {list(image.shape)}")
                want = (shape[1], shape[2])
                if image.shape[:2] != want:
                    if not self.resize_images:
                        raise ObservationError(f"camera {key!r}: {image.shape[1]}x{image.shape[0]}, policy input"
                                               f" {name} expects {want[1]}x{want[0]} (or set resize_images)")
                    image = cv2.resize(image, (want[1], want[0]), interpolation=cv2.INTER_AREA)
                raw[name] = image
            else:
                state = np.asarray(obs.state, dtype=np.float32).reshape(-1)
                if state.shape != shape:
                    raise ObservationError(f"state has {state.size} values, policy input {name} expects {shape}")
                if not np.all(np.isfinite(state)):
                    raise ObservationError("state is not finite")
                raw[name] = state
        return self.preprocessor(prepare_observation_for_inference(raw, self.device, task))

    def chunk(self, obs: Observation, task: str) -> ChunkResult:
        import torch

        t0 = time.perf_counter()
        batch = self._batch(obs, task)
        if self.tap is not None:
            self.tap.tokens, self.tap.stop = None, False
        with torch.inference_mode():
            actions = self.postprocessor(self.policy.predict_action_chunk(batch))
        actions = actions[0, : self.chunk_size].float().numpy()
        tokens = self.tap.tokens if self.tap is not None else None
        return ChunkResult(actions, tokens, Timing(time.perf_counter() - t0))

    def token_grid(self, camera: str) -> dict | None:
        """Where ``camera``'s image tokens sit in the VL tokens: {offset, rows, cols, policy_input [w, h],
        padded [w, h]} (see ``core.scorer.grid_spec``); None where not known: policies other than SmolVLA
        (PI0/PI05 are not built here to check their layout), image special tokens on, a camera the policy
        does not read."""
        import torch

        config = self.policy.config
        if self.policy_type != "smolvla" or getattr(config, "add_image_special_tokens", False) \
                or not config.resize_imgs_with_padding:
            return None
        images = [(key, shape) for key, shape, is_image in self.inputs.values() if is_image]
        keys = [key for key, _ in images]
        if camera not in keys:
            return None
        index = keys.index(camera)
        width, height = config.resize_imgs_with_padding
        with torch.inference_mode():
            n = int(self.policy.model.vlm_with_expert.embed_image(torch.zeros(1, 3, height, width)).shape[1])
        side = int(round(n ** 0.5))
        if side * side != n or width != height:
            return None
        _, h, w = images[index][1]
        return {"offset": index * n, "rows": side, "cols": side, "policy_input": [w, h], "padded": [width, height]}

    def features(self, obs: Observation, task: str) -> FeaturesResult:
        import torch

        if self.tap is None:
            raise NoFeaturesError(f"policy type {self.policy_type!r} has no vision-language backbone to read"
                                  f" VL tokens from (types with one: {sorted(VL_BACKBONES)})")
        t0 = time.perf_counter()
        batch = self._batch(obs, task)
        self.tap.tokens, self.tap.stop = None, True
        try:
            with torch.inference_mode():
                self.policy.predict_action_chunk(batch)
        except _PrefixDone:
            pass
        finally:
            self.tap.stop = False
        if self.tap.tokens is None:
            raise RuntimeError(f"{self.policy_type}: the VL backbone's prefix pass did not run")
        return FeaturesResult(self.tap.tokens, Timing(time.perf_counter() - t0))


class ScriptedBackend(Backend):
    """SIM STAND-IN for a VLA: actions from the scripted sim expert, VL tokens from a real lerobot policy.

    ``latency_s`` (default 0.25 s) emulates a pi0.5-class model's chunk latency on robot-side compute;
    a features-only request costs a VLM prefix pass on a real VLA, emulated as ``features_latency_frac`` of
    it (default 0.6: the prefix share of pi0's 73 ms, 46 ms of image encoding and forward pass). A call
    lasts its emulated latency: the real compute (expert + lerobot features, which stand for the emulated
    model's own forward pass) counts toward it and the rest is slept; a compute longer than the latency
    (the tiny SmolVLA on a slow CPU) is not cut short, so the latency is a floor.
    The observation must carry ``objects`` (sim ground truth, /sim/objects).
    """

    def __init__(self, feature_policy_path: str, latency_s: float = 0.25, features_latency_frac: float = 0.6,
                 chunk_size: int = 50, control_rate_hz: float = 30.0, feature_map: dict[str, str] | None = None,
                 device: str = "cpu", torch_threads: int = 0, resize_images: bool = False, vlm_path: str = "",
                 expert_options: dict | None = None):
        if latency_s < 0 or features_latency_frac < 0:
            raise ValueError("latencies must be >= 0")
        self.features_backend = LeRobotBackend(feature_policy_path, feature_map, device, torch_threads,
                                               resize_images, vlm_path)
        self.latency_s = latency_s
        self.features_latency_s = latency_s * features_latency_frac
        self.chunk_size = chunk_size
        self.action_dim = 7
        self.cameras = self.features_backend.cameras
        self.control_rate_hz = control_rate_hz
        self.expert_options = dict(expert_options or {})
        self._expert = None
        self._expert_task = None

    def describe(self) -> str:
        return (f"scripted sim expert (stand-in, emulated latency {self.latency_s * 1e3:.0f} ms) + features from"
                f" {self.features_backend.describe()}")

    def token_layout(self) -> str:
        return self.features_backend.token_layout()

    def reset(self) -> None:
        self._expert_task = None        # the next call of expert() closes this one and starts a new one

    def expert(self, task: str):
        """The scripted expert for ``task`` (one per episode and task text; a new text starts a new expert)."""
        if self._expert is None or task != self._expert_task:
            from skipvla_ros.standins.expert import ScriptedExpert

            kind, colour = sim_task(task)
            if self._expert is not None:
                self._expert.close()
            self._expert = ScriptedExpert(kind, colour=colour, control_rate_hz=self.control_rate_hz,
                                          **self.expert_options)
            self._expert_task = task
        return self._expert

    def chunk(self, obs: Observation, task: str) -> ChunkResult:
        if obs.objects is None:
            raise ObservationError("the scripted stand-in needs the sim's objects (/sim/objects); none received")
        t0 = time.perf_counter()
        actions = np.asarray(self.expert(task).chunk(np.asarray(obs.state, dtype=float), obs.objects,
                                                     self.chunk_size), dtype=np.float32)
        tokens = self.features_backend.features(obs, task).tokens
        return ChunkResult(actions, tokens, _emulate(time.perf_counter() - t0, self.latency_s))

    def features(self, obs: Observation, task: str) -> FeaturesResult:
        result = self.features_backend.features(obs, task)
        return FeaturesResult(result.tokens, _emulate(result.timing.compute_s, self.features_latency_s))


def _emulate(compute_s: float, latency_s: float) -> Timing:
    """Sleep what is left of ``latency_s`` after ``compute_s`` of real work."""
    wait = max(0.0, latency_s - compute_s)
    time.sleep(wait)
    return Timing(compute_s, wait)


def sim_task(text: str) -> tuple[str, str]:
    """The stand-in sim's (task, colour) whose instruction (``yam_sim.task_text``) is ``text``."""
    from skipvla_ros.standins import yam_sim

    for task in yam_sim.TASKS:
        for colour in yam_sim.COLOURS:
            if yam_sim.task_text(task, colour) == text.strip():
                return task, colour
    raise ValueError(f"the scripted stand-in knows only the sim's instructions, not {text!r}"
                     f" (e.g. {yam_sim.task_text('single')!r})")


BACKENDS: dict[str, type[Backend]] = {"lerobot": LeRobotBackend, "scripted": ScriptedBackend}


def make_backend(name: str, **options) -> Backend:
    """A backend by name (``BACKENDS``), constructed with its keyword options."""
    if name not in BACKENDS:
        raise ValueError(f"unknown VLA backend {name!r}; one of {sorted(BACKENDS)}")
    return BACKENDS[name](**options)
