"""The prepared index: write -> open gives the same records; QGIS/geopandas can read it."""

from __future__ import annotations

import math
from pathlib import Path

import geopandas as gpd
import pyogrio
import pytest

from geograph_cli.data.index import INDEX_NAME, PreparedDataset, write_index
from geograph_cli.data.records import (
    NO_INSTANCE,
    AnnotationRecord,
    CameraRecord,
    DatasetRecords,
    SceneRecord,
)
from geograph_cli.errors import DataError


def _records() -> DatasetRecords:
    cams = [
        CameraRecord("a_z2", "images/a_z2.jpg", 34.14781234, -118.14451234, 123.456,
                     {"kind": "equirectangular", "width": 1664, "height": 832}, 3.0, "train",
                     "true", "pasadena"),
        CameraRecord("b", "/abs/b.jpg", 34.1479, -118.1446, 0.0,
                     {"kind": "pinhole", "width": 1280, "height": 720, "hfov_deg": 90.0}, 1.4,
                     "test", "magnetic", "folder"),
        CameraRecord("c", "c.jpg", 34.148, -118.1447, 359.9,
                     {"kind": "equirectangular", "width": 128, "height": 64}),
    ]
    anns = [
        AnnotationRecord("a_z2", (10.5, 20.25, 30.0, 40.0), "tree", 17, False, 34.1479, -118.1445),
        AnnotationRecord("a_z2", (1.0, 2.0, 3.0, 4.0), "tree", NO_INSTANCE, True),
        AnnotationRecord("b", (100.0, 200.0, 300.0, 400.0), "sign", 3, False, 34.15, -118.15),
    ]
    scenes = [SceneRecord("train-00000", ["a_z2", "c"], "train", "dataset"),
              SceneRecord("g-b", ["b"], "test", "group")]
    return DatasetRecords(cameras=cams, annotations=anns, scenes=scenes)


def _same_annotation(a: AnnotationRecord, b: AnnotationRecord) -> bool:
    def pos(x: AnnotationRecord):
        return tuple("nan" if math.isnan(v) else v for v in (x.obj_lat, x.obj_lon))

    return (a.image_id, a.box, a.class_name, a.instance_id, a.difficult, pos(a)) == (
        b.image_id, b.box, b.class_name, b.instance_id, b.difficult, pos(b))


def test_write_then_open_gives_identical_records(tmp_path: Path) -> None:
    records = _records()
    path = write_index(records, tmp_path, ["sign", "tree"])
    assert path == tmp_path / INDEX_NAME
    assert [p.name for p in tmp_path.iterdir()] == [INDEX_NAME]  # no temp file left
    ds = PreparedDataset.open(tmp_path)
    assert ds.classes == ["sign", "tree"]
    assert list(ds.cameras.values()) == records.cameras
    assert ds.scenes == records.scenes
    assert sum(len(v) for v in ds.annotations.values()) == len(records.annotations)
    assert ds.annotations["c"] == []  # every camera has a list
    read_back = [a for i in ("a_z2", "b") for a in ds.annotations[i]]
    assert all(_same_annotation(x, y) for x, y in zip(read_back, records.annotations,
                                                      strict=True))
    assert ds.image_path("a_z2") == (tmp_path / "images" / "a_z2.jpg").resolve()
    assert ds.image_path("b") == Path("/abs/b.jpg")
    assert [s.scene_id for s in ds.scenes_in("train")] == ["train-00000"]
    assert len(ds.scenes_in(None)) == 2


def test_layers_open_in_geopandas_with_wgs84(tmp_path: Path) -> None:
    path = write_index(_records(), tmp_path, ["sign", "tree"])
    cams = gpd.read_file(path, layer="cameras")
    assert cams.crs.to_epsg() == 4326 and list(cams.geom_type) == ["Point"] * 3
    assert cams.geometry.iloc[0].x == -118.14451234 and cams.geometry.iloc[0].y == 34.14781234
    anns = gpd.read_file(path, layer="annotations")
    assert anns.crs.to_epsg() == 4326 and anns.geometry.isna().tolist() == [False, True, False]
    scenes = gpd.read_file(path, layer="scenes")
    assert scenes.crs.to_epsg() == 4326
    assert len(scenes.geometry.iloc[0].geoms) == 2
    layers = dict(pyogrio.list_layers(path))
    assert layers["meta"] is None  # an attribute table


def test_empty_records_round_trip(tmp_path: Path) -> None:
    cam = _records().cameras[0]
    write_index(DatasetRecords(cameras=[cam]), tmp_path, [])
    ds = PreparedDataset.open(tmp_path)
    assert list(ds.cameras.values()) == [cam] and ds.scenes == [] and ds.classes == []


def test_replace_scenes_keeps_other_sources_and_rewrites_atomically(tmp_path: Path) -> None:
    write_index(_records(), tmp_path, ["sign", "tree"])
    ds = PreparedDataset.open(tmp_path)
    ds.replace_scenes([SceneRecord("g-c", ["c", "a_z2"], "", "whatever")], source="group")
    again = PreparedDataset.open(tmp_path)
    assert [(s.scene_id, s.source) for s in again.scenes] == [("train-00000", "dataset"),
                                                              ("g-c", "group")]
    assert [p.name for p in tmp_path.iterdir()] == [INDEX_NAME]
    with pytest.raises(DataError, match="unknown image"):
        again.replace_scenes([SceneRecord("g-x", ["nope"])], source="group")


def test_missing_or_foreign_index_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not a prepared dataset"):
        PreparedDataset.open(tmp_path)
    write_index(_records(), tmp_path, [], extra_meta={"format_version": "99"})
    with pytest.raises(DataError, match="version 99"):
        PreparedDataset.open(tmp_path)
    (tmp_path / INDEX_NAME).write_text("not a geopackage")
    with pytest.raises(DataError, match="GeoPackage"):
        PreparedDataset.open(tmp_path)
