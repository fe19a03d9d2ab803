"""``skipvla bench scorer``: top-1 target accuracy of the trained scorer on held-out sim episodes, and its
inference time.

Training data, per task: scripted sim expert (STAND-IN) demonstrations (``skipvla record``, layout seeds
from 0), labelled (``skipvla label``); one scorer per task trained on the VL tokens of ``--policy``
(default: the tiny SmolVLA with random weights, built offline). Test data: fresh episodes of each task
with layout seeds from 100000 (never trained on), labelled the same way. Accuracy: the share of labelled
test frames whose argmax box is the label, per task (all frames of every reach-and-place segment), and
at segment starts (where the planner queries it online: the figure that decides a transit's target).
Everything is built once under ``--work`` and reused. Timing: ``TargetScorer.select`` with ``--boxes`` boxes at the scorer's token count and width,
one torch thread. Goal: >= 95 % on ``single`` and ``multi``; p95 <= 5 ms for 16 boxes. Last line:
``{"bench": "scorer", "accuracy": {"single": ..., "multi": ..., "stack": ...}, "ms_p95": ..., "features": "..."}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

TASKS = ("single", "multi", "stack")
TEST_SEED = 100000


def time_select(scorer_dir: str | Path, boxes: int, calls: int) -> dict:
    import torch

    from skipvla_ros.core.scorer import TargetScorer

    torch.set_num_threads(1)
    model = TargetScorer.load(scorer_dir)
    c = model.config
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(c.num_tokens, c.token_dim)).astype(np.float32)
    b = np.c_[rng.uniform([0.1, -0.3, 0.0], [0.45, 0.3, 0.05], (boxes, 3)), rng.uniform(0.03, 0.2, (boxes, 3))]
    state = rng.normal(size=c.state_dim)
    for _ in range(20):
        model.select(b, tokens, state)
    ms = []
    for _ in range(calls):
        t0 = time.perf_counter()
        model.select(b, tokens, state)
        ms.append((time.perf_counter() - t0) * 1e3)
    return {"ms_p50": float(np.percentile(ms, 50)), "ms_p95": float(np.percentile(ms, 95)), "boxes": boxes,
            "tokens": [c.num_tokens, c.token_dim], "torch_threads": 1}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench scorer", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer episodes (minutes, from a cold cache)")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--train-episodes", type=int, default=None, help="training episodes per task (default 120;"
                        " --quick 24)")
    parser.add_argument("--test-episodes", type=int, default=None, help="test episodes per task (default 20; --quick 5)")
    parser.add_argument("--frame-stride", type=int, default=10, help="record a frame every N control steps (10: 3 fps)")
    parser.add_argument("--policy", default=None, help="lerobot checkpoint (default: the tiny SmolVLA, built in --work)")
    parser.add_argument("--tiny-image-size", type=int, default=512,
                        help="the tiny SmolVLA's vision input side [px] (512: 256 tokens per camera; 256: 64)")
    parser.add_argument("--scorer", default=None, help="a trained scorer to test on every task instead of training"
                        " one per task")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--work", default="~/.cache/skipvla_ros/bench_scorer", help="datasets, policy and scorer")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads of the training (0: torch's"
                        " default; more than one was 10x slower here beside other work on 2 cores)")
    parser.add_argument("--boxes", type=int, default=16, help="boxes per timed call")
    parser.add_argument("--calls", type=int, default=500, help="timed calls")
    args = parser.parse_args(argv)

    from skipvla_ros import assets
    from skipvla_ros.training.train_scorer import evaluate_dataset

    tasks = [t for t in args.tasks.split(",") if t]
    n_train = args.train_episodes or (24 if args.quick else 120)
    n_test = args.test_episodes or (5 if args.quick else 20)
    work = Path(args.work).expanduser().resolve()
    policy = (Path(args.policy).expanduser() if args.policy else
              assets.ensure_policy(work / f"tiny_smolvla_{args.tiny_image_size}",
                                   {"vision_image_size": args.tiny_image_size}))
    accuracy, at_start, frames, features, scorers = {}, {}, {}, "", {}
    for task in tasks:
        if args.scorer:
            scorer = Path(args.scorer).expanduser()
        else:
            train = assets.ensure_dataset(work / f"train-{task}-{n_train}-x{args.frame_stride}", [task], n_train,
                                          seed=0, frame_stride=args.frame_stride)
            scorer = assets.ensure_scorer(work / f"scorer-{train.name}-{assets.policy_key(policy)}", train, policy,
                                          epochs=args.epochs, torch_threads=args.torch_threads)
        scorers[task] = str(scorer)
        test = assets.ensure_dataset(work / f"test-{task}-{n_test}-x{args.frame_stride}", [task], n_test,
                                     seed=TEST_SEED, frame_stride=args.frame_stride)
        result = evaluate_dataset(scorer, test, str(policy))
        accuracy[task] = round(result["accuracy"], 4)
        at_start[task] = round(result["at_segment_start"], 4)
        frames[task] = result["frames"]
        features = result["features"]
        print(f"[bench scorer] {task}: top-1 {result['accuracy']:.3f} over {result['frames']} held-out frames,"
              f" {result['at_segment_start']:.3f} at {result['segment_starts']} segment starts", file=sys.stderr,
              flush=True)
    timing = time_select(scorers[tasks[0]], args.boxes, args.calls)
    print(json.dumps({"bench": "scorer", "accuracy": accuracy, "ms_p95": round(timing["ms_p95"], 3),
                      "features": features, "accuracy_at_segment_start": at_start, "test_frames": frames,
                      "test_episodes": n_test, "train_episodes": None if args.scorer else n_train,
                      "ms_p50": round(timing["ms_p50"], 3), "timed": {k: timing[k] for k in ("boxes", "tokens", "torch_threads")},
                      "scorers": scorers,
                      "note": "scripted sim expert demonstrations and PyBullet scenes are stand-ins"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
