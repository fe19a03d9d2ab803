"""The build-once assets' markers (skipvla_ros/assets.py): a step is made again only when what it depends on
changed. The recording and labelling themselves are faked here (they are tested in test_record, test_labels)."""

import dataclasses
import json

from skipvla_ros import assets
from skipvla_ros.training import label, record


def test_a_dataset_is_labelled_again_without_recording_again_when_only_the_label_settings_change(tmp_path, monkeypatch):
    calls = []

    def fake_record(tasks, episodes, folder, **_):
        calls.append("record")
        (folder / "meta").mkdir(parents=True, exist_ok=True)

    def fake_label(folder, **_):
        calls.append("label")
        (folder / label.LABELS).write_text("labels")

    monkeypatch.setattr(record, "record", fake_record)
    monkeypatch.setattr(label, "label_dataset", fake_label)
    folder = tmp_path / "dataset"
    assets.ensure_dataset(folder, ["single"], 2)
    assets.ensure_dataset(folder, ["single"], 2)
    assert calls == ["record", "label"]                    # built once, then reused
    assets.ensure_dataset(folder, ["single"], 3)
    assert calls == ["record", "label"] * 2                # another recording: labelled anew too

    @dataclasses.dataclass
    class Stricter(label.LabelConfig):
        squeeze_m: float = 0.0

    monkeypatch.setattr(label, "LabelConfig", Stricter)
    assets.ensure_dataset(folder, ["single"], 3)
    assert calls == ["record", "label"] * 2 + ["label"]    # the labels only
    assert json.loads((folder / assets.MARKER).read_text())["label"]["config"]["squeeze_m"] == 0.0
