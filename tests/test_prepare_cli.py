"""`geograph prepare` and `geograph group` from the command line: output, exit codes, safety."""

from __future__ import annotations

from pathlib import Path

from dataset_fixtures import VocImage, VocObject, coco_doc, make_coco, make_voc

from geograph_cli.data.index import INDEX_NAME, PreparedDataset
from geograph_cli.data.prepare import detect_format


def _voc(root: Path, n: int = 6) -> Path:
    images = [VocImage(f"p{i}_z2", lat=34.1478 + i * 2e-5,
                       objects=[VocObject(instance=str(i % 3))]) for i in range(n)]
    return make_voc(root, images, {"train": [f"p{i}" for i in range(n)]})


def test_prepare_pasadena_prints_the_summary_table(tmp_path: Path, cli) -> None:
    res = cli("prepare", _voc(tmp_path / "src"), "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    for row in ("images", "annotations", "instances", "views per instance", "scenes"):
        assert row in res.stdout
    assert "2 / 2 / 2" in res.stdout  # 3 instances, each in 2 of the 6 images
    assert "yaw unit: degrees" in res.stderr and "swapped in 6 of 6" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert len(ds.cameras) == 6 and len(ds.scenes) == 2 and ds.classes == ["tree"]
    assert ds.image_path("p0_z2") == (tmp_path / "src" / "Images" / "p0_z2.jpg").resolve()
    assert ds.meta["source_format"] == "pasadena"
    assert sorted(p.name for p in (tmp_path).iterdir()) == ["data", "src"]  # no temp folders


def test_prepare_coco_with_copy_stores_relative_paths(tmp_path: Path, cli) -> None:
    src = make_coco(tmp_path / "src", coco_doc(3))
    res = cli("prepare", src, "--out", tmp_path / "data", "--copy", "--format", "coco")
    assert res.code == 0, res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert {c.image_path for c in ds.cameras.values()} == {
        f"images/f00000{i}.jpg" for i in (1, 2, 3)}
    assert all(ds.image_path(i).is_file() for i in ds.cameras)
    assert ds.image_path("f000001").parent == (tmp_path / "data" / "images").resolve()


def test_existing_output_needs_overwrite(tmp_path: Path, cli) -> None:
    src = _voc(tmp_path / "src")
    out = tmp_path / "data"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    res = cli("prepare", src, "--out", out)
    assert res.code == 2 and "--overwrite" in res.stderr and (out / "keep.txt").exists()
    # --overwrite replaces only a prepared dataset: this folder is not one, so it stays.
    res = cli("prepare", src, "--out", out, "--overwrite")
    assert res.code == 2 and "not a prepared dataset" in res.stderr
    assert (out / "keep.txt").read_text() == "precious"
    (out / "keep.txt").unlink()
    assert cli("prepare", src, "--out", out).code == 0
    (out / "keep.txt").write_text("stale")
    res = cli("prepare", src, "--out", out, "--overwrite")
    assert res.code == 0 and not (out / "keep.txt").exists() and (out / INDEX_NAME).is_file()


def test_skips_are_warned_and_counted_strict_stops_with_exit_1(tmp_path: Path, cli) -> None:
    src = _voc(tmp_path / "src")
    (src / "Annotations" / "broken.xml").write_text("<annotation>")
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0
    assert "skipped: XML does not parse" in res.stdout and "broken.xml" in res.stderr
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and "broken.xml" in res.stderr and "XML does not parse" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "strict").exists()


def test_unknown_layout_and_bad_arguments(tmp_path: Path, cli) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hello")
    res = cli("prepare", tmp_path / "junk", "--out", tmp_path / "data")
    assert res.code == 1 and "unknown layout" in res.stderr and "junk" in res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "data").exists()
    res = cli("prepare", tmp_path / "nowhere", "--out", tmp_path / "data")
    assert res.code == 2 and "nowhere" in res.stderr
    res = cli("prepare", _voc(tmp_path / "src"), "--out", tmp_path / "d", "--format", "xml")
    assert res.code == 2 and "--format" in res.stderr
    res = cli("prepare", tmp_path / "src", "--out", tmp_path / "src", "--overwrite")
    assert res.code == 2 and (tmp_path / "src" / "Annotations").is_dir()


def test_detect_format(tmp_path: Path, cli) -> None:
    assert detect_format(_voc(tmp_path / "voc", 1)) == "pasadena"
    assert detect_format(make_coco(tmp_path / "coco", coco_doc(1))) == "coco"
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "a.jpg").write_bytes((tmp_path / "voc" / "Images" / "p0_z2.jpg").read_bytes())
    assert detect_format(folder) == "folder"
    res = cli("prepare", folder, "--out", folder / "data")  # would re-read its own copies
    assert res.code == 2 and "inside SRC" in res.stderr


def test_group_adds_scenes_for_ungrouped_images(tmp_path: Path, cli) -> None:
    doc = coco_doc(6)
    del doc["scenes"]
    for image in doc["images"]:
        image.pop("scene_id")
    make_coco(tmp_path / "src", doc)
    assert cli("prepare", tmp_path / "src", "--out", tmp_path / "data").code == 0
    res = cli("group", tmp_path / "data", "--radius", "30", "--views", "3")
    assert res.code == 0, res.stderr
    assert "scenes added" in res.stdout and "3 / 3 / 3" in res.stdout
    ds = PreparedDataset.open(tmp_path / "data")
    assert ds.scenes and all(s.source == "group" and len(s.image_ids) == 3 for s in ds.scenes)
    res = cli("group", tmp_path / "data")
    assert res.code == 0 and "already in a scene" in res.stderr
    assert len(PreparedDataset.open(tmp_path / "data").scenes) == len(ds.scenes)
    res = cli("group", tmp_path / "data", "--all", "--views", "2")
    assert res.code == 0
    assert all(len(s.image_ids) == 2 for s in PreparedDataset.open(tmp_path / "data").scenes)


def test_group_errors(tmp_path: Path, cli) -> None:
    res = cli("group", tmp_path)
    assert res.code == 1 and "not a prepared dataset" in res.stderr
    res = cli("group", tmp_path, "--radius", "-3")
    assert res.code == 2 and "--radius" in res.stderr
    assert "Traceback" not in res.stderr
