"""Shared VLA test assets: the tiny SmolVLA, built once per test session (offline), and observations.

Its fixtures (``tiny_policy``, ``graph_assets``, ``observation``) reach every test through conftest.py's
``pytest_plugins``; a test imports only the helpers (``TASK``, ``make_observation``).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may download; the tiny policy needs nothing

TASK = "put the red block in the box"


@pytest.fixture(scope="session")
def tiny_policy(tmp_path_factory) -> str:
    """Checkpoint folder of a tiny SmolVLA (random weights, default TinySpec), built by the command
    ``skipvla make-tiny-policy DIR`` (which also runs one chunk on it)."""
    from skipvla_ros import cli

    out = tmp_path_factory.mktemp("tiny_smolvla")
    assert cli.main(["make-tiny-policy", str(out)]) == 0
    return str(out / "policy")


@pytest.fixture(scope="session")
def graph_assets(tiny_policy, tmp_path_factory) -> dict:
    """Assets of a whole-graph test: the tiny SmolVLA and an UNTRAINED scorer of its latent size (its pick
    is arbitrary: the scripted VLA stand-in goes on to the task's own target from wherever the planner
    left the arm). The trained demo scorer (skipvla_ros.assets) takes minutes to build; bench scorer
    measures it."""
    from skipvla_ros.core.scorer import ScorerConfig, TargetScorer

    scorer = tmp_path_factory.mktemp("untrained_scorer")
    TargetScorer(ScorerConfig(token_dim=128, num_tokens=64, min_tokens=8)).save(scorer)
    return {"policy": tiny_policy, "scorer": scorer}


def make_observation(seed: int = 0, workspace=(240, 320), wrist=(120, 160)):
    from skipvla_ros.vla.backends import Observation

    rng = np.random.default_rng(seed)
    return Observation(images={"workspace": rng.integers(0, 256, (*workspace, 3), dtype=np.uint8),
                               "wrist": rng.integers(0, 256, (*wrist, 3), dtype=np.uint8)},
                       state=rng.uniform(-0.5, 0.5, 7), stamp=1.0)


@pytest.fixture
def observation():
    return make_observation()
