"""The scorer model (core/scorer.py): shapes, masking, clear errors, persistence, and that it
learns a toy problem in which one token decides the target."""

import numpy as np
import pytest
import torch

from skipvla_ros.core.scorer import ScorerConfig, TargetScorer, grid_coordinates, grid_spec


def make(t=41, d=32):
    torch.manual_seed(0)
    return TargetScorer(ScorerConfig(token_dim=d, num_tokens=t))


def test_scores_per_box_with_padding_masked():
    model = make()
    boxes = torch.randn(2, 5, 6)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    scores, aux, wanted = model(boxes, mask, torch.randn(2, 41, 32), torch.randn(2, 7))
    assert scores.shape == (2, 5) and aux.shape == (2, 5, 3) and wanted.shape == (2, 3)
    assert torch.isinf(scores[1, 2:]).all() and torch.isfinite(scores[0]).all()


@pytest.mark.parametrize("boxes,tokens,state,reason", [
    (np.zeros((0, 6)), np.zeros((41, 32)), np.zeros(7), "no boxes"),
    (np.zeros((3, 4)), np.zeros((41, 32)), np.zeros(7), r"\[M, 6\]"),
    (np.zeros((3, 6)), np.zeros((41, 16)), np.zeros(7), "latent must be"),
    (np.zeros((3, 6)), np.zeros((40, 32)), np.zeros(7), "tokens"),
    (np.full((3, 6), np.nan), np.zeros((41, 32)), np.zeros(7), "NaN"),
    (np.zeros((3, 6)), np.full((41, 32), np.inf), np.zeros(7), "NaN or Inf in the latent"),
    (np.zeros((3, 6)), np.zeros((41, 32)), np.zeros(3), "state"),
])
def test_bad_input_gives_a_clear_error(boxes, tokens, state, reason):
    with pytest.raises(ValueError, match=reason):
        make().select(boxes, tokens, state)


def test_save_and_load_round_trip(tmp_path):
    model = make()
    boxes, tokens, state = np.random.rand(4, 6), np.random.rand(41, 32), np.random.rand(7)
    index, scores = model.select(boxes, tokens, state)
    loaded = TargetScorer.load(model.save(tmp_path / "scorer", extra={"features": "test"}))
    i2, s2 = loaded.select(boxes, tokens, state)
    assert i2 == index and np.allclose(s2, scores) and loaded.meta["features"] == "test"
    with pytest.raises(FileNotFoundError, match="train-scorer"):
        TargetScorer.load(tmp_path / "missing")


def test_learns_a_toy_problem_where_one_token_decides_the_target():
    """Token 3 carries a one-hot of which box corner (by centroid) is the target; the rest is noise."""
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    t, d, m = 12, 16, 4
    corners = np.array([[0.2, 0.2], [0.2, -0.2], [0.45, 0.2], [0.45, -0.2]])

    def batch(n):
        tokens = rng.normal(size=(n, t, d)).astype(np.float32)
        target = rng.integers(0, m, n)
        tokens[:, 3, :] = 0.0
        tokens[np.arange(n), 3, target] = 3.0
        order = np.array([rng.permutation(m) for _ in range(n)])      # boxes in random order
        boxes = np.zeros((n, m, 6), np.float32)
        boxes[:, :, :2] = corners[order]
        boxes[:, :, 2] = 0.02
        boxes[:, :, 3:] = 0.04
        label = np.argmax(order == target[:, None], axis=1)
        return (torch.from_numpy(boxes), torch.ones(n, m, dtype=torch.bool), torch.from_numpy(tokens),
                torch.zeros(n, 7), torch.from_numpy(label))

    model = TargetScorer(ScorerConfig(token_dim=d, num_tokens=t, model_dim=32))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(300):
        boxes, mask, tokens, state, label = batch(64)
        scores, _, _ = model(boxes, mask, tokens, state)
        loss = torch.nn.functional.cross_entropy(scores, label)
        opt.zero_grad()
        loss.backward()
        opt.step()
    boxes, mask, tokens, state, label = batch(500)
    with torch.no_grad():
        accuracy = (model(boxes, mask, tokens, state)[0].argmax(-1) == label).float().mean().item()
    assert accuracy > 0.95, accuracy


def test_grid_prior_places_a_box_on_its_image_tokens():
    """A point on the optical axis lands in the middle of the picture: 320x240 resized to 256x192 and padded
    at the top to 256x256, on an 8x8 token grid, that is column 4, row 5; the box's attention peaks there."""
    camera = {"width": 320, "height": 240, "fx": 200.0, "fy": 200.0, "cx": 159.5, "cy": 119.5}
    grid = grid_spec(2, 8, 8, (320, 240), (256, 256), camera, np.eye(4))
    where = grid_coordinates(grid, torch.tensor([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]))
    assert torch.allclose(where[0], torch.tensor([4.0, 5.0]), atol=1e-4)
    assert torch.allclose(where[1], torch.tensor([4.0 + 40 / 1.25 / 32, 5.0]), atol=1e-4)  # 40 px right
    model = TargetScorer(ScorerConfig(token_dim=8, num_tokens=70, grid=grid))
    bias = model._grid_bias(torch.tensor([[[0.0, 0.0, 1.0, 0.1, 0.1, 0.1]]]), 70, None)   # [heads, 1, 70]
    assert int(bias[0, 0].argmax()) == 2 + 4 * 8 + 3       # row 4 (centre 4.5), column 3 (centre 3.5): nearest cells
    assert bias.shape == (model.config.heads, 1, 70)
