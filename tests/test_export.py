"""Vector export: every layer round-trips through GeoPackage and GeoJSON, writes are atomic."""

from __future__ import annotations

from pathlib import Path

import geopandas as gpd
import numpy as np
import pyogrio
import pytest

from geograph_cli.errors import RunError, UsageError
from geograph_cli.export import (
    cameras_layer,
    detections_layer,
    objects_layer,
    rays_layer,
    vector,
    write_layers,
)

LAT = np.array([51.5100, 51.5101, 51.5102])
LON = np.array([-0.1360, -0.1361, -0.1362])


def standard_layers() -> dict[str, gpd.GeoDataFrame]:
    return {
        "objects": objects_layer(LAT, LON, score=[0.9, 0.8, 0.7], n_views=[3, 2, 1],
                                 uncertainty_m=[0.5, 1.2, np.inf], class_name="tree"),
        "detections": detections_layer(["a.jpg", "b.jpg"], [[1, 2, 3, 4], [5, 6, 7, 8]],
                                       [0.95, 0.6], [0, -1], LAT[:2], LON[:2]),
        "cameras": cameras_layer(LAT[:2] - 1e-4, LON[:2], [10.0, 200.0], ["a.jpg", "b.jpg"]),
        "rays": rays_layer(LAT[:2] - 1e-4, LON[:2], LAT[:2], LON[:2], [0, 0]),
    }


def leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_gpkg_holds_every_layer_with_schema_and_crs(tmp_path: Path) -> None:
    target = tmp_path / "map.gpkg"
    written = write_layers(target, standard_layers())
    assert written == [target]
    names = [row[0] for row in pyogrio.list_layers(target)]
    assert sorted(names) == ["cameras", "detections", "objects", "rays"]
    objects = gpd.read_file(target, layer="objects")
    assert objects.crs.to_epsg() == 4326
    assert list(objects.columns) == ["id", "class", "score", "n_views", "uncertainty_m",
                                     "geometry"]
    assert objects["n_views"].tolist() == [3, 2, 1]
    assert objects["class"].tolist() == ["tree"] * 3
    assert np.isnan(objects["uncertainty_m"].iloc[2])  # infinite -> missing
    np.testing.assert_allclose(objects.geometry.y, LAT)
    np.testing.assert_allclose(objects.geometry.x, LON)
    dets = gpd.read_file(target, layer="detections")
    assert dets[["xmin", "ymin", "xmax", "ymax"]].to_numpy().tolist() == [[1, 2, 3, 4],
                                                                       [5, 6, 7, 8]]
    assert dets["object_id"].tolist() == [0, -1]
    cams = gpd.read_file(target, layer="cameras")
    assert cams["heading"].tolist() == [10.0, 200.0]
    rays = gpd.read_file(target, layer="rays")
    assert rays.geom_type.tolist() == ["LineString", "LineString"]
    np.testing.assert_allclose(np.asarray(rays.geometry.iloc[0].coords),
                               [[LON[0], LAT[0] - 1e-4], [LON[0], LAT[0]]])
    assert leftovers(tmp_path, {"map.gpkg"}) == []


def test_geojson_writes_the_objects_layer_or_one_file_per_layer(tmp_path: Path) -> None:
    single = write_layers(tmp_path / "map.geojson", standard_layers())
    assert single == [tmp_path / "map.geojson"]
    back = gpd.read_file(single[0])
    assert len(back) == 3 and "n_views" in back.columns
    assert back.crs.to_epsg() == 4326
    many = write_layers(tmp_path / "all.geojson", standard_layers(), all_layers=True)
    assert [p.name for p in many] == ["all.cameras.geojson", "all.detections.geojson",
                                      "all.objects.geojson", "all.rays.geojson"]
    assert len(gpd.read_file(tmp_path / "all.rays.geojson")) == 2
    assert not (tmp_path / "all.geojson").exists()


def test_first_layer_is_written_when_there_is_no_objects_layer(tmp_path: Path) -> None:
    layers = standard_layers()
    write_layers(tmp_path / "c.geojson", {"cameras": layers["cameras"], "rays": layers["rays"]})
    assert "heading" in gpd.read_file(tmp_path / "c.geojson").columns


def test_empty_layers_round_trip(tmp_path: Path) -> None:
    empty = np.zeros(0)
    layers = {"objects": objects_layer(empty, empty, empty, empty, empty),
              "rays": rays_layer(empty, empty, empty, empty, empty)}
    write_layers(tmp_path / "e.gpkg", layers)
    back = gpd.read_file(tmp_path / "e.gpkg", layer="objects")
    assert len(back) == 0 and "uncertainty_m" in back.columns


def test_reprojects_to_wgs84(tmp_path: Path) -> None:
    layer = objects_layer(LAT, LON, [1, 1, 1], [2, 2, 2], [1, 1, 1]).to_crs("EPSG:3857")
    write_layers(tmp_path / "r.gpkg", {"objects": layer})
    back = gpd.read_file(tmp_path / "r.gpkg")
    assert back.crs.to_epsg() == 4326
    np.testing.assert_allclose(back.geometry.y, LAT, atol=1e-9)


def test_existing_file_is_refused_unless_overwrite(tmp_path: Path) -> None:
    target = tmp_path / "map.gpkg"
    write_layers(target, standard_layers())
    with pytest.raises(UsageError, match="exists"):
        write_layers(target, standard_layers())
    only_objects = {"objects": standard_layers()["objects"]}
    write_layers(target, only_objects, overwrite=True)
    # Overwrite replaces the whole file: no stale layers from the first write.
    assert [row[0] for row in pyogrio.list_layers(target)] == ["objects"]
    write_layers(tmp_path / "m.geojson", standard_layers(), all_layers=True)
    with pytest.raises(UsageError, match="m.rays.geojson exists"):
        write_layers(tmp_path / "m.geojson", {"rays": standard_layers()["rays"]},
                     all_layers=True)


def test_bad_targets_are_usage_errors(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="unsupported map format"):
        write_layers(tmp_path / "map.shp", standard_layers())
    (tmp_path / "dir.gpkg").mkdir()
    with pytest.raises(UsageError, match="folder"):
        write_layers(tmp_path / "dir.gpkg", standard_layers(), overwrite=True)


def test_failure_mid_write_leaves_nothing_and_keeps_the_old_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "map.gpkg"
    write_layers(target, {"objects": standard_layers()["objects"]})
    before = target.read_bytes()
    real_to_file = gpd.GeoDataFrame.to_file
    calls = {"n": 0}

    def failing_to_file(self, filename, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        return real_to_file(self, filename, *args, **kwargs)

    monkeypatch.setattr(gpd.GeoDataFrame, "to_file", failing_to_file)
    with pytest.raises(RunError, match="disk full"):
        write_layers(target, standard_layers(), overwrite=True)
    assert target.read_bytes() == before
    assert leftovers(tmp_path, {"map.gpkg"}) == []
    calls["n"] = 0
    with pytest.raises(RunError):
        write_layers(tmp_path / "new.geojson", standard_layers(), all_layers=True)
    assert leftovers(tmp_path, {"map.gpkg"}) == []


def test_column_length_mismatch_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="score"):
        objects_layer(LAT, LON, score=[1.0], n_views=[1, 1, 1], uncertainty_m=[0, 0, 0])
    with pytest.raises(ValueError, match="boxes"):
        detections_layer(["a"], np.zeros((2, 4)), [1.0], [0], LAT[:1], LON[:1])
    assert vector.layer_paths(Path("x.GPKG"), ["a", "b"]) == {"a": Path("x.GPKG"),
                                                              "b": Path("x.GPKG")}


@pytest.mark.parametrize("suffix", [".gpkg", ".geojson", ".fgb", ".csv", ".kml"])
def test_every_format_round_trips_every_layer(tmp_path: Path, suffix: str) -> None:
    layers = standard_layers()
    written = write_layers(tmp_path / f"map{suffix}", layers, all_layers=True)
    assert len(written) == (1 if suffix == ".gpkg" else 4)
    for name, layer in layers.items():
        path = (tmp_path / f"map{suffix}" if suffix == ".gpkg"
                else tmp_path / f"map.{name}{suffix}")
        back = vector.read_layer(path, name)
        assert back.crs.to_epsg() == 4326
        assert len(back) == len(layer)
        # Same columns (KML and CSV read back in their own order), same values.
        assert set(back.columns) == set(layer.columns), name
        for column in layer.columns:
            if column == layer.geometry.name:
                continue
            want, got = layer[column].to_numpy(), back[column].to_numpy()
            if want.dtype.kind in "fiu":
                np.testing.assert_allclose(got.astype(float), want.astype(float),
                                           err_msg=f"{name}.{column}")
            else:
                assert [str(v) for v in got] == [str(v) for v in want], f"{name}.{column}"
        for a, b in zip(layer.geometry, back.geometry, strict=True):
            assert a.geom_type == b.geom_type
            np.testing.assert_allclose(np.asarray(b.coords), np.asarray(a.coords), atol=1e-9)
    assert not list(tmp_path.glob(".*tmp"))


def test_single_layer_formats_take_the_objects_layer(tmp_path: Path) -> None:
    for suffix in (".fgb", ".csv", ".kml"):
        assert write_layers(tmp_path / f"m{suffix}", standard_layers()) == [
            tmp_path / f"m{suffix}"]
        assert vector.read_layer(tmp_path / f"m{suffix}")["score"].tolist() == [0.9, 0.8, 0.7]
    head = (tmp_path / "m.csv").read_text().splitlines()[0]
    assert head.split(",")[:4] == ["lat", "lon", "id", "class"]


def test_unknown_suffix_lists_the_supported_ones(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"\.gpkg, \.geojson, \.fgb, \.csv, \.kml"):
        write_layers(tmp_path / "map.shp", standard_layers())
    with pytest.raises(UsageError, match=r"\(none\)"):
        vector.layer_paths(tmp_path / "map", ["objects"])


def test_gpkg_attribute_tables_are_written_beside_the_layers(tmp_path: Path) -> None:
    import pandas as pd

    meta = pd.DataFrame({"key": ["a"], "value": ["1"]})
    write_layers(tmp_path / "m.gpkg", standard_layers(), tables={"meta": meta})
    assert "meta" in [row[0] for row in pyogrio.list_layers(tmp_path / "m.gpkg")]
    assert pyogrio.read_dataframe(tmp_path / "m.gpkg", layer="meta")["value"].tolist() == ["1"]
    write_layers(tmp_path / "m.geojson", standard_layers(), tables={"meta": meta})
    # A single-layer format has no place for tables: they are left out, nothing else written.
    assert sorted(p.name for p in tmp_path.glob("m.*")) == ["m.geojson", "m.gpkg"]


def test_unreadable_map_file_is_a_data_error(tmp_path: Path) -> None:
    from geograph_cli.errors import DataError

    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(DataError, match="bad.csv: a map CSV needs lat and lon"):
        vector.read_layer(tmp_path / "bad.csv")
    (tmp_path / "bad.fgb").write_bytes(b"not a flatgeobuf")
    with pytest.raises(DataError, match="bad.fgb: cannot read"):
        vector.read_layer(tmp_path / "bad.fgb")
