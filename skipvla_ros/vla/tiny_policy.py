"""A tiny SmolVLA built fully offline: a test asset and a stand-in checkpoint, never a trained model.

``build_tiny_smolvla(out_dir)`` writes two folders:

- ``out_dir/vlm``: a tiny SmolVLM (config, image/video processor and a byte-level BPE tokenizer trained
  with ``tokenizers`` on a small built-in corpus, with the special tokens SmolVLM processors read).
  No weights: SmolVLA builds its VLM from this config (``load_vlm_weights=False``).
- ``out_dir/policy``: a lerobot SmolVLA checkpoint (``config.json``, ``model.safetensors``, the saved
  pre- and post-processor pipelines with their normalisation stats), loadable by path exactly like a
  real one (``SmolVLAPolicy.from_pretrained`` + ``make_pre_post_processors(..., pretrained_path=)``).

The checkpoint stores the absolute path of ``out_dir/vlm`` (``vlm_model_name`` and the tokenizer step's
``tokenizer_name``): keep the two folders together. Weights are random (seeded): actions and tokens
have the shapes and code paths of a real SmolVLA, not its behaviour. No rclpy, nothing downloaded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

# The observation/action schema every skipvla_ros policy uses (README: observation/action mapping).
WORKSPACE_IMAGE = "observation.images.workspace"
WRIST_IMAGE = "observation.images.wrist"
STATE = "observation.state"
ACTION = "action"
STATE_DIM = 7  # joint1..joint6 [rad] + gripper opening [m]

# Special tokens SmolVLM's processor and SmolVLA read (``tokenizer.<name>`` and ``<name>_id``).
SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
PAD_TOKEN = "<|pad|>"
BOS_TOKEN = "<|im_start|>"
EOS_TOKEN = "<|im_end|>"
UNK_TOKEN = "<|unk|>"

_COLOURS = ("red", "green", "blue", "yellow", "white", "black", "orange", "purple")
_OBJECTS = ("block", "cube", "box", "bowl", "tower", "plate", "mug")


def corpus() -> list[str]:
    """The tokenizer's training text: task instructions of the kind the graph sends, and a few words."""
    lines = []
    for c in _COLOURS:
        for o in _OBJECTS:
            lines += [f"put the {c} {o} in the box", f"pick up the {c} {o}", f"place the {c} {o} on the table"]
        for c2 in _COLOURS:
            if c2 != c:
                lines.append(f"put the {c} block and the {c2} block in the box")
    lines += ["stack the blocks into a tower", "move the arm to the hover pose above the target",
              "open the gripper", "close the gripper", "grasp the object and release it",
              "The robot arm moves over the table. It picks, places and stacks objects.",
              "0 1 2 3 4 5 6 7 8 9 , . ! ? : ; - ( ) \n"]
    return lines


@dataclass
class TinySpec:
    """Sizes of the tiny SmolVLA. Defaults: 1.33M parameters, 16 image tokens per camera, d = 128."""

    # Policy input images (C, H, W): the sizes the sim cameras publish by default (config/sim.yaml).
    workspace_shape: tuple[int, int, int] = (3, 240, 320)
    wrist_shape: tuple[int, int, int] = (3, 120, 160)
    vision_image_size: int = 128  # SigLIP input side; images are resized with padding to it
    vision_patch_size: int = 16
    vision_hidden: int = 64
    vision_layers: int = 2
    text_hidden: int = 128  # d of the VL tokens
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 2
    text_intermediate: int = 256
    scale_factor: int = 2  # pixel shuffle: (128/16)^2 / 2^2 = 16 tokens per camera
    vocab_size: int = 512
    chunk_size: int = 50
    num_steps: int = 10  # flow-matching denoising steps
    tokenizer_max_length: int = 48
    seed: int = 0
    # Normalisation stats (MEAN_STD) of state and action; zero mean, unit std by default.
    state_mean: list[float] = field(default_factory=lambda: [0.0] * STATE_DIM)
    state_std: list[float] = field(default_factory=lambda: [1.0] * STATE_DIM)


def build_tokenizer(out_dir: Path, vocab_size: int):
    """Train a byte-level BPE on ``corpus()`` and save it as a transformers fast tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    specials = [PAD_TOKEN, BOS_TOKEN, EOS_TOKEN, UNK_TOKEN, *SPECIAL_TOKENS.values()]
    tok = Tokenizer(models.BPE(unk_token=UNK_TOKEN))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(corpus(), trainer=trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD_TOKEN, bos_token=BOS_TOKEN,
                                   eos_token=EOS_TOKEN, unk_token=UNK_TOKEN, extra_special_tokens=SPECIAL_TOKENS,
                                   model_max_length=2048)
    fast.save_pretrained(out_dir)
    return fast


def build_tiny_vlm(out_dir: str | Path, spec: TinySpec | None = None) -> Path:
    """Write a tiny SmolVLM (config, processor, tokenizer; no weights) to ``out_dir``; return it."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    spec = spec or TinySpec()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    tokenizer = build_tokenizer(out, spec.vocab_size)
    head_dim = spec.text_hidden // spec.text_heads
    config = SmolVLMConfig(
        image_token_id=tokenizer.image_token_id,
        pad_token_id=tokenizer.pad_token_id,
        scale_factor=spec.scale_factor,
        vision_config={"hidden_size": spec.vision_hidden, "intermediate_size": 2 * spec.vision_hidden,
                       "num_hidden_layers": spec.vision_layers, "num_attention_heads": 2,
                       "image_size": spec.vision_image_size, "patch_size": spec.vision_patch_size},
        text_config={"model_type": "llama", "vocab_size": len(tokenizer), "hidden_size": spec.text_hidden,
                     "intermediate_size": spec.text_intermediate, "num_hidden_layers": spec.text_layers,
                     "num_attention_heads": spec.text_heads, "num_key_value_heads": spec.text_kv_heads,
                     "head_dim": head_dim, "max_position_embeddings": 512, "rms_norm_eps": 1e-5,
                     "pad_token_id": tokenizer.pad_token_id, "bos_token_id": tokenizer.bos_token_id,
                     "eos_token_id": tokenizer.eos_token_id, "tie_word_embeddings": False},
    )
    config.save_pretrained(out)
    side = {"longest_edge": spec.vision_image_size}
    image_seq_len = (spec.vision_image_size // spec.vision_patch_size) ** 2 // spec.scale_factor**2
    processor = SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=side, max_image_size=side, do_image_splitting=False),
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(size=side, max_image_size=side),
        image_seq_len=image_seq_len,
    )
    processor.save_pretrained(out)
    return out


def build_tiny_smolvla(out_dir: str | Path, spec: TinySpec | None = None) -> Path:
    """Build the tiny SmolVLA under ``out_dir`` (``vlm/`` and ``policy/``); return the checkpoint folder."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    spec = spec or TinySpec()
    out = Path(out_dir).resolve()
    vlm_dir = build_tiny_vlm(out / "vlm", spec)
    policy_dir = out / "policy"
    def image(shape):
        return PolicyFeature(type=FeatureType.VISUAL, shape=tuple(shape))

    config = SmolVLAConfig(
        device="cpu",
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        input_features={WORKSPACE_IMAGE: image(spec.workspace_shape), WRIST_IMAGE: image(spec.wrist_shape),
                        STATE: PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))},
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(STATE_DIM,))},
        chunk_size=spec.chunk_size,
        n_action_steps=spec.chunk_size,
        num_steps=spec.num_steps,
        num_vlm_layers=spec.text_layers,
        tokenizer_max_length=spec.tokenizer_max_length,
        resize_imgs_with_padding=(spec.vision_image_size, spec.vision_image_size),
        push_to_hub=False,
    )
    torch.manual_seed(spec.seed)
    policy = SmolVLAPolicy(config)
    mean = torch.tensor(spec.state_mean, dtype=torch.float32)
    std = torch.tensor(spec.state_std, dtype=torch.float32)
    stats = {key: {"mean": mean, "std": std, "min": mean - 3 * std, "max": mean + 3 * std}
             for key in (STATE, ACTION)}
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=stats)
    policy.save_pretrained(policy_dir)
    preprocessor.save_pretrained(policy_dir)
    postprocessor.save_pretrained(policy_dir)
    (out / "README.txt").write_text(
        "Tiny SmolVLA (random weights) built offline by skipvla_ros.vla.tiny_policy: a test asset and a\n"
        f"stand-in checkpoint, not a trained model. Checkpoint: {policy_dir}\n"
        f"It refers to the VLM folder by absolute path ({vlm_dir}): keep both together.\n"
        f"Parameters: {sum(p.numel() for p in policy.parameters())}\n")
    (policy_dir / "tiny_spec.json").write_text(json.dumps(spec.__dict__, indent=1, default=list))
    return policy_dir
