"""``skipvla train-scorer --dataset DIR --policy CKPT --out SCORER``: train the target scorer f_tgt
(:mod:`skipvla_ros.core.scorer`, Eq. 11) on a labelled dataset (``skipvla label``), the VLA frozen.

- VL tokens: the lerobot policy's prefix pass (``LeRobotBackend.features``, exactly what the ``vla``
  node publishes as the latent) on each labelled frame's cameras, state and task. Cached on disk in
  ``DIR/meta/skipvla_tokens/<key>.npz`` (float16), the key made of the dataset's and the policy's
  fingerprints, per frame: a second run, or a run over more labelled frames, computes only what is
  missing.
- Loss: the cross-entropy over the frame's boxes (Eq. 12) plus ``aux_weight`` x the mean squared errors
  of the auxiliary heads: each box's colour (the labels' ``box_rgb``; the probe in
  shared/notes/scorer-probe.md found cross-entropy alone stalls) and the target box's colour read from
  the context (the ``box_rgb`` of the label).
- Held-out episodes (``val_fraction`` of each task's, drawn with ``seed``) for validation; the weights
  of the epoch with the best validation accuracy are kept. Fixed seed, Adam with a cosine schedule.
- Output folder: ``scorer.pt`` + ``scorer.json`` (``TargetScorer.save``; ``extra``: the feature source,
  the policy, the dataset, the split, the history), ``loss.png`` (the curves).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

TOKENS_DIR = "meta/skipvla_tokens"


@dataclass
class TrainConfig:
    epochs: int = 40
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 0.05     # with few layouts (tens of episodes) the scorer otherwise learns them by heart
    aux_weight: float = 5.0
    val_fraction: float = 0.2
    seed: int = 0
    model_dim: int = 64
    heads: int = 4
    fourier_bands: int = 3         # of the box centroid; more bands let it memorise the training layouts
    dropout: float = 0.1           # in the cross-attention
    torch_threads: int = 0       # > 0: torch.set_num_threads
    # How the policy is fed, as the vla node feeds it (its parameters of the same names): the tokens must be those
    # the planner gets online. feature_map: the policy's input feature = workspace | wrist | state.
    feature_map: tuple = ()
    resize_images: bool = False
    vlm_path: str = ""

    def policy_inputs(self) -> tuple:
        """(feature_map items, resize_images, vlm_path): hashable, for the backend and the token cache."""
        from skipvla_ros.vla.backends import parse_feature_map

        return tuple(sorted(parse_feature_map(self.feature_map).items())), bool(self.resize_images), self.vlm_path


def policy_fingerprint(policy_path: str | Path) -> str:
    """Changes with the checkpoint: its config and processor files' content, the weights' size and mtime."""
    root = Path(policy_path).expanduser().resolve()
    h = hashlib.sha256(str(root).encode())
    for path in sorted(root.iterdir()) if root.is_dir() else []:
        if path.is_file():
            h.update(path.name.encode())
            if path.suffix == ".json":
                h.update(path.read_bytes())
            else:
                st = path.stat()
                h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def feature_source(policy_path: str | Path, backend) -> str:
    """What the tokens are, in words (saved with the scorer and printed by the benchmark)."""
    path = Path(policy_path).expanduser().resolve()
    text = f"lerobot {backend.policy_type} VL tokens (prefix pass) of {path}"
    if (path / "tiny_spec.json").is_file():
        text += " [tiny SmolVLA, random weights: a test asset, not a trained VLA]"
    return text


class TokenCache:
    """VL tokens per dataset frame (global index), in one ``.npz`` per (dataset, policy) key."""

    def __init__(self, path: Path):
        self.path = path
        self.tokens: dict[int, np.ndarray] = {}
        if path.is_file():
            with np.load(path) as f:
                for i, n, t in zip(f["index"], f["length"], f["tokens"]):
                    self.tokens[int(i)] = t[:n]

    def missing(self, indices) -> list[int]:
        return [int(i) for i in indices if int(i) not in self.tokens]

    def save(self) -> None:
        index = np.array(sorted(self.tokens), dtype=np.int64)
        length = np.array([len(self.tokens[i]) for i in index], dtype=np.int64)
        d = next(iter(self.tokens.values())).shape[1] if self.tokens else 0
        out = np.zeros((len(index), int(length.max(initial=0)), d), dtype=np.float16)
        for k, i in enumerate(index):
            out[k, : length[k]] = self.tokens[int(i)]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp.npz")
        np.savez(tmp, index=index, length=length, tokens=out)
        os.replace(tmp, self.path)


DEFAULT_INPUTS = ((), False, "")   # TrainConfig().policy_inputs(): the policy's own feature names, no resize


@functools.lru_cache(maxsize=1)
def _backend(policy_path: str, torch_threads: int, inputs: tuple = DEFAULT_INPUTS):
    from skipvla_ros.vla.backends import LeRobotBackend

    feature_map, resize_images, vlm_path = inputs
    return LeRobotBackend(policy_path, feature_map=dict(feature_map) or None, torch_threads=torch_threads,
                          resize_images=resize_images, vlm_path=vlm_path)


def token_grid(ds, policy_path: str, torch_threads: int = 0, inputs: tuple = DEFAULT_INPUTS) -> dict | None:
    """``ScorerConfig.grid`` of the dataset's workspace camera under the policy (None: layout not known)."""
    import dataclasses

    from skipvla_ros.core.scorer import grid_spec
    from skipvla_ros.vla.backends import WORKSPACE

    layout = _backend(policy_path, torch_threads, inputs).token_grid(WORKSPACE)
    if layout is None:
        return None
    return grid_spec(camera=dataclasses.asdict(ds.workspace_camera), T_base_camera=ds.T_base_camera, **layout)


def vl_tokens(ds, indices, policy_path: str, progress: bool = True, torch_threads: int = 0,
              inputs: tuple = DEFAULT_INPUTS):
    """{frame index: tokens [T, d] float32} of the frames, from the cache or the frozen policy fed as
    ``inputs`` (TrainConfig.policy_inputs); the feature source text, how many were computed, the cache file and
    the backend's token layout id."""
    from tqdm import tqdm

    from skipvla_ros.vla.backends import Observation

    fed = "" if inputs == DEFAULT_INPUTS else f":{inputs}"     # the default keeps the caches made before
    key = hashlib.sha256(f"{ds.fingerprint()}:{policy_fingerprint(policy_path)}{fed}".encode()).hexdigest()[:16]
    cache = TokenCache(ds.root / TOKENS_DIR / f"{key}.npz")
    todo = cache.missing(indices)
    backend = _backend(policy_path, torch_threads, inputs)
    source = feature_source(policy_path, backend)
    if todo:
        last_save = time.perf_counter()
        for i in tqdm(todo, desc="VL tokens", unit="frame", disable=not progress):
            obs = Observation(ds.images(i), ds.state[i].astype(np.float32))
            cache.tokens[i] = backend.features(obs, str(ds.tasks[i])).tokens.astype(np.float16)
            if time.perf_counter() - last_save > 120:    # keep what was computed if interrupted
                cache.save()
                last_save = time.perf_counter()
        cache.save()
    tokens = {int(i): cache.tokens[int(i)].astype(np.float32) for i in indices}
    return tokens, source, len(todo), cache.path, backend.token_layout()


def split_episodes(episodes: np.ndarray, tasks: np.ndarray, fraction: float, seed: int) -> set[int]:
    """Held-out episodes: ``fraction`` of each task's (at least one where a task has two or more)."""
    rng = np.random.default_rng(seed)
    held = set()
    kinds = {}
    for e, t in zip(episodes, tasks):
        kinds.setdefault(task_kind(t), set()).add(int(e))
    for kind in sorted(kinds):
        eps = sorted(kinds[kind])
        n = int(round(fraction * len(eps)))
        if fraction > 0 and len(eps) >= 2:
            n = max(1, min(n, len(eps) - 1))
        held.update(int(e) for e in rng.permutation(eps)[:n])
    return held


def task_kind(text: str) -> str:
    """The sim task of an instruction (``single``, ``multi``, ``stack``), or the instruction itself."""
    from skipvla_ros.standins.yam_sim import COLOURS, TASKS, task_text

    for task in TASKS:
        for colour in COLOURS:
            if task_text(task, colour) == text:
                return task
    return text


@dataclass
class Samples:
    """Padded tensors of labelled frames."""
    boxes: "torch.Tensor"       # [N, M, 6]
    box_mask: "torch.Tensor"    # [N, M]
    tokens: "torch.Tensor"      # [N, T, d]
    token_mask: "torch.Tensor"  # [N, T]
    state: "torch.Tensor"       # [N, 7]
    target: "torch.Tensor"      # [N]
    rgb: "torch.Tensor"         # [N, M, 3] (NaN: unknown)
    kind: np.ndarray            # [N] task kind
    segment_start: np.ndarray   # [N] bool: the frame its segment starts at (where the planner asks)
    episode: np.ndarray         # [N]

    def __len__(self):
        return len(self.target)

    def take(self, idx) -> "Samples":
        return Samples(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def make_samples(labels: dict, rows: np.ndarray, tokens: dict, state: np.ndarray, tasks: np.ndarray,
                 num_tokens: int | None = None) -> Samples:
    import torch

    index = labels["index"][rows]
    lengths = [len(tokens[int(i)]) for i in index]
    t_max = num_tokens or max(lengths)
    d = next(iter(tokens.values())).shape[1]
    tok = np.zeros((len(rows), t_max, d), np.float32)
    tmask = np.zeros((len(rows), t_max), bool)
    for k, i in enumerate(index):
        n = min(lengths[k], t_max)
        tok[k, :n] = tokens[int(i)][:n]
        tmask[k, :n] = True
    n_boxes = labels["n_boxes"][rows]
    m = max(1, int(n_boxes.max(initial=1)))
    bmask = np.arange(m)[None, :] < n_boxes[:, None]
    # The frame where its segment starts (the planner asks there); not the first labelled one, which is later
    # where the target was hidden at the start.
    first = labels["frame"][rows] == labels["seg_start"][labels["segment"][rows]]
    return Samples(torch.from_numpy(labels["boxes"][rows, :m].astype(np.float32)), torch.from_numpy(bmask),
                   torch.from_numpy(tok), torch.from_numpy(tmask), torch.from_numpy(state[index].astype(np.float32)),
                   torch.from_numpy(labels["target"][rows].astype(np.int64)),
                   torch.from_numpy(labels["box_rgb"][rows, :m].astype(np.float32)),
                   np.array([task_kind(tasks[int(i)]) for i in index], dtype=object), first, labels["episode"][rows])


def losses(model, s: Samples, aux_weight: float):
    """(total loss, cross-entropy, aux loss, number correct) of a batch."""
    import torch
    import torch.nn.functional as F

    scores, aux, wanted = model(s.boxes, s.box_mask, s.tokens, s.state, s.token_mask)
    ce = F.cross_entropy(scores, s.target)
    known = s.box_mask & torch.isfinite(s.rgb).all(-1)
    target_rgb = s.rgb[torch.arange(len(s.target)), s.target]
    known_target = torch.isfinite(target_rgb).all(-1)
    aux_loss = scores.new_zeros(())
    if known.any():
        aux_loss = aux_loss + F.mse_loss(aux[known], s.rgb[known])
    if known_target.any():
        aux_loss = aux_loss + F.mse_loss(wanted[known_target], target_rgb[known_target])
    correct = int((scores.argmax(-1) == s.target).sum())
    return ce + aux_weight * aux_loss, ce.item(), aux_loss.item(), correct


def evaluate(model, s: Samples, batch_size: int = 512) -> dict:
    """Top-1 accuracy over all frames, per task kind, and at segment starts (the frames the scorer is
    queried at online)."""
    import torch

    model.eval()
    hits = np.zeros(len(s), bool)
    with torch.no_grad():
        for a in range(0, len(s), batch_size):
            b = s.take(slice(a, a + batch_size))
            scores, _, _ = model(b.boxes, b.box_mask, b.tokens, b.state, b.token_mask)
            hits[a:a + batch_size] = (scores.argmax(-1) == b.target).numpy()
    out = {"accuracy": float(hits.mean()) if len(s) else float("nan"), "frames": int(len(s)),
           "per_task": {k: float(hits[s.kind == k].mean()) for k in sorted(set(s.kind))},
           "at_segment_start": float(hits[s.segment_start].mean()) if s.segment_start.any() else float("nan"),
           "segment_starts": int(s.segment_start.sum())}
    return out


def _plot(history: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.plot(epochs, [h["train_ce"] for h in history], label="train cross-entropy (Eq. 12)")
    a.plot(epochs, [h["train_aux"] for h in history], label="train aux (box colour MSE)")
    if history and history[0].get("val_ce") is not None:
        a.plot(epochs, [h["val_ce"] for h in history], label="val cross-entropy")
    a.set_xlabel("epoch")
    a.set_yscale("log")
    a.legend(fontsize=7)
    b.plot(epochs, [h["train_acc"] for h in history], label="train top-1")
    if history and history[0].get("val_acc") is not None:
        b.plot(epochs, [h["val_acc"] for h in history], label="val top-1 (held-out episodes)")
    b.set_xlabel("epoch")
    b.set_ylim(0, 1.02)
    b.legend(fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def train_scorer(dataset: str | Path, policy: str, out: str | Path, config: TrainConfig = TrainConfig(),
                 progress: bool = True) -> dict:
    """Train and save the scorer; returns the summary (also in ``scorer.json``'s ``train``)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch
    from tqdm import tqdm

    from skipvla_ros.core.scorer import ScorerConfig, TargetScorer
    from skipvla_ros.training.dataset import DemoDataset
    from skipvla_ros.training.label import labelled_rows, load_labels

    if config.epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {config.epochs}")
    if config.torch_threads > 0:
        torch.set_num_threads(config.torch_threads)
    ds = DemoDataset(dataset)
    labels = load_labels(ds.root)
    rows = labelled_rows(ds, labels)
    t0 = time.perf_counter()
    tokens, source, computed, cache_path, layout = vl_tokens(ds, labels["index"][rows], policy, progress,
                                                             config.torch_threads, config.policy_inputs())
    tokens_s = time.perf_counter() - t0
    for i, t in tokens.items():
        if not np.all(np.isfinite(t)):
            raise ValueError(f"frame {i}: NaN or Inf in the policy's VL tokens")

    held = split_episodes(labels["episode"][rows], ds.tasks[labels["index"][rows]], config.val_fraction, config.seed)
    is_val = np.isin(labels["episode"][rows], sorted(held))
    train_rows, val_rows = rows[~is_val], rows[is_val]
    if len(train_rows) == 0:
        raise ValueError(f"{ds.root}: every labelled frame is held out (val_fraction {config.val_fraction},"
                         f" {len(held)} episodes held out): lower it or record more episodes")
    lengths = [len(t) for t in tokens.values()]
    train = make_samples(labels, train_rows, tokens, ds.state, ds.tasks, max(lengths))
    val = make_samples(labels, val_rows, tokens, ds.state, ds.tasks, max(lengths)) if len(val_rows) else None

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    state = train.state.numpy()
    scorer_config = ScorerConfig(token_dim=train.tokens.shape[2], num_tokens=max(lengths), min_tokens=min(lengths),
                                 model_dim=config.model_dim, heads=config.heads, fourier_bands=config.fourier_bands,
                                 dropout=config.dropout, grid=token_grid(ds, policy, config.torch_threads, config.policy_inputs()),
                                 state_mean=state.mean(0).tolist(), state_std=(state.std(0) + 1e-3).tolist())
    model = TargetScorer(scorer_config)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps = config.epochs * max(1, int(np.ceil(len(train) / config.batch_size)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=steps, pct_start=0.1)
    history, best, best_state = [], (-1.0, 0.0), None
    bar = tqdm(range(config.epochs), desc="train-scorer", unit="epoch", disable=not progress)
    for epoch in bar:
        model.train()
        order = rng.permutation(len(train))
        ce_sum = aux_sum = correct = 0.0
        for a in range(0, len(order), config.batch_size):
            batch = train.take(order[a:a + config.batch_size])
            loss, ce, aux, hit = losses(model, batch, config.aux_weight)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            ce_sum += ce * len(batch)
            aux_sum += aux * len(batch)
            correct += hit
        h = {"epoch": epoch + 1, "train_ce": ce_sum / len(train), "train_aux": aux_sum / len(train),
             "train_acc": correct / len(train), "val_ce": None, "val_acc": None}
        if val is not None:
            model.eval()
            with torch.no_grad():
                _, h["val_ce"], _, _ = losses(model, val, config.aux_weight)
            h["val_acc"] = evaluate(model, val)["accuracy"]
        history.append(h)
        score = (h["val_acc"], -h["val_ce"]) if val is not None else (h["train_acc"], -h["train_ce"])
        if score > best:
            best, best_state = score, {k: v.clone() for k, v in model.state_dict().items()}
            best_epoch = epoch + 1
        bar.set_postfix(ce=f"{h['train_ce']:.3f}", acc=f"{h['train_acc']:.3f}",
                        val=f"{h['val_acc']:.3f}" if val is not None else "-")
    model.load_state_dict(best_state)
    out = Path(out).expanduser().resolve()
    summary = {
        "dataset": str(ds.root), "dataset_fingerprint": ds.fingerprint(), "policy": str(Path(policy).expanduser()),
        "token_cache": str(cache_path), "tokens_computed": computed, "tokens_s": round(tokens_s, 1),
        "frames": {"train": len(train), "val": 0 if val is None else len(val)},
        "val_episodes": sorted(held), "best_epoch": best_epoch, "config": asdict(config),
        "train_eval": evaluate(model, train), "val_eval": evaluate(model, val) if val is not None else None,
    }
    model.save(out, extra={"features": source, "token_layout": layout, "train": summary, "history": history})
    _plot(history, out / "loss.png", f"target scorer on {ds.root.name}: {source}")
    summary["out"] = str(out)
    summary["features"] = source
    return summary


def evaluate_dataset(scorer_dir: str | Path, dataset: str | Path, policy: str, progress: bool = True,
                     torch_threads: int = 0) -> dict:
    """Top-1 accuracy (:func:`evaluate`) of a trained scorer on every labelled frame of a dataset (e.g.
    episodes recorded apart for testing), with tokens from the same frozen policy (cached as in training)."""
    from skipvla_ros.core.scorer import TargetScorer
    from skipvla_ros.training.dataset import DemoDataset
    from skipvla_ros.training.label import labelled_rows, load_labels

    model = TargetScorer.load(scorer_dir)
    ds = DemoDataset(dataset)
    labels = load_labels(ds.root)
    rows = labelled_rows(ds, labels)
    trained = TrainConfig(**{k: v for k, v in model.meta.get("train", {}).get("config", {}).items()
                             if k in TrainConfig.__dataclass_fields__})   # fed as in training
    tokens, source, _, _, layout = vl_tokens(ds, labels["index"][rows], policy, progress, torch_threads,
                                             trained.policy_inputs())
    if model.meta.get("token_layout", layout) != layout:
        raise ValueError(f"{policy} fed as in training gives tokens of layout {layout}, the scorer was trained on"
                         f" {model.meta['token_layout']} (another policy config or feeding)")
    lengths = {len(t) for t in tokens.values()}
    c = model.config
    fewest = c.fewest_tokens                     # as the scorer's check_inputs online
    if tokens and (next(iter(tokens.values())).shape[1] != c.token_dim or max(lengths) > c.num_tokens
                   or min(lengths) < fewest):
        raise ValueError(f"the policy's latents [{min(lengths)}..{max(lengths)}, {next(iter(tokens.values())).shape[1]}]"
                         f" do not fit the scorer (trained on [{fewest}..{c.num_tokens}, {c.token_dim}])")
    out = evaluate(model, make_samples(labels, rows, tokens, ds.state, ds.tasks, c.num_tokens))
    out["features"] = source
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    parser.add_argument("--dataset", required=True, help="a labelled dataset folder (skipvla record + skipvla label)")
    parser.add_argument("--policy", required=True, help="lerobot policy checkpoint folder (frozen; its VL tokens)")
    parser.add_argument("--out", required=True, help="output folder: scorer.pt, scorer.json, loss.png")
    for name, help_text in (("epochs", "training epochs"), ("batch_size", "frames per batch"),
                            ("lr", "peak learning rate (one-cycle schedule)"), ("weight_decay", "AdamW weight decay"),
                            ("aux_weight", "weight of the auxiliary box-colour loss (0: Eq. 12 alone)"),
                            ("val_fraction", "share of each task's episodes held out for validation"),
                            ("seed", "seed of the split, the initialisation and the batches"),
                            ("model_dim", "d_k of the scorer"), ("heads", "attention heads"),
                            ("fourier_bands", "Fourier bands of the box centroid"),
                            ("dropout", "dropout in the cross-attention"),
                            ("torch_threads", "torch threads (0: torch's default)")):
        default = getattr(d, name)
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default,
                            help=f"{help_text} (default {default})")
    parser.add_argument("--feature-map", nargs="*", default=[], metavar="FEATURE=OBS",
                        help="the policy's input features as the vla node feeds them (its feature_map parameter):"
                             " feature=workspace|wrist|state; default: the policy's own names")
    parser.add_argument("--resize-images", action="store_true",
                        help="resize the images to the policy's input size (the vla node's resize_images)")
    parser.add_argument("--vlm-path", default="", help="SmolVLA: a local VLM folder (the vla node's vlm_path)")


def run_cli(args) -> int:
    config = TrainConfig(**{k: getattr(args, k) for k in TrainConfig.__dataclass_fields__})
    config.feature_map = tuple(config.feature_map)
    s = train_scorer(args.dataset, args.policy, args.out, config)
    print(f"features: {s['features']}")
    print(f"VL tokens: {s['tokens_computed']} computed ({s['tokens_s']} s), cache {s['token_cache']}")
    print(f"frames: {s['frames']['train']} train, {s['frames']['val']} val (held-out episodes {s['val_episodes']});"
          f" best epoch {s['best_epoch']}")
    print(f"train top-1 {s['train_eval']['accuracy']:.3f}" + (
        f"; val top-1 {s['val_eval']['accuracy']:.3f} {json.dumps(s['val_eval']['per_task'])},"
        f" at segment starts {s['val_eval']['at_segment_start']:.3f} (the best epoch was chosen on them: an"
        " unbiased figure needs episodes apart: `skipvla bench scorer`)" if s["val_eval"] else ""))
    print(f"saved {s['out']} (scorer.pt, scorer.json, loss.png)")
    return 0
