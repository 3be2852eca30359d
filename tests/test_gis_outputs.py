"""Map outputs as GIS tools read them: KML names and score styles, CSV with WKT geometry and
a .csvt, empty layers typed as points, GeoPackage column descriptions, the objects as
GeoJSON on stdout, and -q printing nothing."""

from __future__ import annotations

import contextlib
import io
import json
import sqlite3
import xml.etree.ElementTree as ET
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
import shapely
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.export.qgis import SCORE_COLOURS, graduated_qml, score_bin
from geograph_cli.export.vector import (
    COLUMN_DESCRIPTIONS,
    LAYER_COLUMNS,
    objects_layer,
    read_layer,
    write_layers,
)

LOW = ["--score-thr", "0.005", "--workers", "0"]
LAYERS = ("objects", "detections", "cameras", "rays")
KML = "{http://www.opengis.net/kml/2.2}"
CSV_OPEN = {"GEOM_POSSIBLE_NAMES": "geometry", "KEEP_GEOM_COLUMNS": "NO"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic city of 6 panoramas at 256x128, a random model beside it."""
    root = tmp_path_factory.mktemp("city")
    data = synth_data(root, cameras=6, width=256, height=128, seed=5)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return data


def _map(city: Path, *args: str | Path) -> tuple[int, str, str]:
    """geograph map of the city with args: (exit code, stdout, stderr)."""
    from geograph_cli.cli.main import run

    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            run(["map", str(city), "--model", str(city.parent / "random.pt"), *map(str, args),
                 *LOW])
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def quiet_gpkg(city: Path, tmp_path_factory: pytest.TempPathFactory
               ) -> tuple[Path, str, str]:
    """A map written to a GeoPackage under -q: (the file, stdout, stderr)."""
    out = tmp_path_factory.mktemp("gpkg") / "trees.gpkg"
    code, stdout, stderr = _map(city, "-q", "--out", out)
    assert code == 0, stderr
    return out, stdout, stderr


@pytest.fixture(scope="module")
def kml_map(city: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every layer of a map as KML: the folder holding trees.<layer>.kml."""
    folder = tmp_path_factory.mktemp("kml")
    code, _, stderr = _map(city, "--out", folder / "trees.kml", "--all-layers")
    assert code == 0, stderr
    return folder


@pytest.fixture(scope="module")
def csv_map(city: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every layer of a map as CSV: the folder holding trees.<layer>.csv and .csvt."""
    folder = tmp_path_factory.mktemp("csv")
    code, _, stderr = _map(city, "--out", folder / "trees.csv", "--all-layers")
    assert code == 0, stderr
    return folder


def _simple_data(placemark: ET.Element) -> dict[str, str]:
    return {d.get("name"): d.text or "" for d in placemark.iter(f"{KML}SimpleData")}


def _kml_colour(rgb: tuple[int, int, int]) -> str:
    return f"ff{rgb[2]:02x}{rgb[1]:02x}{rgb[0]:02x}"


# --- KML ---------------------------------------------------------------------------------

def test_score_bins_match_the_qgis_graduated_ranges() -> None:
    ranges = ET.fromstring(graduated_qml().split("\n", 1)[1]).find("renderer-v2/ranges")
    bounds = [(float(r.get("lower")), float(r.get("upper"))) for r in ranges]
    values = np.array([0.0, 0.1, 0.2, 0.2000001, 0.4, 0.55, 0.8, 0.81, 1.0])
    # QGIS draws a value with the first range that holds it.
    want = [next(i for i, (lo, hi) in enumerate(bounds) if lo <= v <= hi) for v in values]
    assert score_bin(values).tolist() == want
    assert score_bin([-0.5, 1.5, np.nan]).tolist() == [0, 4, -1]


def test_kml_objects_are_named_by_class_and_id_and_styled_by_score(kml_map: Path) -> None:
    root = ET.parse(kml_map / "trees.objects.kml").getroot()
    styles = {s.get("id"): s for s in root.iter(f"{KML}Style")}
    for i, rgb in enumerate(SCORE_COLOURS):
        assert styles[f"score{i}"].find(f"{KML}IconStyle/{KML}color").text == _kml_colour(rgb)
    placemarks = list(root.iter(f"{KML}Placemark"))
    assert placemarks, "the map should hold objects"
    for placemark in placemarks:
        data = _simple_data(placemark)
        assert placemark.find(f"{KML}name").text == f"{data['class']} {data['id']}"
        url = placemark.find(f"{KML}styleUrl").text
        assert url == f"#score{score_bin([float(data['score'])])[0]}"
        assert url[1:] in styles
        assert placemark.find(f"{KML}Style") is None  # no inline style overriding it
        # KML's order: name, then styleUrl, then ExtendedData and the geometry.
        tags = [child.tag for child in placemark]
        assert tags.index(f"{KML}styleUrl") < tags.index(f"{KML}ExtendedData")


def test_kml_names_every_layer_and_styles_lines_grey(kml_map: Path) -> None:
    def names(layer: str) -> list[str]:
        root = ET.parse(kml_map / f"trees.{layer}.kml").getroot()
        return [p.find(f"{KML}name").text for p in root.iter(f"{KML}Placemark")]

    cameras = read_layer(kml_map / "trees.cameras.kml")
    assert names("cameras") == cameras["image"].tolist()
    rays = read_layer(kml_map / "trees.rays.kml")
    assert names("rays") == [f"{i} -> {o}" for i, o in zip(rays["image"], rays["object_id"],
                                                            strict=True)]
    detections = read_layer(kml_map / "trees.detections.kml")
    assert names("detections") == [f"tree {o}" if o >= 0 else "tree (no object)"
                                   for o in detections["object_id"]]
    root = ET.parse(kml_map / "trees.rays.kml").getroot()
    assert {p.find(f"{KML}styleUrl").text for p in root.iter(f"{KML}Placemark")} == {"#plain"}
    line = next(root.iter(f"{KML}LineStyle"))
    assert line.find(f"{KML}color").text == "a0787878"  # the QGIS style's grey


def test_kml_keeps_reading_back_to_the_map_columns(kml_map: Path, quiet_gpkg) -> None:
    want = gpd.read_file(quiet_gpkg[0], layer="objects")
    got = read_layer(kml_map / "trees.objects.kml")
    assert "Name" not in got.columns
    assert set(got.columns) == set(want.columns)
    assert got["id"].tolist() == want["id"].tolist()


# --- CSV ---------------------------------------------------------------------------------

def test_csv_point_layers_carry_wkt_geometry_beside_lat_lon(csv_map: Path) -> None:
    for layer in ("objects", "detections", "cameras"):
        path = csv_map / f"trees.{layer}.csv"
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        assert header[:2] == ["lat", "lon"] and header[-1] == "geometry"
        table = pd.read_csv(path)
        for lat, lon, wkt in zip(table["lat"], table["lon"], table["geometry"], strict=True):
            point = shapely.from_wkt(wkt)
            assert point.geom_type == "Point"
            assert (point.x, point.y) == (lon, lat)


def test_csvt_types_the_columns_so_gdal_reads_points(csv_map: Path) -> None:
    path = csv_map / "trees.objects.csv"
    types = [t.strip('"') for t in path.with_suffix(".csvt").read_text().strip().split(",")]
    header = path.read_text().splitlines()[0].split(",")
    assert len(types) == len(header)
    assert dict(zip(header, types, strict=True)) == {
        "lat": "Point(Y)", "lon": "Point(X)", "id": "Integer64", "class": "String",
        "score": "Real", "n_views": "Integer64", "uncertainty_m": "Real",
        "expected_views": "Integer64", "residual_m": "Real", "detection_score": "Real",
        "geometry": "String"}
    info = pyogrio.read_info(path)
    assert info["geometry_type"] == "Point"
    fields = dict(zip(info["fields"], info["dtypes"], strict=True))
    assert fields["id"] == "int64" and fields["score"] == "float64"
    assert fields["lat"] == "float64" and fields["lon"] == "float64"  # kept as columns
    frame = pyogrio.read_dataframe(path, **CSV_OPEN)
    mine = read_layer(path)
    assert (frame.geometry.geom_type == "Point").all() and len(frame) == len(mine) > 0
    np.testing.assert_allclose(frame.geometry.x, mine.geometry.x)
    np.testing.assert_allclose(frame.geometry.y, mine.geometry.y)
    assert frame["id"].tolist() == mine["id"].tolist()


def test_csv_rays_are_wkt_linestrings_gdal_reads(csv_map: Path) -> None:
    path = csv_map / "trees.rays.csv"
    assert path.read_text().splitlines()[0].split(",")[-1] == "geometry"
    assert path.with_suffix(".csvt").read_text().strip().split(",")[-1] == '"WKT"'
    frame = pyogrio.read_dataframe(path, **CSV_OPEN)
    mine = read_layer(path)
    assert len(frame) == len(mine) > 0
    assert (frame.geometry.geom_type == "LineString").all()
    assert shapely.equals_exact(np.asarray(frame.geometry), np.asarray(mine.geometry),
                                1e-12).all()
    assert frame["object_id"].dtype.kind == "i"


def test_csv_reads_back_to_the_map_columns(csv_map: Path, quiet_gpkg) -> None:
    for layer in LAYERS:
        want = gpd.read_file(quiet_gpkg[0], layer=layer)
        got = read_layer(csv_map / f"trees.{layer}.csv")
        assert set(got.columns) == set(want.columns), layer
        assert len(got) == len(want), layer


def test_csv_still_quotes_formula_cells_and_reads_them_back(tmp_path: Path) -> None:
    layer = objects_layer(np.array([34.1]), np.array([-118.1]), np.array([0.5]),
                          np.array([2]), np.array([1.0]), ["=HYPERLINK(1)"])
    write_layers(tmp_path / "m.csv", {"objects": layer})
    assert ",'=HYPERLINK(1)," in (tmp_path / "m.csv").read_text()
    assert read_layer(tmp_path / "m.csv")["class"].tolist() == ["=HYPERLINK(1)"]
    frame = pyogrio.read_dataframe(tmp_path / "m.csv", **CSV_OPEN)
    assert frame["class"].tolist() == ["'=HYPERLINK(1)"]  # as a spreadsheet shows it


def test_csv_sidecar_counts_as_an_existing_output(tmp_path: Path) -> None:
    from geograph_cli.errors import UsageError

    (tmp_path / "m.csvt").write_text('"String"\r\n')
    layer = objects_layer(np.array([1.0]), np.array([2.0]), np.array([0.5]), np.array([2]),
                          np.array([1.0]), ["tree"])
    with pytest.raises(UsageError, match="m.csvt exists"):
        write_layers(tmp_path / "m.csv", {"objects": layer})
    write_layers(tmp_path / "m.csv", {"objects": layer}, overwrite=True)
    assert (tmp_path / "m.csvt").read_text().startswith('"Point(Y)"')


# --- empty layers ------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".gpkg", ".fgb", ".csv", ".geojson", ".kml"])
def test_empty_objects_layer_keeps_its_point_type_and_columns(quiet_gpkg, tmp_path: Path,
                                                              suffix: str) -> None:
    empty = gpd.read_file(quiet_gpkg[0], layer="objects").iloc[:0]
    columns = [c for c in empty.columns if c != empty.geometry.name]
    path = tmp_path / f"empty{suffix}"
    write_layers(path, {"objects": empty})
    info = pyogrio.read_info(path)
    fields = list(info["fields"])
    if suffix in (".gpkg", ".fgb", ".csv"):
        assert info["geometry_type"] == "Point"
        assert [f for f in fields if f in columns] == columns
    elif suffix == ".kml":
        # GDAL reads every KML layer's geometry as Unknown; the columns are declared (the
        # placemark's own id takes "id", so ours reads as id2).
        assert {"id2", *columns[1:]} <= set(fields)
    back = read_layer(path)
    assert len(back) == 0
    # GeoJSON declares nothing without features: read_layer gives the objects layer's own
    # columns back (the map's extra ones cannot be known).
    want = list(LAYER_COLUMNS["objects"]) if suffix == ".geojson" else columns
    assert [c for c in back.columns if c != back.geometry.name] == want
    assert back["id"].dtype.kind == "i" and back["score"].dtype.kind == "f"


def test_empty_rays_layer_is_typed_as_lines(tmp_path: Path) -> None:
    from geograph_cli.export.vector import rays_layer

    none = np.zeros(0)
    rays = rays_layer(none, none, none, none, none.astype(int),
                      {"image": np.array([], dtype=object), "bearing_deg": none})
    for suffix in (".gpkg", ".fgb"):
        write_layers(tmp_path / f"r{suffix}", {"rays": rays})
        assert pyogrio.read_info(tmp_path / f"r{suffix}")["geometry_type"] == "LineString"
    write_layers(tmp_path / "r.csv", {"rays": rays})
    assert (tmp_path / "r.csv").read_text().strip() == "object_id,image,bearing_deg,geometry"


# --- GeoPackage column descriptions -------------------------------------------------------

def test_gpkg_describes_every_column_of_every_layer(quiet_gpkg) -> None:
    path = quiet_gpkg[0]
    with contextlib.closing(sqlite3.connect(path)) as db:
        table = [row[1] for row in db.execute("PRAGMA table_info(gpkg_data_columns)")]
        rows = db.execute("SELECT table_name, column_name, name, title, description, "
                          "mime_type, constraint_name FROM gpkg_data_columns").fetchall()
        extensions = db.execute("SELECT table_name, column_name, definition, scope FROM "
                                "gpkg_extensions WHERE extension_name = 'gpkg_schema'"
                                ).fetchall()
    assert table == ["table_name", "column_name", "name", "title", "description",
                     "mime_type", "constraint_name"]
    described = {(t, c): (n, title, d) for t, c, n, title, d, _, _ in rows}
    for layer in LAYERS:
        for column in pyogrio.read_info(path, layer=layer)["fields"]:
            name, title, description = described.pop((layer, column))
            assert name and title and description, (layer, column)
            if column.endswith("_m"):
                assert "metres" in description, (layer, column)
            if column.endswith("_deg") or "heading" in column or column in ("gps_lat",
                                                                               "gps_lon"):
                assert "degrees" in description, (layer, column)
    assert described == {}  # no row for a column the layers do not have
    assert sorted(extensions) == [
        ("gpkg_data_column_constraints", None,
         "http://www.geopackage.org/spec/#extension_schema", "read-write"),
        ("gpkg_data_columns", None, "http://www.geopackage.org/spec/#extension_schema",
         "read-write")]
    # The file is still a GeoPackage GDAL opens with its four layers.
    assert sorted(n for n, g in pyogrio.list_layers(path) if g is not None) == sorted(LAYERS)


def test_layers_without_descriptions_leave_gpkg_data_columns_out(tmp_path: Path) -> None:
    # The builders also make triangulate's layers, whose score is not the evidence score.
    layer = objects_layer(np.array([1.0]), np.array([2.0]), np.array([3.5]), np.array([3]),
                          np.array([1.0]))
    write_layers(tmp_path / "t.gpkg", {"objects": layer})
    with contextlib.closing(sqlite3.connect(tmp_path / "t.gpkg")) as db:
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master")}
    assert "gpkg_data_columns" not in tables


def test_descriptions_cover_every_layer_column() -> None:
    for layer, columns in LAYER_COLUMNS.items():
        assert set(columns) <= set(COLUMN_DESCRIPTIONS[layer]), layer
    names = [(layer, n) for layer, cols in COLUMN_DESCRIPTIONS.items()
             for n, _ in cols.values()]
    assert len(names) == len(set(names))  # a name is unique within its table


# --- stdout and -q -----------------------------------------------------------------------

def test_out_dash_writes_the_objects_as_geojson_on_stdout_only(cli, city: Path, quiet_gpkg,
                                                                tmp_path: Path,
                                                                monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    res = cli("map", city, "--model", city.parent / "random.pt", "-o", "-", *LOW)
    assert res.code == 0, res.stderr
    collection = json.loads(res.stdout)  # nothing else on stdout
    assert collection["type"] == "FeatureCollection"
    want = gpd.read_file(quiet_gpkg[0], layer="objects")
    assert len(collection["features"]) == len(want) > 0
    assert {f["geometry"]["type"] for f in collection["features"]} == {"Point"}
    assert sorted(collection["features"][0]["properties"]) == sorted(
        c for c in want.columns if c != want.geometry.name)
    assert "write:" in res.stderr and "stdout" in res.stderr  # messages stay on stderr
    assert "geograph map" in res.stderr  # the summary table, on stderr
    assert list(tmp_path.iterdir()) == []  # no file named '-', no partial results


@pytest.mark.parametrize("extra", [["--all-layers"], ["--viz", "pictures"], ["--resume"]])
def test_out_dash_refuses_options_that_need_files(cli, city: Path, tmp_path: Path,
                                                  monkeypatch, extra: list[str]) -> None:
    monkeypatch.chdir(tmp_path)
    res = cli("map", city, "--model", city.parent / "random.pt", "-o", "-", *extra)
    assert res.code == 2
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and extra[0] in lines[0] and "stdout" in lines[0]
    assert "Traceback" not in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_quiet_prints_nothing_on_success(quiet_gpkg) -> None:
    path, stdout, stderr = quiet_gpkg
    assert path.is_file()
    assert stdout == ""  # the summary table is a report, not data
    assert stderr == ""
