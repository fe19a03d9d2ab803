"""Demonstrations -> labels -> scorer, end to end on a small recorded dataset (scripted sim expert stand-in,
the tiny SmolVLA's tokens), and clear errors for what training cannot use."""

import json
import shutil

import numpy as np
import pytest

from skipvla_ros import cli
from skipvla_ros.training import dataset as schema


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two short `single` episodes at 5 fps, recorded and labelled through the CLI."""
    out = tmp_path_factory.mktemp("demos") / "ds"
    assert cli.main(["record", "--task", "single", "--episodes", "2", "--out", str(out), "--frame-stride", "6"]) == 0
    assert cli.main(["label", str(out)]) == 0
    return out


def test_depth_round_trip():
    depth = np.array([[0.0, 0.4567, 1.2], [np.nan, 2.9994, 70.0]], np.float32)
    back = schema.decode_depth(schema.encode_depth(depth))
    assert back.dtype == np.float32 and back[0, 0] == 0 and back[1, 0] == 0
    assert np.allclose(back[[0, 0, 1], [1, 2, 1]], [0.457, 1.2, 2.999], atol=5e-4)
    assert back[1, 2] == pytest.approx(65.535)              # clipped to the uint16 range
    coloured = schema.encode_depth(depth)
    coloured[0, 1, 2] = 7                                    # a colour image where the depth should be
    with pytest.raises(ValueError, match="blue channel"):
        schema.decode_depth(coloured)


def test_recorded_dataset_has_the_schema(recorded):
    from skipvla_ros.training.dataset import DemoDataset

    ds = DemoDataset(recorded)
    assert ds.fps == 5 and len(ds.episodes) == 2
    assert ds.state.shape == (len(ds), 7) and set(ds.tasks) <= {"put the red block in the box",
                                                                 "put the green block in the box",
                                                                 "put the blue block in the box"}
    rgb, depth = ds.workspace(0)
    assert rgb.shape == (240, 320, 3) and depth.shape == (240, 320) and 0.3 < np.median(depth[depth > 0]) < 1.5
    assert ds.images(0)["wrist"].shape == (120, 160, 3)
    meta = json.loads((recorded / schema.SIDECAR).read_text())
    assert np.asarray(meta["cameras"]["workspace"]["T_base_camera_optical"]).shape == (4, 4)
    assert "stand-in" in meta["source"].lower()


def test_a_malformed_sidecar_is_a_clear_error(recorded, tmp_path):
    from skipvla_ros.training.dataset import DemoDataset

    ds = copy_dataset(recorded, tmp_path / "ds")
    good = json.loads((ds / schema.SIDECAR).read_text())
    for change, reason in ((lambda m: m.setdefault("features", {}).update(wrsit="x"), "unknown features"),
                           (lambda m: m["cameras"]["workspace"].pop("T_base_camera_optical"), "T_base_camera_optical")):
        meta = json.loads(json.dumps(good))
        change(meta)
        (ds / schema.SIDECAR).write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=reason):
            DemoDataset(ds)


def test_labels_have_a_grasp_and_a_release_per_episode(recorded):
    from skipvla_ros.training.label import load_labels

    labels = load_labels(recorded)
    assert list(labels["seg_kind"]) == ["grasp", "release"] * 2
    assert np.mean(labels["target"] >= 0) > 0.6
    # the release targets are the open box (16 cm), the grasp targets a block (4 cm, wider when turned)
    for seg, kind in enumerate(labels["seg_kind"]):
        rows = np.flatnonzero((labels["segment"] == seg) & (labels["target"] >= 0))
        width = labels["boxes"][rows, labels["target"][rows], 3]
        assert np.all(width > 0.12) if kind == "release" else np.all(width < 0.07)


def test_the_labels_fingerprint_is_of_their_content(recorded, tmp_path):
    """Labelled again (here with the squeeze off: no grasp of the stand-in expert needs it), the same labels
    have the same fingerprint, whatever their meta (settings, wall time); other targets another."""
    from skipvla_ros.training.label import LABELS, labels_fingerprint

    ds = copy_dataset(recorded, tmp_path / "ds")
    assert cli.main(["label", str(ds), "--squeeze-m", "0"]) == 0
    assert labels_fingerprint(ds) == labels_fingerprint(recorded) is not None
    with np.load(ds / LABELS) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["target"] = np.where(arrays["target"] >= 0, 0, -1)
    np.savez_compressed(ds / LABELS, **arrays)
    assert labels_fingerprint(ds) != labels_fingerprint(recorded)
    assert labels_fingerprint(tmp_path) is None


def test_an_action_gripper_that_is_no_opening_is_a_clear_error_of_the_squeeze(recorded, tmp_path, capsys):
    """A dataset whose action's gripper is not an opening in m (here a normalised 0..1 command): the squeeze
    would read the fingers as stopped short of it throughout; the labeller says so, and labels it with the
    squeeze off."""
    import pyarrow.parquet as pq

    ds = copy_dataset(recorded, tmp_path / "ds")
    for path in (ds / "data").rglob("*.parquet"):
        table = pq.read_table(path)
        action = np.stack(table.column("action").to_numpy(zero_copy_only=False))
        action[:, 6] = action[:, 6] / 0.094
        column = table.schema.get_field_index("action")
        table = table.set_column(column, "action", pa_list(action, table.schema.field("action").type))
        pq.write_table(table, path)
    assert cli.main(["label", str(ds)]) != 0
    assert "not an opening in m" in capsys.readouterr().err
    assert cli.main(["label", str(ds), "--squeeze-m", "0"]) == 0


def pa_list(rows: np.ndarray, type_):
    import pyarrow as pa

    return pa.array([list(map(float, r)) for r in rows], type=type_)


@pytest.fixture(scope="module")
def trained(recorded, tiny_policy, tmp_path_factory):  # noqa: F811
    """The scorer trained through the CLI (3 epochs) and the CLI's output of that run."""
    out = tmp_path_factory.mktemp("scorer") / "scorer"
    args = ["train-scorer", "--dataset", str(recorded), "--policy", tiny_policy, "--out", str(out), "--epochs", "3"]
    return out, args


def test_train_scorer_end_to_end_and_token_cache(recorded, trained, capsys):
    from skipvla_ros.core.scorer import TargetScorer
    from skipvla_ros.training.label import load_labels
    from skipvla_ros.training.train_scorer import TOKENS_DIR

    out, args = trained
    assert cli.main(args) == 0
    first = capsys.readouterr().out
    assert (out / "loss.png").stat().st_size > 1000
    scorer = TargetScorer.load(out)
    assert "tiny SmolVLA, random weights" in scorer.meta["features"]
    assert scorer.meta["train"]["frames"]["val"] > 0 and len(scorer.meta["history"]) == 3
    assert list((recorded / TOKENS_DIR).glob("*.npz"))
    assert cli.main(args) == 0                        # a second run: the tokens come from the cache
    assert "VL tokens: 0 computed" in capsys.readouterr().out and "VL tokens: 0 computed" not in first

    labels = load_labels(recorded)
    row = int(np.flatnonzero(labels["target"] >= 0)[0])
    c = scorer.config
    boxes = labels["boxes"][row, : labels["n_boxes"][row]]
    index, scores = scorer.select(boxes, np.zeros((c.num_tokens, c.token_dim)), np.zeros(7))
    assert 0 <= index < len(boxes) and scores.shape == (len(boxes),)


def test_a_scorer_of_another_latent_width_is_a_clear_error(recorded, trained, tiny_policy, tmp_path):  # noqa: F811
    from skipvla_ros.core.scorer import ScorerConfig, TargetScorer
    from skipvla_ros.training.train_scorer import evaluate_dataset

    c = TargetScorer.load(trained[0]).config if (trained[0] / "scorer.pt").is_file() else None
    if c is None:                                          # run alone: train it first
        assert cli.main(trained[1]) == 0
        c = TargetScorer.load(trained[0]).config
    other = TargetScorer(ScorerConfig(token_dim=c.token_dim // 2, num_tokens=c.num_tokens)).save(tmp_path / "other")
    with pytest.raises(ValueError, match="do not fit the scorer"):
        evaluate_dataset(other, recorded, tiny_policy, progress=False)


def copy_dataset(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_no_labelled_boxes_is_a_clear_error(recorded, tiny_policy, tmp_path):  # noqa: F811
    from skipvla_ros.training.label import LABELS
    from skipvla_ros.training.train_scorer import train_scorer

    ds = copy_dataset(recorded, tmp_path / "ds")
    with np.load(ds / LABELS) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["n_boxes"][:] = 0
    np.savez(ds / LABELS, **arrays)
    with pytest.raises(ValueError, match="no labelled frames with boxes"):
        train_scorer(ds, tiny_policy, tmp_path / "out", progress=False)
    (ds / LABELS).unlink()
    with pytest.raises(FileNotFoundError, match="skipvla label"):
        train_scorer(ds, tiny_policy, tmp_path / "out", progress=False)


def test_nan_tokens_are_a_clear_error(recorded, trained, tiny_policy, tmp_path):  # noqa: F811
    from skipvla_ros.training.train_scorer import TOKENS_DIR, train_scorer

    if not list((recorded / TOKENS_DIR).glob("*.npz")):   # run alone: fill the token cache first
        assert cli.main(trained[1]) == 0
    ds = copy_dataset(recorded, tmp_path / "ds")
    cache = next((ds / TOKENS_DIR).glob("*.npz"))
    with np.load(cache) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["tokens"][0, 0, 0] = np.nan
    np.savez(cache, **arrays)
    with pytest.raises(ValueError, match="NaN or Inf in the policy's VL tokens"):
        train_scorer(ds, tiny_policy, tmp_path / "out", progress=False)


def test_labels_of_other_cameras_and_zero_epochs_are_clear_errors(recorded, tiny_policy, tmp_path):  # noqa: F811
    from skipvla_ros.training.train_scorer import TrainConfig, train_scorer

    with pytest.raises(ValueError, match="epochs must be >= 1"):
        train_scorer(recorded, tiny_policy, tmp_path / "out", TrainConfig(epochs=0), progress=False)
    # The extrinsics corrected after labelling: the labels' boxes are in the old camera's frame.
    ds = copy_dataset(recorded, tmp_path / "ds")
    meta = json.loads((ds / schema.SIDECAR).read_text())
    meta["cameras"]["workspace"]["T_base_camera_optical"][0][3] += 0.01
    (ds / schema.SIDECAR).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="other cameras"):
        train_scorer(ds, tiny_policy, tmp_path / "out", TrainConfig(epochs=1), progress=False)


def test_train_scorer_feeds_the_policy_as_the_vla_node_does(recorded, trained, tiny_policy, tmp_path,
                                                          capsys):  # noqa: F811
    """--feature-map maps the policy's inputs to the observations (the vla node's feature_map); the tokens of
    another feeding are cached apart, and the scorer keeps how it was fed (evaluation feeds the same)."""
    from skipvla_ros.core.scorer import TargetScorer
    from skipvla_ros.training.train_scorer import evaluate_dataset

    out = tmp_path / "swapped"
    swapped = ["observation.images.workspace=wrist", "observation.images.wrist=workspace", "observation.state=state"]
    base = ["train-scorer", "--dataset", str(recorded), "--policy", tiny_policy, "--out", str(out), "--epochs", "1",
            "--resize-images", "--feature-map"]                      # the wrist image is smaller: resized
    assert cli.main(base + swapped) == 0
    assert "VL tokens: 0 computed" not in capsys.readouterr().out      # not the default feeding's cache
    assert TargetScorer.load(out).meta["train"]["config"]["feature_map"] == swapped
    if not (trained[0] / "scorer.pt").is_file():
        assert cli.main(trained[1]) == 0
    assert TargetScorer.load(out).meta["token_layout"] != TargetScorer.load(trained[0]).meta["token_layout"]
    assert evaluate_dataset(out, recorded, tiny_policy, progress=False)["frames"] > 0
    assert cli.main(base + ["observation.images.workspace=workspace"]) == 2
    assert "has no observation in the feature map" in capsys.readouterr().err
