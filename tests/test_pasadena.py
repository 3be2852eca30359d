"""Pasadena VOC reader: the documented quirks, and every kind of bad input one by one."""

from __future__ import annotations

import math
import os
import pickle
import re
from pathlib import Path

import pytest
from dataset_fixtures import PANO_H, PANO_W, VocImage, VocObject, make_voc

from geograph_cli.data.pasadena import read_pasadena, safe_unpickle, yaw_is_radians, zoom_key
from geograph_cli.data.records import NO_INSTANCE
from geograph_cli.errors import DataError


def _categories(records) -> list[str]:
    return sorted(s.reason.split(": ", 1)[0] for s in records.skipped)


def test_reads_pose_boxes_ids_and_locations(tmp_path: Path) -> None:
    objects = [VocObject(box=(10.5, 20, 30.25, 50), instance="17", location="34.1,-118.2"),
               VocObject(name="tree", instance=None, location="None", difficult=1)]
    make_voc(tmp_path, [VocImage("abc_z2", lat=34.5, lon=-118.25, yaw="200.25",
                                 objects=objects)])
    records = read_pasadena(tmp_path)
    (cam,) = records.cameras
    assert (cam.image_id, cam.lat, cam.lon, cam.heading_deg) == ("abc_z2", 34.5, -118.25, 200.25)
    assert cam.camera == {"kind": "equirectangular", "width": PANO_W, "height": PANO_H}
    assert cam.height_m == 3.0 and Path(cam.image_path).is_file()
    first, second = records.annotations
    assert first.box == (10.5, 20.0, 30.25, 50.0) and first.instance_id == 17
    assert (first.obj_lat, first.obj_lon) == (34.1, -118.2) and not first.difficult
    assert second.instance_id == NO_INSTANCE and second.difficult
    assert math.isnan(second.obj_lat) and math.isnan(second.obj_lon)
    assert records.skipped == []


@pytest.mark.parametrize("text, expected", [("5", 5), ("-1", NO_INSTANCE), ("None", NO_INSTANCE),
                                            (None, NO_INSTANCE)])
@pytest.mark.parametrize("tag", ["ID", "target"])
def test_instance_id_from_id_or_target(tmp_path: Path, tag: str, text: str | None,
                                       expected: int) -> None:
    make_voc(tmp_path, [VocImage("a", objects=[VocObject(instance=text, id_tag=tag)])])
    assert read_pasadena(tmp_path).annotations[0].instance_id == expected


def test_yaw_in_radians_is_detected_over_the_dataset(tmp_path: Path) -> None:
    make_voc(tmp_path, [VocImage("a", yaw="1.5707963"), VocImage("b", yaw="-3.0"),
                        VocImage("c", yaw="6")])
    records = read_pasadena(tmp_path)
    headings = {c.image_id: c.heading_deg for c in records.cameras}
    assert headings["a"] == pytest.approx(90.0, abs=1e-5)
    assert headings["b"] == pytest.approx(360.0 - math.degrees(3.0))
    assert headings["c"] == pytest.approx(math.degrees(6.0))
    assert any("yaw unit: radians" in n for n in records.notes)


def test_yaw_in_degrees_when_out_of_radian_range_or_all_integers(tmp_path: Path) -> None:
    assert not yaw_is_radians([1.5, 2.0, 90.5])
    assert not yaw_is_radians([1.0, 3.0, 6.0])  # integers only: degrees
    assert yaw_is_radians([1.5, -3.1, 6.28])
    make_voc(tmp_path, [VocImage("a", yaw="1.5"), VocImage("b", yaw="359.75")])
    records = read_pasadena(tmp_path)
    assert sorted(c.heading_deg for c in records.cameras) == [1.5, 359.75]
    assert any("yaw unit: degrees" in n for n in records.notes)


def test_size_comes_from_the_image_whether_or_not_xml_swaps_it(tmp_path: Path) -> None:
    # A box reaching x=120 fits the real 128-px width though the swapped <size> says 64.
    wide = [VocObject(box=(100, 10, 120, 40))]
    make_voc(tmp_path, [VocImage("swapped", size=(PANO_H, PANO_W), objects=wide),
                        VocImage("plain", size=(PANO_W, PANO_H), objects=wide)])
    records = read_pasadena(tmp_path)
    assert all((c.width, c.height) == (PANO_W, PANO_H) for c in records.cameras)
    assert len(records.annotations) == 2 and records.skipped == []
    assert any("swapped in 1 of 2" in n for n in records.notes)


def test_split_files_match_ids_with_or_without_z2(tmp_path: Path) -> None:
    images = [VocImage(f"p{i}_z2") for i in range(5)] + [VocImage("q0"), VocImage("q1")]
    splits = {"train": ["p0", "p1_z2", "p2", "p3", "p4"], "test": ["q0_z2", "q1"]}
    records = read_pasadena(make_voc(tmp_path, images, splits))
    split_of = {c.image_id: c.split for c in records.cameras}
    assert split_of == {**{f"p{i}_z2": "train" for i in range(5)}, "q0": "test", "q1": "test"}
    scenes = {s.scene_id: (s.image_ids, s.split) for s in records.scenes}
    assert scenes["train-00000"] == (["p0_z2", "p1_z2", "p2_z2", "p3_z2"], "train")
    assert scenes["train-00001"] == (["p4_z2"], "train")  # the last scene may be shorter
    assert scenes["test-00000"] == (["q0", "q1"], "test")
    assert zoom_key("abc_z2.jpg") == zoom_key("abc") == "abc"


def test_pickled_scenes_take_precedence(tmp_path: Path) -> None:
    images = [VocImage(f"p{i}_z2") for i in range(8)]
    make_voc(tmp_path, images, {"train": [f"p{i}" for i in range(8)]})
    groups = [["p0", "p2", "p4", "p6"], ("p1_z2", "p3", "p5", "p7")]
    (tmp_path / "ImageSets" / "train_scenes.pkl").write_bytes(pickle.dumps(groups, protocol=2))
    records = read_pasadena(tmp_path)
    assert [s.image_ids for s in records.scenes] == [
        ["p0_z2", "p2_z2", "p4_z2", "p6_z2"], ["p1_z2", "p3_z2", "p5_z2", "p7_z2"]]
    assert all(s.split == "train" for s in records.scenes)


def test_pickle_by_split_dict(tmp_path: Path) -> None:
    make_voc(tmp_path, [VocImage(f"p{i}") for i in range(4)])
    (tmp_path / "scenes.pkl").write_bytes(pickle.dumps({"val": [["p0", "p1"], ["p2", "p3"]]}))
    records = read_pasadena(tmp_path)
    assert [(s.image_ids, s.split) for s in records.scenes] == [(["p0", "p1"], "val"),
                                                                (["p2", "p3"], "val")]
    assert {c.split for c in records.cameras} == {"val"}


class _Exploit:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_restricted_unpickler_refuses_code(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(pickle.UnpicklingError, match="refused global"):
        safe_unpickle(pickle.dumps([_Exploit()]))
    assert not (tmp_path / "pwned").exists()
    assert safe_unpickle(pickle.dumps([("a", "b")], protocol=0)) == [("a", "b")]
    make_voc(tmp_path / "ds", [VocImage("p0")])
    (tmp_path / "ds" / "evil.pkl").write_bytes(pickle.dumps([_Exploit()]))
    records = read_pasadena(tmp_path / "ds")
    assert _categories(records) == ["bad scene pickle"]
    assert not (tmp_path / "pwned").exists()
    with pytest.raises(DataError, match="evil.pkl"):
        read_pasadena(tmp_path / "ds", strict=True)


def _bad_cases(tmp_path: Path) -> dict[str, Path]:
    """One folder per malformed input, each next to a good image."""
    cases = {
        "XML does not parse": [VocImage("bad")],
        "box outside image": [VocImage("bad", objects=[VocObject(box=(100, 10, 140, 30))])],
        "zero-area box": [VocImage("bad", objects=[VocObject(box=(20, 10, 20, 30))])],
        "image without pose": [VocImage("bad", yaw=None)],
        "not an image": [VocImage("bad", write_image=False)],
        "image file missing": [VocImage("bad", write_image=False)],
    }
    roots = {}
    for reason, images in cases.items():
        root = make_voc(tmp_path / reason.replace(" ", "_"), [VocImage("good"), *images])
        if reason == "XML does not parse":
            (root / "Annotations" / "bad.xml").write_text("<annotation><yaw>1</annotation>")
        if reason == "not an image":
            (root / "Images" / "bad.jpg").write_text("this is text, not a JPEG")
        roots[reason] = root
    return roots


def test_each_bad_input_is_skipped_and_counted_or_stops_in_strict_mode(tmp_path: Path) -> None:
    for reason, root in _bad_cases(tmp_path).items():
        records = read_pasadena(root)
        assert _categories(records) == [reason], reason
        assert "good" in {c.image_id for c in records.cameras}
        with pytest.raises(DataError) as err:
            read_pasadena(root, strict=True)
        assert re.search(r"bad\.(xml|jpg)", str(err.value)) and reason in str(err.value)


def test_not_a_pasadena_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="Annotations"):
        read_pasadena(tmp_path)
