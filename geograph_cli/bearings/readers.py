"""Bearing observations and true objects from CSV files (``geograph triangulate``).

``read_bearings_csv``: one observation per row, lat / lon degrees, bearing degrees clockwise
from north, optional depth (caller units) and camera key; ``read_points_csv``: true
objects, lat / lon degrees and an optional difficult flag. Column names are matched
case-insensitively against the aliases below; the delimiter is judged from the header.
DataError naming the file and line for a missing column, a non-number or a lat / lon out
of range.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geograph_cli.errors import DataError

# Accepted header names (case-insensitive) for each column; the first list entry names it.
BEARING_COLUMNS: dict[str, tuple[str, ...]] = {
    "lat": ("lat", "latitude", "cam_lat", "camera_lat", "pano_lat"),
    "lon": ("lon", "lng", "long", "longitude", "cam_lon", "camera_lon", "pano_lng", "pano_lon"),
    "bearing": ("bearing", "bearing_deg", "azimuth", "azimuth_deg", "heading", "heading_deg"),
    "depth": ("depth", "depth_m", "range", "range_m", "distance", "distance_m"),
    "camera": ("camera", "camera_id", "image", "image_id", "panoid", "pano_id", "view"),
}
POINT_COLUMNS: dict[str, tuple[str, ...]] = {
    "lat": BEARING_COLUMNS["lat"][:2] + ("obj_lat",),
    "lon": BEARING_COLUMNS["lon"][:4] + ("obj_lon", "obj_lng"),
    "difficult": ("difficult",),
}
_TRUE = {"1", "true", "yes", "y", "t"}
_FALSE = {"0", "false", "no", "n", "f", ""}


@dataclass(frozen=True)
class BearingTable:
    """Observations as read from a CSV: degrees, caller depth units, camera keys, lines."""

    lat: np.ndarray
    lon: np.ndarray
    bearing_deg: np.ndarray
    depth: np.ndarray
    camera: np.ndarray
    line: np.ndarray


@dataclass(frozen=True)
class PointTable:
    """True objects as read from a CSV: lat, lon degrees (N,), difficult (N,) bool."""

    lat: np.ndarray
    lon: np.ndarray
    difficult: np.ndarray


def _split_fields(header: str) -> str | None:
    """The delimiter of a CSV judged by its header: comma, tab, semicolon, else spaces."""
    for delimiter in (",", "\t", ";"):
        if delimiter in header:
            return delimiter
    return None


def _read_rows(path: Path, aliases: dict[str, tuple[str, ...]], required: tuple[str, ...]
               ) -> tuple[dict[str, list[str]], list[int]]:
    """Column text by canonical name, and the 1-based line number of each data row."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read: {exc}", path) from exc
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1) if line.strip()]
    if not lines:
        raise DataError("empty file (expected a header line)", path)
    header_line, header = lines[0]
    delimiter = _split_fields(header)
    names = [h.strip().strip('"').lower() for h in header.split(delimiter)]
    where: dict[str, int] = {}
    for key, accepted in aliases.items():
        found = [i for i, name in enumerate(names) if name in accepted]
        if found:
            where[key] = found[0]
        elif key in required:
            raise DataError(f"line {header_line}: no {key!r} column in the header "
                            f"(accepted names: {', '.join(accepted)})", path)
    columns: dict[str, list[str]] = {key: [] for key in where}
    numbers = []
    for n, line in lines[1:]:
        fields = [f.strip().strip('"') for f in line.split(delimiter)]
        if len(fields) != len(names):
            raise DataError(f"line {n}: {len(fields)} fields but the header has {len(names)}",
                            path)
        for key, i in where.items():
            columns[key].append(fields[i])
        numbers.append(n)
    if not numbers:
        raise DataError("no data rows after the header", path)
    return columns, numbers


def _numbers(path: Path, key: str, values: list[str], lines: list[int],
             allow_empty: bool = False) -> np.ndarray:
    """A numeric column; a non-numeric value is a DataError naming its line."""
    out = np.empty(len(values))
    for k, (text, n) in enumerate(zip(values, lines, strict=True)):
        if allow_empty and text == "":
            out[k] = np.nan
            continue
        try:
            out[k] = float(text)
        except ValueError:
            raise DataError(f"line {n}: {key} is not a number: {text!r}", path) from None
        if not np.isfinite(out[k]):
            raise DataError(f"line {n}: {key} is not finite: {text!r}", path)
    return out


def _check_lat_lon(path: Path, lat: np.ndarray, lon: np.ndarray, lines: list[int]) -> None:
    for name, values, limit in (("lat", lat, 90.0), ("lon", lon, 180.0)):
        bad = np.flatnonzero(np.abs(values) > limit)
        if len(bad):
            k = int(bad[0])
            raise DataError(f"line {lines[k]}: {name} {values[k]:g} is out of range "
                            f"[-{limit:g}, {limit:g}]", path)


def read_bearings_csv(path: Path) -> BearingTable:
    """Read ``lat,lon,bearing[,depth][,camera]`` rows (header names: BEARING_COLUMNS).

    Without a camera column, observations at the same (lat, lon) share a camera.
    """
    path = Path(path)
    columns, lines = _read_rows(path, BEARING_COLUMNS, ("lat", "lon", "bearing"))
    lat = _numbers(path, "lat", columns["lat"], lines)
    lon = _numbers(path, "lon", columns["lon"], lines)
    _check_lat_lon(path, lat, lon, lines)
    bearing = _numbers(path, "bearing", columns["bearing"], lines)
    depth = (_numbers(path, "depth", columns["depth"], lines, allow_empty=True)
             if "depth" in columns else np.full(len(lines), np.nan))
    if "camera" in columns:
        _, camera = np.unique(np.asarray(columns["camera"]), return_inverse=True)
    else:
        _, camera = np.unique(np.column_stack([lat, lon]), axis=0, return_inverse=True)
    return BearingTable(lat, lon, bearing, depth, camera.reshape(-1), np.asarray(lines))


def read_points_csv(path: Path) -> PointTable:
    """Read true objects: ``lat`` and ``lon`` columns in either order, optional ``difficult``.

    The delimiter may be a comma, tab, semicolon or spaces (the DublinTL files use tabs).
    """
    path = Path(path)
    columns, lines = _read_rows(path, POINT_COLUMNS, ("lat", "lon"))
    lat = _numbers(path, "lat", columns["lat"], lines)
    lon = _numbers(path, "lon", columns["lon"], lines)
    _check_lat_lon(path, lat, lon, lines)
    difficult = np.zeros(len(lines), dtype=bool)
    for k, (text, n) in enumerate(zip(columns.get("difficult", []), lines, strict=False)):
        flag = text.lower()
        if flag not in _TRUE | _FALSE:
            raise DataError(f"line {n}: difficult must be 0/1 or true/false: {text!r}", path)
        difficult[k] = flag in _TRUE
    return PointTable(lat, lon, difficult)
