"""COCO-with-poses reader: field mapping, variants the contract allows, and bad input."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from dataset_fixtures import coco_doc, make_coco, write_jpeg

from geograph_cli.data.coco import read_coco
from geograph_cli.data.records import NO_INSTANCE
from geograph_cli.errors import DataError


def _categories(records) -> list[str]:
    return sorted(s.reason.split(": ", 1)[0] for s in records.skipped)


def test_maps_fields_and_converts_xywh_to_xyxy(tmp_path: Path) -> None:
    doc = coco_doc(2)
    doc["annotations"][1].update(detection_key=99, obj_lat=None, obj_lng=None)
    records = read_coco(make_coco(tmp_path, doc))
    first, second = records.cameras
    assert (first.image_id, first.lat, first.lon, first.heading_deg) == ("f000001", 51.50001,
                                                                          -0.14, 81.0)
    assert first.camera == {"kind": "pinhole", "width": 160, "height": 90, "hfov_deg": 90.0}
    assert first.split == "train" and Path(first.image_path).is_file()
    a, b = records.annotations
    assert a.box == (10.0, 20.0, 25.0, 45.0) and a.class_name == "sign"
    assert a.instance_id == 17 and (a.obj_lat, a.obj_lon) == (51.5003, -0.1399)
    assert b.instance_id == NO_INSTANCE and math.isnan(b.obj_lat) and math.isnan(b.obj_lon)
    assert [(s.scene_id, s.image_ids, s.split) for s in records.scenes] == [
        ("3", ["f000001", "f000002"], "train")]


def test_panorama_plain_heading_and_scenes_from_scene_id(tmp_path: Path) -> None:
    doc = coco_doc(3, width=128, height=64)
    del doc["scenes"]
    doc["images"][0]["projection"] = {"type": "equirectangular", "pano_yaw_deg": 370.0}
    doc["images"][1].pop("projection")
    doc["images"][1]["heading"] = 12.5  # plain heading, 2:1 image: a panorama
    for image in doc["images"]:
        image.pop("split")
    doc["images"][2]["scene_id"] = 8
    records = read_coco(make_coco(tmp_path, doc))
    cams = {c.image_id: c for c in records.cameras}
    assert cams["f000001"].camera["kind"] == "equirectangular"
    assert cams["f000001"].heading_deg == pytest.approx(10.0)
    assert cams["f000002"].camera["kind"] == "equirectangular"
    assert cams["f000002"].heading_deg == 12.5
    assert all(c.split == "" for c in records.cameras)
    assert sorted((s.scene_id, tuple(s.image_ids)) for s in records.scenes) == [
        ("3", ("f000001", "f000002")), ("8", ("f000003",))]


def test_file_without_scenes_or_scene_ids_has_no_scenes(tmp_path: Path) -> None:
    doc = coco_doc(2)
    del doc["scenes"]
    for image in doc["images"]:
        image.pop("scene_id")
    records = read_coco(make_coco(tmp_path, doc))
    assert records.scenes == [] and len(records.cameras) == 2


def _bad(tmp_path: Path, reason: str) -> Path:
    doc = coco_doc(2)
    bad_image, bad_ann = doc["images"][1], doc["annotations"][1]
    root = tmp_path / reason.replace(" ", "_")
    if reason == "box outside image":
        bad_ann["bbox"] = [150.0, 20.0, 30.0, 10.0]
    elif reason == "zero-area box":
        bad_ann["bbox"] = [10.0, 20.0, 0.0, 10.0]
    elif reason == "image without pose":
        bad_image.pop("pano_lat")
    elif reason == "unknown category":
        bad_ann["category_id"] = 5
    elif reason == "size mismatch":
        bad_image["width"] = 200
    make_coco(root, doc)
    if reason == "size mismatch":  # the file on disk keeps 160 px, the json claims 200
        write_jpeg(root / "images" / bad_image["file_name"], 160, 90)
    if reason == "not an image":
        (root / "images" / bad_image["file_name"]).write_bytes(b"GIF89a not really")
    if reason == "JSON does not parse":
        write_jpeg(root / "images" / "x.jpg", 16, 16)
        (root / "annotations" / "broken.json").write_text('{"images": [')
    return root


@pytest.mark.parametrize("reason", ["box outside image", "zero-area box", "image without pose",
                                    "unknown category", "size mismatch", "not an image",
                                    "JSON does not parse"])
def test_bad_input_is_skipped_and_counted_or_stops_in_strict_mode(tmp_path: Path,
                                                                  reason: str) -> None:
    root = _bad(tmp_path, reason)
    records = read_coco(root)
    assert _categories(records) == [reason]
    assert "f000001" in {c.image_id for c in records.cameras}
    with pytest.raises(DataError) as err:
        read_coco(root, strict=True)
    assert reason in str(err.value)
    assert re.search(r"(instances|broken)\.json|f000002\.jpg", str(err.value))


def test_not_a_coco_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="annotations"):
        read_coco(tmp_path)
