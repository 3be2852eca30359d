"""synth -> prepare: every annotation, instance id, true position and pose survives.

The expectations are read independently of the readers: the XML / JSON synth wrote (parsed
here with the standard library) and the truth CSVs.
"""

from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from geograph_cli.data.index import PreparedDataset
from geograph_cli.data.records import NO_INSTANCE

pytest.importorskip("geograph_cli.synth.generate")


def _truth_objects(world: Path) -> dict[int, tuple[float, float]]:
    with (world / "truth" / "objects.csv").open() as f:
        return {int(r["instance_id"]): (float(r["lat"]), float(r["lon"]))
                for r in csv.DictReader(f) if int(r["instance_id"]) != NO_INSTANCE}


def _latlon(text: str) -> tuple[float, float]:
    lat, lon = text.split(",")
    return float(lat), float(lon)


def _prepared(cli, world: Path, data: Path, *synth_args: str) -> PreparedDataset:
    res = cli("synth", world, *synth_args)
    assert res.code == 0, res.stderr
    res = cli("prepare", world, "--out", data, "--strict")
    assert res.code == 0, res.stderr
    return PreparedDataset.open(data)


def test_panorama_world_round_trip(tmp_path: Path, cli) -> None:
    world = tmp_path / "world"
    ds = _prepared(cli, world, tmp_path / "data", "--cameras", "10", "--width", "128",
                   "--height", "64", "--seed", "5", "--val-fraction", "0.34",
                   "--test-fraction", "0.34")
    truth = _truth_objects(world)
    xml_files = sorted((world / "Annotations").glob("*.xml"))
    assert sorted(ds.cameras) == [p.stem for p in xml_files]
    n_objects = n_distractors = 0
    for xml_path in xml_files:
        root = ET.parse(xml_path).getroot()
        cam = ds.cameras[xml_path.stem]
        assert (cam.lat, cam.lon) == _latlon(root.findtext("panocoords"))
        assert cam.heading_deg == pytest.approx(float(root.findtext("yaw")) % 360.0, abs=1e-9)
        assert (cam.width, cam.height) == (128, 64)  # <size> says 64 x 128: swapped
        got = ds.annotations[xml_path.stem]
        objects = root.findall("object")
        assert len(got) == len(objects)
        n_objects += len(objects)
        for obj, ann in zip(objects, got, strict=True):
            box = tuple(float(obj.find("bndbox").findtext(t)) for t in ("xmin", "ymin", "xmax",
                                                                         "ymax"))
            assert ann.box == box and ann.class_name == obj.findtext("name")
            assert ann.difficult == (obj.findtext("difficult") == "1")
            id_text = obj.findtext("ID")
            assert ann.instance_id == (NO_INSTANCE if id_text is None else int(id_text))
            location = obj.findtext("location")
            if location == "None":
                assert math.isnan(ann.obj_lat) and ann.instance_id == NO_INSTANCE
                n_distractors += 1
            else:
                assert (ann.obj_lat, ann.obj_lon) == _latlon(location)
                assert (ann.obj_lat, ann.obj_lon) == pytest.approx(truth[ann.instance_id],
                                                                   abs=1e-8)
    assert n_objects > n_distractors > 0
    lines = {s: (world / "ImageSets" / "Main" / f"{s}.txt").read_text().split()
             for s in ("train", "val", "test")}
    expected = sorted((s, lines[s][i:i + 4]) for s in ("train", "val", "test")
                      for i in range(0, len(lines[s]), 4))
    assert sorted((s.split, s.image_ids) for s in ds.scenes) == expected
    assert {c.split for c in ds.cameras.values()} == {"train", "val", "test"}
    assert min(len(s.image_ids) for s in ds.scenes) < 4  # a shorter last scene is kept


def test_dashcam_world_round_trip(tmp_path: Path, cli) -> None:
    world = tmp_path / "world"
    ds = _prepared(cli, world, tmp_path / "data", "--kind", "dashcam", "--cameras", "8",
                   "--width", "128", "--height", "72", "--seed", "3", "--sign-density", "12")
    truth = _truth_objects(world)
    doc = json.loads((world / "annotations" / "instances.json").read_text())
    id_of = {im["id"]: Path(im["file_name"]).stem for im in doc["images"]}
    for image in doc["images"]:
        cam = ds.cameras[id_of[image["id"]]]
        assert (cam.lat, cam.lon) == (image["pano_lat"], image["pano_lng"])
        assert cam.heading_deg == pytest.approx(image["projection"]["heading_deg"] % 360.0)
        assert cam.camera == {"kind": "pinhole", "width": 128, "height": 72,
                              "hfov_deg": image["projection"]["hfov_deg"]}
        assert cam.split == image["split"]
    names = {c["id"]: c["name"] for c in doc["categories"]}
    got = [a for i in ds.cameras for a in ds.annotations[i]]
    assert len(got) == len(doc["annotations"]) > 0
    assert any(a["detection_key"] == 99 for a in doc["annotations"])  # a distractor too
    by_key = {(a.image_id, a.box): a for a in got}
    for ann in doc["annotations"]:
        x, y, w, h = ann["bbox"]
        mine = by_key[(id_of[ann["image_id"]], (x, y, x + w, y + h))]
        assert mine.class_name == names[ann["category_id"]]
        if ann["detection_key"] == 99:
            assert mine.instance_id == NO_INSTANCE and math.isnan(mine.obj_lat)
        else:
            assert mine.instance_id == ann["detection_key"]
            assert (mine.obj_lat, mine.obj_lon) == (ann["obj_lat"], ann["obj_lng"])
            assert (mine.obj_lat, mine.obj_lon) == pytest.approx(truth[mine.instance_id],
                                                                 abs=1e-8)
    scenes = {s.scene_id: s.image_ids for s in ds.scenes}
    assert scenes == {str(s["id"]): [id_of[i] for i in s["image_ids"]] for s in doc["scenes"]}
