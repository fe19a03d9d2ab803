"""The target scorer f_tgt of SkipVLA (Eq. 11): which detected box the next transit goes to (no rclpy).

For each box b_i = (c_i, e_i) a learned positional embedding phi_pos(b_i) (a 3-layer MLP on the centroid,
its Fourier features and the extents) is the query of a multi-head cross-attention over linear projections
of the VLA's frozen vision-language tokens F_vl (keys and values); the proprioceptive state (the gripper
opening above all: reaching for an object or for the receptacle) is embedded and added to the query; a
small MLP maps the attended feature to one score r_i per box; argmax picks the target. Any number of
boxes (padded and masked). Two additions from ``shared/notes/scorer-probe.md``, where cross-entropy alone
stalled at chance on which block to pick:

- a learned embedding per token index on the keys (the token layout of a policy is fixed: image tokens
  per camera, then language, then state), so the attention can tell where a token sits;
- an auxiliary head on the attended feature that predicts what lies under the box (the mean colour of
  the box's image crop, which any dataset with camera intrinsics and extrinsics has), trained beside the
  cross-entropy of Eq. 12 by ``skipvla train-scorer``.

Only this module trains; the VLA stays frozen. Weights and config are saved together in one folder.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

WEIGHTS = "scorer.pt"
CONFIG = "scorer.json"


@dataclass
class ScorerConfig:
    token_dim: int                 # d of the VL tokens F_vl [T, d]
    num_tokens: int                # T: the policy's token count (the most, where instructions differ in length)
    state_dim: int = 7             # proprioceptive state: 6 arm joints + gripper opening
    model_dim: int = 64            # d_k
    heads: int = 4
    fourier_bands: int = 6         # Fourier features of the centroid, frequencies 2^k / position_scale
    position_scale: float = 1.0    # [m] the workspace size the bands are relative to
    aux_dim: int = 3               # auxiliary target per box (mean RGB of its image crop)
    dropout: float = 0.0
    min_tokens: int | None = None  # fewest tokens accepted (None: exactly num_tokens); shorter latents are
                                   # padded at the end and masked (the language part varies with the instruction)
    state_mean: list | None = None  # normalisation of the state (None: 0 / 1), e.g. from the training data
    state_std: list | None = None


class TargetScorer(nn.Module):
    def __init__(self, config: ScorerConfig):
        super().__init__()
        self.config = c = config
        box_in = 6 + 3 * 2 * c.fourier_bands
        self.phi_pos = nn.Sequential(nn.Linear(box_in, c.model_dim), nn.GELU(), nn.Linear(c.model_dim, c.model_dim),
                                     nn.GELU(), nn.Linear(c.model_dim, c.model_dim))
        self.state_embed = nn.Sequential(nn.Linear(c.state_dim, c.model_dim), nn.GELU(),
                                         nn.Linear(c.model_dim, c.model_dim))
        self.key_proj = nn.Linear(c.token_dim, c.model_dim)
        self.value_proj = nn.Linear(c.token_dim, c.model_dim)
        self.token_pos = nn.Parameter(torch.zeros(c.num_tokens, c.model_dim))
        self.token_norm = nn.LayerNorm(c.token_dim)
        self.attention = nn.MultiheadAttention(c.model_dim, c.heads, dropout=c.dropout, batch_first=True)
        self.head = nn.Sequential(nn.Linear(2 * c.model_dim, c.model_dim), nn.GELU(), nn.Linear(c.model_dim, 1))
        self.aux_head = nn.Linear(c.model_dim, c.aux_dim)
        nn.init.normal_(self.token_pos, std=0.02)
        mean = torch.tensor(c.state_mean if c.state_mean is not None else [0.0] * c.state_dim, dtype=torch.float32)
        std = torch.tensor(c.state_std if c.state_std is not None else [1.0] * c.state_dim, dtype=torch.float32)
        self.register_buffer("state_mean", mean, persistent=False)
        self.register_buffer("state_std", std.clamp_min(1e-6), persistent=False)

    def _box_features(self, boxes: torch.Tensor) -> torch.Tensor:
        c = self.config
        centre = boxes[..., :3] / c.position_scale
        freqs = (2.0 ** torch.arange(c.fourier_bands, device=boxes.device, dtype=boxes.dtype)) * math.pi
        angles = centre[..., None] * freqs                       # [B, M, 3, F]
        fourier = torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)
        return torch.cat([boxes, fourier], dim=-1)

    def forward(self, boxes: torch.Tensor, box_mask: torch.Tensor, tokens: torch.Tensor, state: torch.Tensor,
                token_mask: torch.Tensor | None = None):
        """boxes [B, M, 6] (centroid, extents), box_mask [B, M] (True = a real box), tokens [B, T, d],
        state [B, state_dim], token_mask [B, T] (True = a real token; None: all) -> (scores [B, M] with
        -inf at padding, aux [B, M, aux_dim])."""
        tokens = self.token_norm(tokens)
        keys = self.key_proj(tokens) + self.token_pos[None, : tokens.shape[1]]
        values = self.value_proj(tokens)
        state = (state - self.state_mean) / self.state_std
        query = self.phi_pos(self._box_features(boxes)) + self.state_embed(state)[:, None, :]
        padding = None if token_mask is None else ~token_mask
        attended, _ = self.attention(query, keys, values, key_padding_mask=padding, need_weights=False)
        scores = self.head(torch.cat([attended, query], dim=-1)).squeeze(-1)
        scores = scores.masked_fill(~box_mask, float("-inf"))
        return scores, self.aux_head(attended)

    # ---- inference on numpy, with the checks a node needs ----
    def check_inputs(self, boxes, tokens, state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        boxes = np.asarray(boxes, dtype=np.float32)
        tokens = np.asarray(tokens, dtype=np.float32)
        state = np.asarray(state, dtype=np.float32).reshape(-1)
        if boxes.ndim != 2 or boxes.shape[1] != 6:
            raise ValueError(f"boxes must be [M, 6] (centroid, extents), got {list(boxes.shape)}")
        if boxes.shape[0] == 0:
            raise ValueError("no boxes to choose from")
        if tokens.ndim != 2 or tokens.shape[1] != c.token_dim:
            raise ValueError(f"latent must be [T, {c.token_dim}], got {list(tokens.shape)}")
        fewest = c.num_tokens if c.min_tokens is None else c.min_tokens
        if not fewest <= tokens.shape[0] <= c.num_tokens:
            trained = c.num_tokens if fewest == c.num_tokens else f"{fewest}..{c.num_tokens}"
            raise ValueError(f"latent has {tokens.shape[0]} tokens; the scorer was trained on {trained}"
                             " (a different policy or camera set?)")
        if state.size != c.state_dim:
            raise ValueError(f"state must have {c.state_dim} values, got {state.size}")
        for name, arr in (("boxes", boxes), ("latent", tokens), ("state", state)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"NaN or Inf in the {name}")
        return boxes, tokens, state

    @torch.no_grad()
    def select(self, boxes, tokens, state) -> tuple[int, np.ndarray]:
        """(index of the target box, scores [M]); ValueError with the reason for bad input."""
        boxes, tokens, state = self.check_inputs(boxes, tokens, state)
        self.eval()
        scores, _ = self(torch.from_numpy(boxes)[None], torch.ones(1, len(boxes), dtype=torch.bool),
                         torch.from_numpy(tokens)[None], torch.from_numpy(state)[None])
        scores = scores[0].numpy()
        return int(np.argmax(scores)), scores

    # ---- persistence: weights and config together ----
    def save(self, folder: str | Path, extra: dict | None = None) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), folder / WEIGHTS)
        (folder / CONFIG).write_text(json.dumps({"config": asdict(self.config), **(extra or {})}, indent=2))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "TargetScorer":
        folder = Path(folder)
        if not (folder / WEIGHTS).is_file() or not (folder / CONFIG).is_file():
            raise FileNotFoundError(f"{folder}: no trained scorer ({WEIGHTS} and {CONFIG}); run skipvla train-scorer")
        meta = json.loads((folder / CONFIG).read_text())
        model = cls(ScorerConfig(**meta["config"]))
        model.load_state_dict(torch.load(folder / WEIGHTS, map_location="cpu", weights_only=True))
        model.eval()
        model.meta = meta
        return model
