"""The labelled real set in datasets/real: its JSON files are what its CSVs build, prepare
reads it whole, and its splits keep places apart."""

from __future__ import annotations

import importlib.util
import json
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT / "datasets" / "real"


def build_module():
    spec = importlib.util.spec_from_file_location("build_real_set",
                                                  ROOT / "tools" / "build_real_set.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def committed() -> dict[str, dict]:
    return {s: json.loads((REAL / "annotations" / f"instances_{s}.json").read_text())
            for s in ("train", "val", "test")}


def test_committed_annotations_are_what_the_label_csvs_build(committed) -> None:
    assert build_module().build(REAL) == committed


def test_no_place_and_no_scene_is_in_two_splits(committed) -> None:
    place_splits: dict[str, set[str]] = defaultdict(set)
    scene_splits: dict[str, set[str]] = defaultdict(set)
    for split, doc in committed.items():
        for image in doc["images"]:
            place_splits[image["place"]].add(split)
        for scene in doc["scenes"]:
            scene_splits[str(scene["id"])].add(split)
    assert all(len(s) == 1 for s in place_splits.values())
    assert all(len(s) == 1 for s in scene_splits.values())


def test_test_split_is_large_enough_for_a_stable_ap(committed) -> None:
    test = committed["test"]
    trees = [a for a in test["annotations"] if a["category_id"] == 1]
    assert len(test["images"]) >= 100 and len(trees) >= 400
    assert len({i["place"] for i in test["images"]}) >= 2


def test_every_source_folder_names_its_licence() -> None:
    folders = [p for p in (REAL / "images").iterdir() if p.is_dir()]
    assert folders
    for folder in folders:
        text = (folder / "SOURCE.md").read_text(encoding="utf-8").lower()
        assert "licen" in text, folder


def test_prepare_reads_every_photo_and_box(cli, committed, tmp_path: Path) -> None:
    from geograph_cli.data.index import PreparedDataset

    res = cli("prepare", REAL, "--out", tmp_path / "data", "-q")
    assert res.code == 0, res.stderr
    data = PreparedDataset.open(tmp_path / "data")
    assert data.classes == ["pole", "sign", "tree"]
    assert len(data.cameras) == sum(len(d["images"]) for d in committed.values())
    boxes = sum(len(a) for a in data.annotations.values())
    assert boxes == sum(len(d["annotations"]) for d in committed.values())
    splits = {c.split for c in data.cameras.values()}
    assert splits == {"train", "val", "test"}
