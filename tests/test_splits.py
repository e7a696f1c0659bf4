"""The fixed train_real split: at least 10 validation scenes of every kind, disjoint from training."""

import json

import pytest

from rayinit.data.splits import SPLIT_DIR, load_split

KINDS = ("object 360", "partial arc", "forward-facing", "scene", "synthetic")


def test_train_real_split_covers_every_kind_and_is_disjoint(shared_data):
    split = load_split("train_real")
    assert len(split.validation) >= 10
    kinds = list(split.kinds.values())
    for kind in KINDS:
        assert any(k.startswith(kind) for k in kinds), kind
    names = {p.name for p in split.validation}
    assert not names & {p.name for p in split.train}
    assert len(split.train) + len(split.validation) == sum(
        1 for p in (shared_data / "train_real").iterdir() if p.is_dir())
    masks = {p.name: (p / "masks").is_dir() for p in split.validation}
    entries = json.loads((SPLIT_DIR / "train_real.json").read_text())["validation"]
    listed = {e["scene"]: e["masks"] for e in entries}
    assert masks == listed  # the file says truly which scenes have masks
    assert any(masks.values()) and not all(masks.values())  # mask boxes and centre crops are both validated


def test_split_errors_name_the_problem(tmp_path):
    bad = tmp_path / "s.json"
    bad.write_text(json.dumps({"root": str(tmp_path), "validation": [{"scene": "gone"}]}))
    with pytest.raises(FileNotFoundError, match="gone"):
        load_split(bad)
    with pytest.raises(FileNotFoundError, match="split file not found"):
        load_split("no_such_split")
    bad.write_text(json.dumps({"root": str(tmp_path / "nothing"), "validation": []}))
    with pytest.raises(FileNotFoundError, match="scene root not found"):
        load_split(bad)
