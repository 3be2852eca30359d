"""Paths from annotations and folder walks stay inside the dataset."""

from __future__ import annotations

import os
from pathlib import Path

from dataset_fixtures import coco_doc
from hostile_fixtures import (
    VocImage,
    assert_one_line,
    hidden_leftovers,
    make_coco,
    make_voc,
    photo,
    snapshot,
    voc_xml,
    write_jpeg,
)

from geograph_cli.data.index import PreparedDataset


def _coco_with(tmp_path: Path, file_name: str) -> Path:
    """A COCO folder of two good images and a third whose file_name is file_name."""
    doc = coco_doc(3)
    src = make_coco(tmp_path / "src", doc)
    doc["images"][2]["file_name"] = file_name
    (src / "annotations" / "instances.json").write_text(__import__("json").dumps(doc))
    return src


def test_coco_dotdot_file_name_with_copy_writes_nothing_outside_data(tmp_path, cli) -> None:
    src = _coco_with(tmp_path, "../../outside.png")
    write_jpeg(tmp_path / "outside.png", 160, 90)  # what src/images/../../outside.png names
    out = tmp_path / "data"
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", out, "--copy")
    assert res.code == 0, res.stderr
    assert "skipped: path outside dataset" in res.stdout and "outside.png" in res.stderr
    assert snapshot(tmp_path, exclude=out) == before  # nothing written (or lost) outside OUT
    assert sorted(p.name for p in (out / "images").iterdir()) == ["f000001.jpg", "f000002.jpg"]
    assert hidden_leftovers(tmp_path) == []
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "instances.json", "path outside dataset")


def test_coco_absolute_file_name_refused_unless_allowed(tmp_path, cli) -> None:
    elsewhere = tmp_path / "elsewhere" / "abs.jpg"
    write_jpeg(elsewhere, 160, 90)
    src = _coco_with(tmp_path, str(elsewhere))
    res = cli("prepare", src, "--out", tmp_path / "d1")
    assert res.code == 0 and "skipped: path outside dataset" in res.stdout
    assert len(PreparedDataset.open(tmp_path / "d1").cameras) == 2
    # The explicit option accepts it, and --copy still copies it inside DATA/images.
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", tmp_path / "d2", "--allow-absolute-paths", "--copy")
    assert res.code == 0, res.stderr
    ds = PreparedDataset.open(tmp_path / "d2")
    assert len(ds.cameras) == 3
    assert all((tmp_path / "d2" / "images") in ds.image_path(i).parents for i in ds.cameras)
    assert snapshot(tmp_path, exclude=tmp_path / "d2") == before


def test_voc_filename_leading_out_is_skipped(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1")])
    write_jpeg(tmp_path / "secret.jpg", 128, 64)
    xml = voc_xml(VocImage("p1")).replace("<filename>p1.jpg</filename>",
                                          "<filename>../../secret.jpg</filename>")
    (src / "Annotations" / "p1.xml").write_text(xml)
    (src / "Annotations" / "p2.xml").write_text(voc_xml(VocImage("p2")).replace(
        "<filename>p2.jpg</filename>", f"<filename>{tmp_path / 'secret.jpg'}</filename>"))
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", tmp_path / "data", "--copy")
    assert res.code == 0, res.stderr
    assert "skipped: path outside dataset" in res.stdout
    assert "p1.xml" in res.stderr and "p2.xml" in res.stderr
    assert list(PreparedDataset.open(tmp_path / "data").cameras) == ["p0"]
    assert snapshot(tmp_path, exclude=tmp_path / "data") == before


def test_folder_symlink_leaving_src_is_skipped(tmp_path, cli) -> None:
    src = tmp_path / "photos"
    photo(src / "a.jpg")
    photo(tmp_path / "private" / "b.jpg")
    os.symlink(tmp_path / "private" / "b.jpg", src / "b.jpg")
    os.symlink(tmp_path / "private", src / "linked")  # a folder link: not walked at all
    res = cli("prepare", src, "--out", tmp_path / "data", "--format", "folder")
    assert res.code == 0, res.stderr
    assert "skipped: path outside dataset" in res.stdout and "b.jpg" in res.stderr
    assert list(PreparedDataset.open(tmp_path / "data").cameras) == ["a"]
    res = cli("prepare", src, "--out", tmp_path / "all", "--format", "folder",
              "--allow-absolute-paths")
    assert res.code == 0 and sorted(PreparedDataset.open(tmp_path / "all").cameras) == ["a", "b"]


def test_voc_image_symlink_leading_out_is_skipped(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1", write_image=False)])
    write_jpeg(tmp_path / "elsewhere.jpg", 128, 64)
    os.symlink(tmp_path / "elsewhere.jpg", src / "Images" / "p1.jpg")
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: path outside dataset" in res.stdout and "p1.xml" in res.stderr
    assert list(PreparedDataset.open(tmp_path / "data").cameras) == ["p0"]
