"""Files on which a parser raised past the reader and stopped the run.

Each crafted file is skipped and counted (or, where the value is optional, ignored) and
the rest of the dataset is prepared; --strict stops with one line naming the file.
"""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path

from dataset_fixtures import coco_doc
from hostile_fixtures import (
    VocImage,
    assert_one_line,
    gps_exif,
    make_coco,
    make_voc,
    photo,
    png_chunk,
    snapshot,
)

from geograph_cli.data.exif import read_image_pose
from geograph_cli.data.index import PreparedDataset


def test_png_ztxt_chunk_over_1mb(tmp_path, cli) -> None:
    src = tmp_path / "photos"
    photo(src / "a.jpg")
    png = photo(src / "b.png")
    data = png.read_bytes()
    ztxt = png_chunk(b"zTXt", b"Comment\x00\x00" + zlib.compress(b"x" * (2 * 2**20)))
    png.write_bytes(data[:33] + ztxt + data[33:])  # after IHDR
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", tmp_path / "data", "--format", "folder")
    assert res.code == 0, res.stderr
    assert "skipped: corrupt metadata" in res.stdout and "b.png" in res.stderr
    assert list(PreparedDataset.open(tmp_path / "data").cameras) == ["a"]
    assert snapshot(tmp_path, exclude=tmp_path / "data") == before
    res = cli("prepare", src, "--out", tmp_path / "strict", "--format", "folder", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "b.png", "corrupt metadata")


def test_mapillary_json_deep_or_with_huge_number_is_ignored(tmp_path, cli) -> None:
    src = tmp_path / "photos"
    photo(src / "deep.jpg", gps_exif(heading=None, description="[" * 30_000))
    huge = '{"MAPCompassHeading": {"TrueHeading": 1' + "0" * 400 + "}}"
    photo(src / "huge.jpg", gps_exif(heading=None, description=huge))
    for name in ("deep.jpg", "huge.jpg"):  # a position, and no usable heading
        camera = read_image_pose(src / name)
        assert math.isnan(camera.heading_deg) and camera.heading_ref == "unknown"
    res = cli("prepare", src, "--out", tmp_path / "data", "--format", "folder")
    assert res.code == 0 and "Traceback" not in res.stderr
    assert sorted(PreparedDataset.open(tmp_path / "data").cameras) == ["deep", "huge"]


def test_voc_xml_with_unknown_encoding(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1")])
    xml = (src / "Annotations" / "p1.xml").read_text()
    (src / "Annotations" / "p1.xml").write_text(
        '<?xml version="1.0" encoding="nosuchx"?>\n' + xml)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: XML does not parse" in res.stdout and "p1.xml" in res.stderr
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1
    assert_one_line(res.stderr, "p1.xml", "XML does not parse", "nosuchx")


def test_voc_instance_ids_inf_and_1e30(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1"), VocImage("p2")])
    for name, value in (("p1", "inf"), ("p2", "1e30")):
        xml = (src / "Annotations" / f"{name}.xml").read_text()
        (src / "Annotations" / f"{name}.xml").write_text(xml.replace("<ID>7</ID>",
                                                                     f"<ID>{value}</ID>"))
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: bad instance id" in res.stdout
    assert "p1.xml#object0" in res.stderr and "p2.xml#object0" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert sorted(ds.cameras) == ["p0", "p1", "p2"]  # the images stay, their boxes go
    assert [a.instance_id for a in ds.annotations["p0"]] == [7]
    assert ds.annotations["p1"] == [] and ds.annotations["p2"] == []
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1
    assert_one_line(res.stderr, "p1.xml", "bad instance id", "inf")


def _coco_src(tmp_path: Path, name: str, text: str | None = None,
              edit=None) -> Path:
    doc = coco_doc(2)
    src = make_coco(tmp_path / name, doc)
    if edit is not None:
        edit(doc)
    (src / "annotations" / "extra.json").write_text(text if text is not None
                                                    else json.dumps(doc))
    return src


def _rename(doc) -> None:  # the second json names other files (the same images, copied)
    for image in doc["images"]:
        image["file_name"] = "b" + image["file_name"]


def test_coco_json_nested_deeply(tmp_path, cli) -> None:
    src = _coco_src(tmp_path, "deep", text="[" * 100_000 + "]" * 100_000)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: JSON does not parse" in res.stdout and "extra.json" in res.stderr
    assert "RecursionError" in res.stderr
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "extra.json", "JSON does not parse")


def test_coco_json_with_a_5000_digit_integer(tmp_path, cli) -> None:
    doc = coco_doc(2)
    text = json.dumps(doc).replace('"width": 160', '"width": 1' + "0" * 5000, 1)
    src = _coco_src(tmp_path, "digits", text=text)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: JSON does not parse" in res.stdout and "extra.json" in res.stderr


def test_coco_400_digit_pano_lat_and_list_valued_id(tmp_path, cli) -> None:
    def edit(doc) -> None:
        _rename(doc)
        doc["images"][0]["pano_lat"] = int("1" * 400)
        doc["images"][1]["id"] = [1, 2]
        doc["annotations"][0]["image_id"] = [[1]]
        doc["annotations"][1]["category_id"] = {"a": 1}

    src = _coco_src(tmp_path, "values", edit=edit)
    for image in ("bf000001.jpg", "bf000002.jpg"):
        (src / "images" / image).write_bytes((src / "images" / image[1:]).read_bytes())
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: image without pose" in res.stdout  # the 400-digit latitude
    assert "skipped: bad image entry" in res.stdout  # the list-valued id
    assert "extra.json#image[1, 2]" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert sorted(ds.cameras) == ["f000001", "f000002"]
    assert snapshot(tmp_path, exclude=tmp_path / "data") == before
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1
    assert_one_line(res.stderr, "extra.json")
