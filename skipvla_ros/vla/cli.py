"""``skipvla make-tiny-policy DIR``: build the tiny SmolVLA offline (a test asset, random weights).

Writes ``DIR/vlm`` (tiny SmolVLM config, processor, BPE tokenizer) and ``DIR/policy`` (the lerobot
checkpoint with its processors, which refers to ``DIR/vlm`` by absolute path) and prints the checkpoint
folder, its parameter count, and the shapes of a chunk and of the VL tokens.
"""

from __future__ import annotations

import argparse
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from skipvla_ros.vla.tiny_policy import TinySpec

    spec = TinySpec()
    parser.add_argument("dir", help="output folder (vlm/ and policy/ are written into it)")
    parser.add_argument("--workspace-size", default=f"{spec.workspace_shape[2]}x{spec.workspace_shape[1]}",
                        help="workspace camera WIDTHxHEIGHT the policy takes (default: the sim camera's)")
    parser.add_argument("--wrist-size", default=f"{spec.wrist_shape[2]}x{spec.wrist_shape[1]}",
                        help="wrist camera WIDTHxHEIGHT the policy takes")
    parser.add_argument("--chunk-size", type=int, default=spec.chunk_size, help="K, actions per chunk")
    parser.add_argument("--seed", type=int, default=spec.seed, help="seed of the random weights")


def _shape(text: str) -> tuple[int, int, int]:
    width, _, height = text.lower().partition("x")
    return 3, int(height), int(width)


def run_cli(args) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import numpy as np

    from skipvla_ros.vla.backends import Observation, make_backend
    from skipvla_ros.vla.tiny_policy import TinySpec, build_tiny_smolvla

    spec = TinySpec(workspace_shape=_shape(args.workspace_size), wrist_shape=_shape(args.wrist_size),
                    chunk_size=args.chunk_size, seed=args.seed)
    policy_dir = build_tiny_smolvla(args.dir, spec)
    backend = make_backend("lerobot", policy_path=str(policy_dir))
    obs = Observation({"workspace": np.zeros(spec.workspace_shape[1:] + (3,), np.uint8),
                       "wrist": np.zeros(spec.wrist_shape[1:] + (3,), np.uint8)}, np.zeros(7))
    result = backend.chunk(obs, "put the red block in the box")
    print(f"tiny SmolVLA (random weights, a test asset): {policy_dir}")
    print(f"parameters {backend.n_parameters}, chunk {list(result.actions.shape)}, VL tokens"
          f" {list(result.tokens.shape)} for 'put the red block in the box'")
    print(f"run the node on it: vla --ros-args -p policy_path:={policy_dir}")
    return 0
