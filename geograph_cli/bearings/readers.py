"""Bearing observations and true objects from CSV files (``geograph triangulate``).

``read_bearings_csv``: one observation per row, lat / lon degrees, bearing degrees clockwise
from north, optional depth (caller units) and camera key; ``read_points_csv``: true
objects, lat / lon degrees and an optional difficult flag. Column names are matched
case-insensitively against the aliases below; the delimiter is judged from the header,
and fields are read with the csv module's quoting. DataError naming the file and line for
a missing column, a non-number, a lat / lon out of range, an absurd bearing or a negative
depth.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator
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
# Bearings a file may hold: one turn either side of 0..360 (normalised to [0, 360)).
BEARING_LIMITS_DEG = (-360.0, 720.0)
# A depth, in any unit a caller scales to metres (--depth-scale), stays below this: a
# million is 1,000 km in metres, 1 km in millimetres.
MAX_DEPTH = 1e6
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


_DELIMITERS = (",", "\t", ";")


def _parse_line(text: str, delimiter: str | None) -> list[str]:
    """One line's fields under the csv module's quoting ("cam A, north" is one field);
    delimiter None: runs of whitespace separate fields (the DublinTL files)."""
    if delimiter is None:
        text, delimiter = re.sub(r"\s+", " ", text.strip()), " "
    return next(csv.reader([text], delimiter=delimiter), [])


def _pick_delimiter(header: str, aliases: dict[str, tuple[str, ...]],
                    required: tuple[str, ...]) -> str | None:
    """The delimiter of a CSV judged by its header: the first of comma, tab and semicolon
    under which the header names every required column (a quoted header name may hold
    another of them), else the first that occurs, else whitespace (None)."""
    present = [d for d in _DELIMITERS if d in header]
    for delimiter in [*present, None]:
        names = {h.strip().lower() for h in _parse_line(header, delimiter)}
        if all(names & set(aliases[key]) for key in required):
            return delimiter
    return present[0] if present else None


class _CsvError(Exception):
    """A record the csv module cannot parse, at its first line."""

    def __init__(self, line: int, reason: str) -> None:
        super().__init__(reason)
        self.line, self.reason = line, reason


def _records(text: str, delimiter: str | None) -> Iterator[tuple[int, list[str]]]:
    """(first line number, fields) of each record that is not a blank line. With a
    delimiter the csv module reads the whole text, so a quoted field may hold the
    delimiter, doubled quotes or a line break."""
    if delimiter is None:
        for n, line in enumerate(text.splitlines(), start=1):
            if line.strip():
                yield n, _parse_line(line, None)
        return
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter)
    while True:
        first = reader.line_num + 1
        try:
            row = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise _CsvError(first, str(exc)) from None
        if not row or (len(row) == 1 and not row[0].strip()):
            continue
        yield first, row


def _read_rows(path: Path, aliases: dict[str, tuple[str, ...]], required: tuple[str, ...]
               ) -> tuple[dict[str, list[str]], list[int]]:
    """Column text by canonical name, and the 1-based line number of each data row."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read: {exc}", path) from exc
    header = next((line for line in text.splitlines() if line.strip()), None)
    if header is None:
        raise DataError("empty file (expected a header line)", path)
    delimiter = _pick_delimiter(header, aliases, required)
    try:
        records = list(_records(text, delimiter))
    except _CsvError as exc:
        raise DataError(f"line {exc.line}: not CSV ({exc.reason})", path) from None
    header_line, header_fields = records[0]
    names = [h.strip().lower() for h in header_fields]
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
    for n, row in records[1:]:
        fields = [f.strip() for f in row]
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


def _bearings(path: Path, bearing: np.ndarray, lines: list[int]) -> np.ndarray:
    """Bearings normalised to [0, 360): one turn either way is a convention (-90 for
    west, 370 past north), anything beyond BEARING_LIMITS_DEG a damaged value, refused
    naming its line."""
    low, high = BEARING_LIMITS_DEG
    bad = np.flatnonzero((bearing < low) | (bearing > high))
    if len(bad):
        k = int(bad[0])
        raise DataError(f"line {lines[k]}: bearing {bearing[k]:g} is outside {low:g}..{high:g} "
                        "degrees", path)
    return np.mod(bearing, 360.0)


def _depths(path: Path, depth: np.ndarray, lines: list[int]) -> np.ndarray:
    """Depths as given, NaN for an empty cell (no depth) and 0 kept as no depth, as the
    triangulation reads it; a negative depth or one of MAX_DEPTH or more is refused
    naming its line, since either would be dropped or overflow without a word."""
    bad = np.flatnonzero((depth < 0) | (depth >= MAX_DEPTH))
    if len(bad):
        k = int(bad[0])
        why = "negative" if depth[k] < 0 else f"not below {MAX_DEPTH:g}"
        raise DataError(f"line {lines[k]}: depth {depth[k]:g} is {why}", path)
    return depth


def read_bearings_csv(path: Path) -> BearingTable:
    """Read ``lat,lon,bearing[,depth][,camera]`` rows (header names: BEARING_COLUMNS).

    Fields follow the csv module's quoting. Bearings are normalised to [0, 360) (within
    BEARING_LIMITS_DEG; beyond, refused); a depth must be empty, 0 (none) or positive
    below MAX_DEPTH. Without a camera column, observations at the same (lat, lon) share a
    camera.
    """
    path = Path(path)
    columns, lines = _read_rows(path, BEARING_COLUMNS, ("lat", "lon", "bearing"))
    lat = _numbers(path, "lat", columns["lat"], lines)
    lon = _numbers(path, "lon", columns["lon"], lines)
    _check_lat_lon(path, lat, lon, lines)
    bearing = _bearings(path, _numbers(path, "bearing", columns["bearing"], lines), lines)
    depth = (_depths(path, _numbers(path, "depth", columns["depth"], lines, allow_empty=True),
                     lines)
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
