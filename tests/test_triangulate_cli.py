"""``geograph triangulate``: real Regent Street bearings, synthetic CSVs and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pyogrio
import pytest

from geograph_cli.bearings.readers import read_bearings_csv, read_points_csv
from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame

LIGHTS = Path("streetview_objectmapping") / "Sample dataset" / "Traffic lights 50"

# Measured with the defaults (see the report): F1 at 4 m 0.571, at 8 m 0.681, with the
# upstream depth conversion (--depth-scale 1.56) 0.611 and 0.800. The floors leave a margin.
F1_FLOOR_4M = 0.52
F1_FLOOR_8M = 0.63


def write_synthetic(folder: Path) -> tuple[Path, Path]:
    """Bearings from 6 cameras to 4 objects (exact), and the truth CSV (lon first)."""
    frame = LocalFrame(51.5, -0.14)
    cams = np.column_stack([np.arange(6) * 10.0, np.zeros(6)])
    objects = np.array([[5.0, 8.0], [22.0, -7.0], [37.0, 9.0], [48.0, -6.0]])
    rows = ["Latitude;Longitude;Azimuth;Range"]
    for cam in cams:
        for obj in objects:
            d = obj - cam
            dist = float(np.hypot(*d))
            if dist < 25:
                lat, lon = frame.to_geo(cam[0], cam[1])
                b = np.degrees(np.arctan2(d[0], d[1])) % 360
                rows.append(f"{float(lat):.8f};{float(lon):.8f};{b:.3f};{dist:.2f}")
    bearings = folder / "bearings.csv"
    bearings.write_text("\n".join(rows) + "\n")
    lat, lon = frame.to_geo(objects[:, 0], objects[:, 1])
    truth = folder / "truth.csv"
    truth.write_text("lon,lat\n" + "\n".join(f"{b:.9f},{a:.9f}" for a, b in zip(lat, lon,
                                                                                  strict=True)))
    return bearings, truth


def test_regent_street_traffic_lights(cli, realdata: Path, tmp_path: Path) -> None:
    folder = realdata / LIGHTS
    out, report = tmp_path / "lights.gpkg", tmp_path / "metrics.json"
    res = cli("triangulate", folder / "detection_input.csv", "--out", out,
              "--truth", folder / "ground_truth.csv", "--json", report)
    assert res.code == 0, res.stderr
    assert "precision" in res.stdout and "4 m" in res.stdout
    figures = json.loads(report.read_text())
    assert figures["n_observations"] == 173
    by_dist = {t["max_dist_m"]: t for t in figures["metrics"]["thresholds"]}
    assert figures["metrics"]["n_true"] == 50
    assert by_dist[4.0]["f1"] >= F1_FLOOR_4M
    assert by_dist[8.0]["f1"] >= F1_FLOOR_8M
    assert figures["metrics"]["error"]["mean_m"] < 2.5
    layers = {row[0] for row in pyogrio.list_layers(out)}
    assert layers == {"objects", "observations", "rays"}
    objects = gpd.read_file(out, layer="objects")
    assert len(objects) == figures["n_objects"]
    assert objects["n_views"].min() >= 2
    assert objects.crs.to_epsg() == 4326
    # London: the truth file is lon-first; objects must land near it, not in the ocean.
    assert np.all(np.abs(objects.geometry.y - 51.51) < 0.01)
    assert len(gpd.read_file(out, layer="rays")) == 173


def test_regent_street_with_upstream_depth_scale_and_single_views(
        cli, realdata: Path, tmp_path: Path) -> None:
    folder = realdata / LIGHTS
    report = tmp_path / "m.json"
    res = cli("triangulate", folder / "detection_input.csv", "--out", tmp_path / "l.geojson",
              "--depth-scale", "1.56", "--single-view", "--truth", folder / "ground_truth.csv",
              "--json", report)
    assert res.code == 0, res.stderr
    figures = json.loads(report.read_text())
    by_dist = {t["max_dist_m"]: t for t in figures["metrics"]["thresholds"]}
    assert by_dist[8.0]["recall"] > 0.8  # one-view objects add recall ...
    assert by_dist[8.0]["precision"] < by_dist[8.0]["recall"]  # ... at a cost in precision
    objects = gpd.read_file(tmp_path / "l.geojson")
    assert (objects["n_views"] == 1).any()


def test_truth_files_with_lon_first_and_tabs(realdata: Path) -> None:
    regent = read_points_csv(realdata / LIGHTS / "ground_truth.csv")
    assert len(regent.lat) == 50
    assert np.all((regent.lat > 51.5) & (regent.lat < 51.52))
    assert np.all((regent.lon > -0.15) & (regent.lon < -0.13))
    dublin = read_points_csv(realdata / "streetview_objectmapping" / "DublinTL" /
                             "DublinTL_2015.csv")
    assert len(dublin.lat) == 192 and np.all(np.abs(dublin.lat - 53.34) < 0.05)
    table = read_bearings_csv(realdata / LIGHTS / "detection_input.csv")
    assert len(table.lat) == 173 and len(np.unique(table.camera)) == 50
    assert table.line[0] == 2


def test_synthetic_bearings_are_mapped_exactly(cli, tmp_path: Path) -> None:
    bearings, truth = write_synthetic(tmp_path)
    report = tmp_path / "m.json"
    res = cli("triangulate", bearings, "--out", tmp_path / "map.gpkg", "--truth", truth,
              "--json", report, "--max-range", "30")
    assert res.code == 0, res.stderr
    metrics = json.loads(report.read_text())["metrics"]
    assert all(t["f1"] == 1.0 for t in metrics["thresholds"])
    assert metrics["error"]["mean_m"] < 0.05
    # Existing outputs are refused without --overwrite (exit 2), replaced with it.
    again = cli("triangulate", bearings, "--out", tmp_path / "map.gpkg")
    assert again.code == 2 and "exists" in again.stderr
    assert cli("triangulate", bearings, "--out", tmp_path / "map.gpkg", "--overwrite").code == 0


@pytest.mark.parametrize(("content", "message"), [
    ("lat,lon,depth\n51.5,-0.1,3\n", "line 1: no 'bearing' column"),
    ("lat,lon,bearing\n51.5,-0.1,10\n51.5,-0.1,abc\n", "line 3: bearing is not a number"),
    ("lat,lon,bearing\n51.5,-0.1,10\n\n95.0,-0.1,20\n", "line 4: lat 95 is out of range"),
    ("lat,lon,bearing\n51.5,-0.1\n", "line 2: 2 fields but the header has 3"),
    ("lat,lon,bearing\n", "no data rows"),
    ("", "empty file"),
])
def test_bad_csv_is_one_line_naming_file_and_line(cli, tmp_path: Path, content: str,
                                                  message: str) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    res = cli("triangulate", bad, "--out", tmp_path / "map.gpkg")
    assert res.code == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert str(bad) in lines[0] and message in lines[0]
    assert not (tmp_path / "map.gpkg").exists()


def test_usage_errors_exit_2(cli, tmp_path: Path) -> None:
    bearings, _ = write_synthetic(tmp_path)
    for args in (["--max-range", "0"], ["--bearing-sigma", "-1"], ["--min-views", "1"],
                 ["--truth", str(tmp_path / "missing.csv")]):
        res = cli("triangulate", bearings, "--out", tmp_path / "m.gpkg", *args)
        assert res.code == 2, args
        assert len(res.stderr.strip().splitlines()) == 1
    res = cli("triangulate", bearings, "--out", tmp_path / "m.shp")
    assert res.code == 2 and "unsupported map format" in res.stderr
    res = cli("triangulate", tmp_path / "nope.csv", "--out", tmp_path / "m.gpkg")
    assert res.code == 2 and "does not exist" in res.stderr


def test_bad_truth_difficult_flag(tmp_path: Path) -> None:
    truth = tmp_path / "t.csv"
    truth.write_text("lat,lon,difficult\n51.5,-0.1,1\n51.5,-0.1,maybe\n")
    with pytest.raises(DataError, match="line 3: difficult"):
        read_points_csv(truth)
    truth.write_text("LAT\tLON\tDifficult\n51.5\t-0.1\ttrue\n51.6\t-0.2\t0\n")
    points = read_points_csv(truth)
    assert points.difficult.tolist() == [True, False]
