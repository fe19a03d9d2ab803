"""Unit tests of the VLA backends (no ROS): the tiny SmolVLA builder, the lerobot backend (chunk, VL
tokens from the same pass and alone, bad observations), generic loading (ACT, no VL tokens) and the
scripted stand-in's emulated latency."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from vla_fixtures import TASK, make_observation

from skipvla_ros.vla import backends
from skipvla_ros.vla.backends import ObservationError


@pytest.fixture(scope="module")
def smolvla(tiny_policy):
    return backends.make_backend("lerobot", policy_path=tiny_policy)


def test_tiny_checkpoint_is_a_real_lerobot_checkpoint(tiny_policy, smolvla):
    folder = Path(tiny_policy)
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (folder / name).is_file(), name
    config = json.loads((folder / "config.json").read_text())
    assert config["type"] == "smolvla" and config["load_vlm_weights"] is False
    assert Path(config["vlm_model_name"]) == folder.parent / "vlm"  # the VLM folder beside the checkpoint
    assert 1.2e6 < smolvla.n_parameters < 1.5e6
    assert (smolvla.chunk_size, smolvla.action_dim) == (50, 7)
    assert smolvla.cameras == ("workspace", "wrist")


def test_chunk_shape_finite_and_tokens_as_the_policy_says(smolvla, observation):
    result = smolvla.chunk(observation, TASK)
    assert result.actions.shape == (50, 7) and result.actions.dtype == np.float32
    assert np.all(np.isfinite(result.actions))
    model = smolvla.policy.model
    tokenizer = model.vlm_with_expert.processor.tokenizer
    vision = model.vlm_with_expert.config.vision_config
    per_camera = (vision.image_size // vision.patch_size) ** 2 // model.vlm_with_expert.config.scale_factor ** 2
    n_language = len(tokenizer(TASK + "\n")["input_ids"])
    d = model.vlm_with_expert.config.text_config.hidden_size
    assert result.tokens.shape == (2 * per_camera + n_language + 1, d)  # cameras, language, state
    assert np.all(np.isfinite(result.tokens))
    assert result.timing.compute_s > 0 and result.timing.wait_s == 0


def test_features_alone_equal_the_chunk_pass_tokens(smolvla, observation):
    chunked = smolvla.chunk(observation, TASK)
    alone = smolvla.features(observation, TASK)
    np.testing.assert_array_equal(alone.tokens, chunked.tokens)
    # The features-only pass stops after the prefix: no denoising steps.
    assert alone.timing.compute_s < chunked.timing.compute_s


def test_tokens_depend_on_images_and_task(smolvla, observation):
    base = smolvla.features(observation, TASK).tokens
    other_image = smolvla.features(make_observation(seed=1), TASK).tokens
    assert not np.allclose(base[:16], other_image[:16])
    other_task = smolvla.features(observation, "put the blue block in the box").tokens
    assert other_task.shape == base.shape and not np.allclose(base[32:], other_task[32:])


@pytest.mark.parametrize("change, reason", [
    (lambda o: o.images.pop("wrist"), "'wrist'.*missing"),
    (lambda o: o.images.update(workspace=np.zeros((480, 640, 3), np.uint8)), "640x480.*expects 320x240"),
    (lambda o: o.images.update(wrist=np.zeros((120, 160), np.uint8)), r"\[H, W, 3\] uint8"),
    (lambda o: o.images.update(wrist=np.zeros((120, 160, 3), np.float32)), r"\[H, W, 3\] uint8"),
    (lambda o: setattr(o, "state", np.zeros(6)), "6 values"),
    (lambda o: setattr(o, "state", np.full(7, np.nan)), "not finite"),
])
def test_bad_observations_are_refused_with_the_reason(smolvla, change, reason):
    obs = make_observation()
    change(obs)
    with pytest.raises(ObservationError, match=reason):
        smolvla.chunk(obs, TASK)
    with pytest.raises(ObservationError, match=reason):
        smolvla.features(obs, TASK)


def test_resize_images_accepts_other_sizes(tiny_policy):
    backend = backends.make_backend("lerobot", policy_path=tiny_policy, resize_images=True)
    result = backend.chunk(make_observation(workspace=(480, 640), wrist=(240, 320)), TASK)
    assert result.actions.shape == (50, 7)


def test_feature_map_must_cover_every_policy_input(tiny_policy):
    with pytest.raises(ValueError, match="observation.images.wrist"):
        backends.make_backend("lerobot", policy_path=tiny_policy,
                              feature_map={"observation.images.workspace": "workspace", "observation.state": "state"})


def test_act_loads_through_the_same_path_and_has_no_vl_tokens(tmp_path):
    """ACT (a non-VLA lerobot policy) with its processors: chunks work, features() says there are none."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    import torch

    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 240, 320))
    config = ACTConfig(
        device="cpu", push_to_hub=False, pretrained_backbone_weights=None, chunk_size=10, n_action_steps=10,
        dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1,
        input_features={"observation.images.workspace": image,
                        "observation.images.wrist": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 120, 160)),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(7,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    stats = {k: {"mean": torch.zeros(7), "std": torch.ones(7), "min": -torch.ones(7), "max": torch.ones(7)}
             for k in ("observation.state", "action")}
    stats.update({k: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25),
                      "min": torch.zeros(3, 1, 1), "max": torch.ones(3, 1, 1)}
                  for k in ("observation.images.workspace", "observation.images.wrist")})
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    ACTPolicy(config).save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    backend = backends.make_backend("lerobot", policy_path=str(tmp_path))
    result = backend.chunk(make_observation(), TASK)
    assert result.actions.shape == (10, 7) and np.all(np.isfinite(result.actions))
    assert result.tokens is None
    with pytest.raises(backends.NoFeaturesError, match="act"):
        backend.features(make_observation(), TASK)


def test_pi05_says_it_needs_the_patched_transformers(tmp_path):
    """Documented, not faked: lerobot's pi0/pi05 need a transformers fork that cannot be installed here."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    PI05Config(device="cpu", push_to_hub=False)._save_pretrained(tmp_path)
    with pytest.raises(RuntimeError, match="patched transformers"):
        backends.make_backend("lerobot", policy_path=str(tmp_path))


class _StubExpert:
    """Stands in for standins.expert.ScriptedExpert in a timing test: a constant chunk."""

    def chunk(self, q, objects, k):
        return np.tile(np.asarray(q, dtype=float), (k, 1))


def test_scripted_call_lasts_its_emulated_latency_its_compute_included(tiny_policy, observation):
    backend = backends.make_backend("scripted", feature_policy_path=tiny_policy, latency_s=0.3,
                                    features_latency_frac=0.5, chunk_size=20)
    backend._expert, backend._expert_task = _StubExpert(), TASK
    observation.objects = []
    backend.chunk(observation, TASK)  # warm-up
    t0 = time.perf_counter()
    result = backend.chunk(observation, TASK)
    wall = time.perf_counter() - t0
    assert result.actions.shape == (20, 7)
    assert result.timing.compute_s > 0.001  # the expert and a real lerobot prefix pass ran
    assert result.timing.wait_s == pytest.approx(max(0.0, 0.3 - result.timing.compute_s))
    assert wall >= max(0.3, result.timing.compute_s) - 1e-3
    assert result.tokens.shape[1] == 128

    t0 = time.perf_counter()
    feats = backend.features(observation, TASK)
    wall = time.perf_counter() - t0
    assert feats.timing.wait_s == pytest.approx(max(0.0, 0.15 - feats.timing.compute_s))
    assert wall >= max(0.15, feats.timing.compute_s) - 1e-3
    np.testing.assert_array_equal(feats.tokens, result.tokens)


def test_scripted_reset_starts_a_new_expert(tiny_policy):
    backend = backends.make_backend("scripted", feature_policy_path=tiny_policy, latency_s=0.0)
    first = backend.expert(TASK)
    assert backend.expert(TASK) is first            # kept within an episode
    backend.reset()                                 # a new episode
    assert backend.expert(TASK) is not first


def test_scripted_needs_the_sim_objects(tiny_policy, observation):
    backend = backends.make_backend("scripted", feature_policy_path=tiny_policy, latency_s=0.0)
    with pytest.raises(ObservationError, match="objects"):
        backend.chunk(observation, TASK)


@pytest.mark.parametrize("text, expected", [
    ("put the red block in the box", ("single", "red")),
    ("put the green block in the box", ("single", "green")),
    ("put the red block and the blue block in the box", ("multi", "red")),
    ("stack the blocks into a tower", ("stack", "red")),
])
def test_sim_task_from_text(text, expected):
    assert backends.sim_task(text) == expected


def test_sim_task_unknown_text():
    with pytest.raises(ValueError, match="only the sim's instructions"):
        backends.sim_task("fold the towel")


def test_unknown_backend():
    with pytest.raises(ValueError, match="unknown VLA backend"):
        backends.make_backend("nope")
