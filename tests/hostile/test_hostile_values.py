"""Values out of range are refused where they are read."""

from __future__ import annotations

import json

from dataset_fixtures import coco_doc
from hostile_fixtures import VocImage, assert_one_line, make_coco, make_voc, snapshot

from geograph_cli.data.index import PreparedDataset


def test_coco_position_out_of_range(tmp_path, cli) -> None:
    doc = coco_doc(3)
    doc["images"][1]["pano_lat"], doc["images"][1]["pano_lng"] = 1000, -5000
    doc["annotations"][2]["obj_lat"] = 95.0
    src = make_coco(tmp_path / "src", doc)
    before = snapshot(tmp_path)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: bad pose" in res.stdout and "instances.json#image2" in res.stderr
    assert "skipped: bad location" in res.stdout and "instances.json#annotation3" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert sorted(ds.cameras) == ["f000001", "f000003"] and ds.annotations["f000003"] == []
    assert snapshot(tmp_path, exclude=tmp_path / "data") == before
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "instances.json#image2", "bad pose", "1000", "-5000")


def test_coco_negative_camera_height(tmp_path, cli) -> None:
    doc = coco_doc(3)
    doc["images"][0]["camera_height_m"] = -2.5
    doc["images"][1]["camera_height_m"] = "high"
    doc["images"][2]["camera_height_m"] = 2.2
    src = make_coco(tmp_path / "src", doc)
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    assert "skipped: bad pose" in res.stdout and "camera_height_m -2.5" in res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert list(ds.cameras) == ["f000003"] and ds.cameras["f000003"].height_m == 2.2


def test_pasadena_longitude_above_180_is_wrapped(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1", lon=-118.1445 + 360.0)])
    xml = (src / "Annotations" / "p1.xml").read_text()
    (src / "Annotations" / "p1.xml").write_text(
        xml.replace("34.1479,-118.1446", "34.1479,241.8554"))
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert res.code == 0, res.stderr
    ds = PreparedDataset.open(tmp_path / "data")
    assert abs(ds.cameras["p1"].lon - -118.1445) < 1e-6  # EPSG:4326 longitudes only
    assert abs(ds.annotations["p1"][0].obj_lon - -118.1446) < 1e-6
    assert all(-180 <= c.lon <= 180 for c in ds.cameras.values())
    # beyond 360 is an error, skipped and counted
    (src / "Annotations" / "p1.xml").write_text(xml.replace(
        f"{-118.1445 + 360.0:.8f}", "400.0"))
    res = cli("prepare", src, "--out", tmp_path / "data2")
    assert res.code == 0 and "skipped: image without pose" in res.stdout
    assert json.loads(json.dumps(list(PreparedDataset.open(tmp_path / "data2").cameras))) == ["p0"]


def test_damaged_index_is_one_line(tmp_path, cli) -> None:
    import pyogrio

    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1")])
    assert cli("prepare", src, "--out", tmp_path / "data").code == 0
    index = tmp_path / "data" / "index.gpkg"
    cameras = pyogrio.read_dataframe(index, layer="cameras")
    cameras.loc[0, "camera"] = "{not json"
    pyogrio.write_dataframe(cameras, index, layer="cameras", driver="GPKG")
    res = cli("group", tmp_path / "data")
    assert res.code == 1
    assert_one_line(res.stderr, "index.gpkg", "damaged index")
