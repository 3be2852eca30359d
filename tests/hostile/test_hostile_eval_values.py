"""Values a map or a truth may hold that cannot be scored (NaN, inf, 1e308, latitudes past
the pole, text scores, polygons, tables without geometry): `eval --haversine` skips such
rows with one counted warning naming the file, or refuses in one line when nothing usable
is left; never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pytest
import shapely
from hostile_fixtures import assert_one_line

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import truth_objects
from geograph_cli.metrics.geo import match_greedy

BIG = 1e308


@pytest.fixture(scope="module")
def truth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic street of 4 cameras: the truth every map here is scored on."""
    from geograph_cli.cli.main import run

    root = tmp_path_factory.mktemp("eval-values")
    for args in (["synth", root / "world", "--cameras", "4", "--width", "128", "--height",
                  "64", "--seed", "5", "--val-fraction", "0", "--test-fraction", "0"],
                 ["prepare", root / "world", "--out", root / "data"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    return root / "data"


def _true_points(data: Path) -> list[shapely.Point]:
    found = truth_objects(PreparedDataset.open(data), None)
    return [shapely.Point(lo, la) for la, lo in zip(found.lat, found.lon, strict=True)]


def _write_map(path: Path, geometry: list, score: list, classes: list | None = None) -> Path:
    """A crafted objects layer, written by geopandas as another tool would (our own writer
    refuses such values)."""
    frame = gpd.GeoDataFrame({"score": pd.Series(score, dtype=object if any(
        isinstance(s, str) or s is None for s in score) else float),
        "class": classes or ["tree"] * len(score)}, geometry=geometry, crs="EPSG:4326")
    frame.to_file(path, layer="objects", driver="GPKG", engine="pyogrio")
    return path


def _eval(cli, map_path: Path, data: Path, tmp_path: Path):
    out = tmp_path / "scores.json"
    res = cli("eval", "--haversine", map_path, "--truth", data, "--split", "all",
              "--json", out, "--overwrite")
    figures = json.loads(out.read_text())["haversine"] if res.code == 0 else None
    return res, figures


def _at(figures: dict, metres: float) -> dict:
    return next(t for t in figures["thresholds"] if t["max_dist_m"] == metres)


def _skip_warning(stderr: str, name: str) -> str:
    assert "Traceback" not in stderr, stderr
    (line,) = [w for w in stderr.splitlines() if w.startswith("warning:") and name in w]
    return line


BAD_POINTS = {
    "nan": shapely.Point(np.nan, 34.0),
    "inf": shapely.Point(np.inf, 34.0),
    "huge latitude": shapely.Point(-118.0, BIG),
    "past the pole": shapely.Point(-118.0, 100.0),
    "longitude past 180": shapely.Point(200.0, 34.0),
}


@pytest.mark.parametrize("kind", sorted(BAD_POINTS))
def test_map_rows_at_unusable_coordinates_are_skipped_and_counted(kind, truth, tmp_path,
                                                                  cli) -> None:
    points = _true_points(truth)
    path = _write_map(tmp_path / "m.gpkg", [*points, BAD_POINTS[kind]],
                      [0.9] * len(points) + [0.99])
    res, figures = _eval(cli, path, truth, tmp_path)
    assert res.code == 0, res.stderr
    line = _skip_warning(res.stderr, "m.gpkg")
    assert f"1 of {len(points) + 1} object(s) skipped" in line
    assert ("non-finite" in line or "latitude -90..90" in line), line
    # Known answer: every true object has a prediction on it, and the bad row is no FP.
    assert figures["n_pred"] == len(points)
    assert (_at(figures, 2.0)["tp"], _at(figures, 2.0)["fp"]) == (len(points), 0)


def test_map_rows_with_text_or_missing_scores_are_skipped_by_reason(truth, tmp_path,
                                                                     cli) -> None:
    points = _true_points(truth)
    path = _write_map(tmp_path / "m.gpkg", [*points, points[0], points[1], points[2]],
                      [0.9] * len(points) + ["high", None, "=1+1"])
    res, figures = _eval(cli, path, truth, tmp_path)
    assert res.code == 0, res.stderr
    line = _skip_warning(res.stderr, "m.gpkg")
    assert "3 of" in line and "2 with a 'score' that is not a number" in line
    assert "1 with a missing or non-finite 'score'" in line
    assert _at(figures, 2.0)["tp"] == len(points) and _at(figures, 2.0)["fp"] == 0


def test_map_rows_that_are_not_points_are_skipped_by_kind(truth, tmp_path, cli) -> None:
    points = _true_points(truth)
    p = points[0]
    shapes = [shapely.Polygon([(p.x, p.y), (p.x + 1e-5, p.y), (p.x, p.y + 1e-5)]),
              shapely.LineString([(p.x, p.y), (p.x + 1e-5, p.y)])]
    path = _write_map(tmp_path / "m.gpkg", [*points, *shapes], [0.9] * (len(points) + 2))
    res, figures = _eval(cli, path, truth, tmp_path)
    assert res.code == 0, res.stderr
    line = _skip_warning(res.stderr, "m.gpkg")
    assert "1 LineString geometry, not points" in line and "1 Polygon geometry" in line
    assert figures["n_pred"] == len(points)


@pytest.mark.parametrize("kind", ["huge latitude", "nan"])
def test_a_map_with_nothing_usable_is_refused_in_one_line(kind, truth, tmp_path, cli) -> None:
    path = _write_map(tmp_path / "m.gpkg", [BAD_POINTS[kind]] * 3, [0.9] * 3)
    res, _ = _eval(cli, path, truth, tmp_path)
    assert res.code == 1
    assert_one_line(res.stderr, "m.gpkg", "no usable object", "all 3 skipped")
    assert not (tmp_path / "scores.json").exists()


def test_a_map_table_without_geometry_or_score_is_refused_in_one_line(truth, tmp_path,
                                                                      cli) -> None:
    table = tmp_path / "table.gpkg"
    pyogrio.write_dataframe(pd.DataFrame({"score": [0.5], "lat": [34.0]}), table,
                            layer="objects")
    res, _ = _eval(cli, table, truth, tmp_path)
    assert res.code == 1
    assert_one_line(res.stderr, "table.gpkg", "no geometry column")
    noscore = tmp_path / "noscore.gpkg"
    gpd.GeoDataFrame({"n_views": [2]}, geometry=[shapely.Point(-118, 34)],
                     crs="EPSG:4326").to_file(noscore, layer="objects", engine="pyogrio")
    res, _ = _eval(cli, noscore, truth, tmp_path)
    assert res.code == 1
    assert_one_line(res.stderr, "noscore.gpkg", "no 'score' column")


def test_a_csv_map_with_text_coordinates_is_refused_in_one_line(truth, tmp_path, cli) -> None:
    path = tmp_path / "m.csv"
    path.write_text("lat,lon,score,class\n34.1,-118.1,0.9,tree\nnorth,-118.1,0.8,tree\n")
    res, _ = _eval(cli, path, truth, tmp_path)
    assert res.code == 1
    assert_one_line(res.stderr, "m.csv")


def _damage_truth(data: Path, points: dict[int, shapely.Point]) -> None:
    """The prepared index with the object positions of these annotation rows replaced."""
    index = data / "index.gpkg"
    layer = pyogrio.read_dataframe(index, layer="annotations")
    for row, point in points.items():
        layer.loc[row, "geometry"] = point
    pyogrio.write_dataframe(layer, index, layer="annotations")


def test_true_positions_that_are_not_coordinates_are_skipped_and_counted(truth, tmp_path,
                                                                         cli) -> None:
    data = tmp_path / "data"
    shutil.copytree(truth, data)
    points = _true_points(truth)
    _damage_truth(data, {0: BAD_POINTS["huge latitude"], 1: BAD_POINTS["inf"]})
    path = _write_map(tmp_path / "m.gpkg", points, [0.9] * len(points))
    res, figures = _eval(cli, path, data, tmp_path)
    assert res.code == 0, res.stderr
    line = _skip_warning(res.stderr, str(data))
    assert "2 true annotation(s) skipped" in line
    assert figures["n_true"] >= 1


def test_a_truth_with_no_usable_position_is_refused_in_one_line(truth, tmp_path, cli) -> None:
    data = tmp_path / "data"
    shutil.copytree(truth, data)
    rows = len(pyogrio.read_dataframe(data / "index.gpkg", layer="annotations"))
    _damage_truth(data, dict.fromkeys(range(rows), BAD_POINTS["huge latitude"]))
    points = _true_points(truth)
    path = _write_map(tmp_path / "m.gpkg", points, [0.9] * len(points))
    res, _ = _eval(cli, path, data, tmp_path)
    assert res.code == 1
    assert_one_line(res.stderr, str(data), "no object", "known position")


def test_matching_names_degrees_out_of_range() -> None:
    with pytest.raises(ValueError, match="pred_lat holds values outside -90..90"):
        match_greedy(np.array([BIG]), np.array([0.0]), np.array([1.0]), np.array([0.0]),
                     np.array([0.0]))
    with pytest.raises(ValueError, match="true_lon holds values outside -180..180"):
        match_greedy(np.array([0.0]), np.array([0.0]), np.array([1.0]), np.array([0.0]),
                     np.array([190.0]))


# --- a seeded fuzz of the map reader ------------------------------------------------------
COORDS = [np.nan, np.inf, -np.inf, BIG, -BIG, 90.5, 180.5, -91.0, 1e-300, 0.0]
SCORES = [np.nan, np.inf, "text", None, "", "=1+1", True, BIG, -1.0, "0.7"]


def _mutant(rng: np.random.Generator, folder: Path, k: int) -> Path:
    """One mutated objects layer: bad coordinates, scores, classes, geometry kinds,
    missing columns, an empty layer or another CRS, in one of the map formats."""
    n = int(rng.integers(0, 6))
    lat = list(34.1 + rng.random(n) * 1e-3)
    lon = list(-118.1 + rng.random(n) * 1e-3)
    score: list = list(rng.random(n))
    classes: list = ["tree"] * n
    geometry: list = []
    for i in range(n):
        if rng.random() < 0.3:
            (lat if rng.random() < 0.5 else lon)[i] = COORDS[rng.integers(len(COORDS))]
        if rng.random() < 0.3:
            score[i] = SCORES[rng.integers(len(SCORES))]
        if rng.random() < 0.2:
            classes[i] = [None, 7, "", "pole"][rng.integers(4)]
        kind = rng.integers(10)
        p = (lon[i], lat[i])
        geometry.append(
            shapely.Polygon([p, (p[0] + 1e-5, p[1]), (p[0], p[1] + 1e-5)]) if kind == 0
            else shapely.LineString([p, (p[0] + 1e-5, p[1])]) if kind == 1
            else shapely.MultiPoint([p, p]) if kind == 2
            else None if kind == 3
            else shapely.Point())
        if kind > 4:
            geometry[i] = shapely.Point(*p)
    columns = {"score": pd.Series(score, dtype=object), "class": pd.Series(classes,
                                                                           dtype=object)}
    if rng.random() < 0.1:
        columns.pop("score" if rng.random() < 0.5 else "class")
    crs = ["EPSG:4326", "EPSG:4326", "EPSG:3857", None][rng.integers(4)]
    frame = gpd.GeoDataFrame(columns, geometry=gpd.GeoSeries(geometry, dtype="geometry"),
                             crs=crs)
    suffix = [".gpkg", ".geojson", ".fgb", ".csv"][rng.integers(4)]
    path = folder / f"m{k}{suffix}"
    if suffix == ".csv":
        table = pd.DataFrame({"lat": lat, "lon": lon, **columns})
        table.to_csv(path, index=False)
    else:
        frame.to_file(path, layer="objects" if suffix == ".gpkg" else None, engine="pyogrio")
    return path


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")
def test_fuzz_map_reader_gives_usable_objects_or_a_data_error(tmp_path) -> None:
    from geograph_cli.errors import DataError
    from geograph_cli.evaluation.map import TruthObjects, evaluate_map, read_map_objects

    truth = TruthObjects(np.array([34.1005]), np.array([-118.1005]), np.array([False]),
                         np.array([1]), ["tree"])
    rng = np.random.default_rng(27)
    checked = 0
    for k in range(40):
        try:
            path = _mutant(rng, tmp_path, k)
        except Exception:  # a mutant the writer itself cannot store: nothing to read
            continue
        warned: list[str] = []
        try:
            pred = read_map_objects(path, warn=warned.append)
        except DataError as exc:
            assert "\n" not in str(exc) and path.name in str(exc), exc
            continue
        assert np.all(np.isfinite(pred.lat)) and np.all(np.abs(pred.lat) <= 90), path
        assert np.all(np.isfinite(pred.lon)) and np.all(np.abs(pred.lon) <= 180), path
        assert np.all(np.isfinite(pred.score)), path
        assert len(warned) <= 1 and all(path.name in w for w in warned), warned
        try:
            evaluate_map(pred, truth, (4.0,), 4.0,
                         any_class=pred.class_name is None or k % 2 == 0)
        except DataError as exc:  # classes that share none of the truth's, or empty cells
            assert "class" in str(exc), exc
        checked += 1
    assert checked >= 10
