"""The bearings and points CSVs of `geograph triangulate`: fields follow the csv module's
quoting, bearings one turn either side of 0..360 are normalised, and absurd or
non-finite bearings and negative or absurd depths are refused naming their line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geograph_cli.bearings.readers import read_bearings_csv, read_points_csv
from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame

FRAME = LocalFrame(51.5, -0.14)
CAMERAS = np.column_stack([np.arange(6) * 10.0, np.zeros(6)])
OBJECTS = np.array([[5.0, 8.0], [22.0, -7.0], [37.0, 9.0], [48.0, -6.0]])


def _street(folder: Path, delimiter: str = ",", turn: float = 0.0,
            camera: str = '"cam {k}, north side"') -> tuple[Path, Path]:
    """Exact bearings (plus turn degrees) from 6 named cameras to 4 objects, and the
    truth CSV: a known answer, every object found where it stands."""
    rows = [delimiter.join(["lat", "lon", "bearing", "depth", "camera"])]
    for k, cam in enumerate(CAMERAS):
        lat, lon = FRAME.to_geo(cam[0], cam[1])
        for obj in OBJECTS:
            d = obj - cam
            dist = float(np.hypot(*d))
            if dist < 25:
                b = np.degrees(np.arctan2(d[0], d[1])) % 360 + turn
                rows.append(delimiter.join([f"{float(lat):.8f}", f"{float(lon):.8f}",
                                            f"{b:.4f}", f"{dist:.2f}", camera.format(k=k)]))
    bearings = folder / "bearings.csv"
    bearings.write_text("\n".join(rows) + "\n")
    lat, lon = FRAME.to_geo(OBJECTS[:, 0], OBJECTS[:, 1])
    truth = folder / "truth.csv"
    truth.write_text("lat,lon\n" + "\n".join(f"{a:.9f},{b:.9f}"
                                              for a, b in zip(lat, lon, strict=True)) + "\n")
    return bearings, truth


def _triangulate(cli, bearings: Path, truth: Path, folder: Path):
    report = folder / "m.json"
    res = cli("triangulate", bearings, "--out", folder / "m.gpkg", "--truth", truth,
              "--json", report, "--max-range", "30", "--overwrite")
    return res, (json.loads(report.read_text()) if res.code == 0 else None)


def _one_line(res, *names: str) -> str:
    assert "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


@pytest.mark.parametrize("delimiter", [",", "\t", ";"])
def test_quoted_fields_holding_the_delimiter_are_one_field(cli, tmp_path, delimiter) -> None:
    bearings, truth = _street(tmp_path, delimiter, camera='"cam {k}, north; side"')
    table = read_bearings_csv(bearings)
    assert len(np.unique(table.camera)) == len(CAMERAS)
    res, figures = _triangulate(cli, bearings, truth, tmp_path)
    assert res.code == 0, res.stderr
    assert all(t["f1"] == 1.0 for t in figures["metrics"]["thresholds"])


def test_doubled_quotes_and_quoted_header_names_are_read(tmp_path) -> None:
    path = tmp_path / "b.csv"
    path.write_text('"lat","lon","bearing","camera"\n'
                    '51.5,-0.14,10,"the ""east"" cam, A"\n'
                    '51.5,-0.14,20,"the ""east"" cam, A"\n'
                    '51.5001,-0.1401,30,other\n')
    table = read_bearings_csv(path)
    assert table.camera.tolist() == [1, 1, 0]  # sorted keys: "other" < "the ..."
    assert table.line.tolist() == [2, 3, 4]


def test_a_quoted_line_break_keeps_the_line_numbers_of_later_rows(tmp_path) -> None:
    path = tmp_path / "b.csv"
    path.write_text('lat,lon,bearing,camera\n51.5,-0.14,10,"two\nlines"\n51.5,-0.14,x,b\n')
    with pytest.raises(DataError, match="line 4: bearing is not a number"):
        read_bearings_csv(path)


def test_whitespace_separated_points_still_read(tmp_path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("lon lat\n-6.249\t53.344\n  -6.250   53.345  \n")
    points = read_points_csv(path)
    assert points.lat.tolist() == [53.344, 53.345] and points.lon.tolist() == [-6.249, -6.25]


@pytest.mark.parametrize("turn", [-360.0, 360.0])
def test_bearings_one_turn_out_are_normalised(cli, tmp_path, turn) -> None:
    bearings, truth = _street(tmp_path, turn=turn)
    table = read_bearings_csv(bearings)
    assert np.all((table.bearing_deg >= 0) & (table.bearing_deg < 360))
    res, figures = _triangulate(cli, bearings, truth, tmp_path)
    assert res.code == 0, res.stderr
    assert all(t["f1"] == 1.0 for t in figures["metrics"]["thresholds"])


@pytest.mark.parametrize(("bearing", "message"), [
    ("1e308", "bearing 1e+308 is outside -360..720 degrees"),
    ("-1e308", "bearing -1e+308 is outside -360..720 degrees"),
    ("1000", "bearing 1000 is outside -360..720 degrees"),
    ("inf", "bearing is not finite"),
    ("-inf", "bearing is not finite"),
    ("nan", "bearing is not finite"),
])
def test_absurd_or_non_finite_bearings_are_refused_naming_the_line(cli, tmp_path, bearing,
                                                                     message) -> None:
    path = tmp_path / "b.csv"
    path.write_text(f"lat,lon,bearing\n51.5,-0.14,10\n51.5,-0.14,{bearing}\n")
    res = cli("triangulate", path, "--out", tmp_path / "m.gpkg")
    assert res.code == 1
    _one_line(res, str(path), "line 3", message)
    assert not (tmp_path / "m.gpkg").exists()


@pytest.mark.parametrize(("depth", "message"), [
    ("-3", "line 3: depth -3 is negative"),
    ("-0.5", "line 3: depth -0.5 is negative"),
    ("1e308", "line 3: depth 1e+308 is not below 1e+06"),
    ("inf", "line 3: depth is not finite"),
])
def test_negative_or_absurd_depths_are_refused_naming_the_line(cli, tmp_path, depth,
                                                               message) -> None:
    path = tmp_path / "b.csv"
    path.write_text(f"lat,lon,bearing,depth\n51.5,-0.14,10,5\n51.5,-0.14,20,{depth}\n")
    res = cli("triangulate", path, "--out", tmp_path / "m.gpkg")
    assert res.code == 1
    _one_line(res, str(path), message)
    assert not (tmp_path / "m.gpkg").exists()


def test_empty_and_zero_depths_mean_no_depth(tmp_path) -> None:
    path = tmp_path / "b.csv"
    path.write_text("lat,lon,bearing,depth\n51.5,-0.14,10,\n51.5,-0.14,20,0\n51.5,-0.14,30,7\n")
    depth = read_bearings_csv(path).depth
    assert np.isnan(depth[0]) and depth[1] == 0.0 and depth[2] == 7.0


def test_a_nul_byte_is_refused_naming_the_line(cli, tmp_path) -> None:
    path = tmp_path / "b.csv"
    path.write_bytes(b"lat,lon,bearing\n51.5,-0.14,10\n51.5,-0.14,\x0020\n")
    res = cli("triangulate", path, "--out", tmp_path / "m.gpkg")
    assert res.code == 1
    _one_line(res, str(path), "line 3")
