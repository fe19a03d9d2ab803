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

Additions of ours, each measured on held-out sim episodes (README, Benchmarks), where all the error was in
the reach segments (which block the instruction names), worst at a segment's start, where the planner
queries the scorer:

- a context read of the tokens (a learned query plus the state embedding, attending over the same keys
  and values) that predicts, with its own head, the colour of the *target* box (known from the labels).
  The score head reads the attended feature, the box query, the context and the squared distance between
  the box's colour and the wanted colour;
- the state is the gripper opening alone (``state_used``): with the arm joints the scorer learnt that the
  target is where the arm heads, right mid-segment and useless at its start;
- an attention prior (``grid``): where the policy's token layout is known (SmolVLA: a square grid of image
  tokens per camera, in raster order, over the image resized and padded at the left and top), each box's
  attention over the workspace camera's tokens is biased by a Gaussian of the distance from its centroid's
  projection (the camera's intrinsics and extrinsics are in the dataset), of a learned width per head.
  The box is then found in the tokens without learning the camera projection from a few thousand frames.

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
    state_used: list = (6,)        # the state's entries the scorer reads (default: the gripper opening). The
                                   # arm joints at a transit's start say nothing of its target, and during one
                                   # they give it away (the arm heads there): a shortcut the online query, at
                                   # the start, cannot take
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
    grid: dict | None = None       # where the workspace camera's image tokens sit (None: no prior), see below

    @property
    def fewest_tokens(self) -> int:
        """The shortest latent accepted (``min_tokens``, or exactly ``num_tokens``)."""
        return self.num_tokens if self.min_tokens is None else self.min_tokens


def grid_spec(offset: int, rows: int, cols: int, policy_input: tuple[int, int], padded: tuple[int, int],
              camera: dict, T_base_camera: np.ndarray) -> dict:
    """``ScorerConfig.grid``: the workspace camera's image tokens are ``rows`` x ``cols`` cells in raster
    order from token ``offset``, over the camera image (``camera``: width, height, fx, fy, cx, cy) resized
    to the policy's input (``policy_input`` [w, h]) and then to ``padded`` [w, h] keeping its aspect,
    padded at the left and top (lerobot's ``resize_with_pad``); ``T_base_camera``: the camera's optical
    frame in the base frame (4x4)."""
    T = np.asarray(T_base_camera, dtype=float).reshape(4, 4)
    return {"offset": int(offset), "rows": int(rows), "cols": int(cols), "policy_input": list(map(int, policy_input)),
            "padded": list(map(int, padded)), "camera": {k: float(camera[k]) for k in ("width", "height", "fx", "fy",
                                                                                     "cx", "cy")},
            "T_camera_base": np.linalg.inv(T).tolist()}


def grid_coordinates(grid: dict, points: torch.Tensor) -> torch.Tensor:
    """Base-frame points [..., 3] -> their place on the token grid [..., 2] (column, row; cell units, cell
    centres at integer + 0.5)."""
    T = torch.tensor(grid["T_camera_base"], dtype=points.dtype, device=points.device)
    cam = points @ T[:3, :3].T + T[:3, 3]
    c = grid["camera"]
    z = cam[..., 2].clamp_min(1e-3)
    u = (c["fx"] * cam[..., 0] / z + c["cx"] + 0.5) * grid["policy_input"][0] / c["width"]
    v = (c["fy"] * cam[..., 1] / z + c["cy"] + 0.5) * grid["policy_input"][1] / c["height"]
    (w, h), (pw, ph) = grid["policy_input"], grid["padded"]
    ratio = max(w / pw, h / ph)
    x = (pw - int(w / ratio) + u / ratio) / pw * grid["cols"]
    y = (ph - int(h / ratio) + v / ratio) / ph * grid["rows"]
    return torch.stack([x, y], dim=-1)


class TargetScorer(nn.Module):
    def __init__(self, config: ScorerConfig):
        super().__init__()
        self.config = c = config
        box_in = 6 + 3 * 2 * c.fourier_bands
        self.phi_pos = nn.Sequential(nn.Linear(box_in, c.model_dim), nn.GELU(), nn.Linear(c.model_dim, c.model_dim),
                                     nn.GELU(), nn.Linear(c.model_dim, c.model_dim))
        self.state_embed = nn.Sequential(nn.Linear(len(c.state_used), c.model_dim), nn.GELU(),
                                         nn.Linear(c.model_dim, c.model_dim))
        self.key_proj = nn.Linear(c.token_dim, c.model_dim)
        self.value_proj = nn.Linear(c.token_dim, c.model_dim)
        self.token_pos = nn.Parameter(torch.zeros(c.num_tokens, c.model_dim))
        self.token_norm = nn.LayerNorm(c.token_dim)
        self.attention = nn.MultiheadAttention(c.model_dim, c.heads, dropout=c.dropout, batch_first=True)
        self.context_query = nn.Parameter(torch.zeros(1, 1, c.model_dim))
        self.context_attention = nn.MultiheadAttention(c.model_dim, c.heads, dropout=c.dropout, batch_first=True)
        self.head = nn.Sequential(nn.Linear(3 * c.model_dim + 1, c.model_dim), nn.GELU(), nn.Linear(c.model_dim, 1))
        self.aux_head = nn.Linear(c.model_dim, c.aux_dim)
        self.wanted_head = nn.Linear(c.model_dim, c.aux_dim)
        if c.grid is not None:
            g = c.grid
            if g["offset"] + g["rows"] * g["cols"] > c.num_tokens:
                raise ValueError(f"grid tokens {g['offset']}..{g['offset'] + g['rows'] * g['cols']} beyond the"
                                 f" {c.num_tokens} tokens")
            rows, cols = torch.meshgrid(torch.arange(g["rows"]), torch.arange(g["cols"]), indexing="ij")
            self.register_buffer("cells", torch.stack([cols, rows], -1).reshape(-1, 2).float() + 0.5, persistent=False)
            self.grid_log_sigma = nn.Parameter(torch.zeros(c.heads))         # [cells]: 1 cell at the start
            self.grid_outside = nn.Parameter(torch.full((c.heads,), -2.0))   # bias of the tokens off the grid
        nn.init.normal_(self.token_pos, std=0.02)
        nn.init.normal_(self.context_query, std=0.02)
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
        -inf at padding, aux [B, M, aux_dim]: each box's colour, wanted [B, aux_dim]: the target's colour)."""
        tokens = self.token_norm(tokens)
        keys = self.key_proj(tokens) + self.token_pos[None, : tokens.shape[1]]
        values = self.value_proj(tokens)
        state = ((state - self.state_mean) / self.state_std)[:, list(self.config.state_used)]
        state = self.state_embed(state)[:, None, :]
        query = self.phi_pos(self._box_features(boxes)) + state
        padding = None if token_mask is None else ~token_mask
        bias = self._grid_bias(boxes, tokens.shape[1], padding)
        attended, _ = self.attention(query, keys, values, key_padding_mask=None if bias is not None else padding,
                                     attn_mask=bias, need_weights=False)
        context, _ = self.context_attention(self.context_query + state, keys, values, key_padding_mask=padding,
                                            need_weights=False)
        aux, wanted = self.aux_head(attended), self.wanted_head(context)
        match = (aux - wanted).square().sum(-1, keepdim=True)
        scores = self.head(torch.cat([attended, query, context.expand_as(query), match], dim=-1)).squeeze(-1)
        scores = scores.masked_fill(~box_mask, float("-inf"))
        return scores, aux, wanted[:, 0]

    def _grid_bias(self, boxes: torch.Tensor, n_tokens: int, padding: torch.Tensor | None) -> torch.Tensor | None:
        """The attention prior of each box on the workspace camera's tokens [B * heads, M, T]: a Gaussian
        of the distance (in cells) from the box centroid's projection, a learned width per head; the
        tokens off the grid a learned constant; padding -inf."""
        g = self.config.grid
        if g is None:
            return None
        b, m, heads = boxes.shape[0], boxes.shape[1], self.config.heads
        where = grid_coordinates(g, boxes[..., :3])                                     # [B, M, 2]
        d2 = (where[:, :, None, :] - self.cells[None, None]).square().sum(-1)         # [B, M, cells]
        sigma2 = (2 * self.grid_log_sigma).exp()[None, :, None, None]                   # [1, H, 1, 1]
        bias = self.grid_outside[None, :, None, None].expand(b, heads, m, n_tokens).clone()
        a = g["offset"]
        bias[..., a:a + len(self.cells)] = -d2[:, None] / (2 * sigma2)
        if padding is not None:
            bias = bias.masked_fill(padding[:, None, None, :], float("-inf"))
        return bias.reshape(b * heads, m, n_tokens)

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
        fewest = c.fewest_tokens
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
        scores, _, _ = self(torch.from_numpy(boxes)[None], torch.ones(1, len(boxes), dtype=torch.bool),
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
