"""Writing map layers (objects, detections, cameras, rays) by the file's suffix.

Formats (``SUFFIXES``): ``.gpkg`` holds every layer in one file, plus attribute tables
(``meta``, ``layer_styles``); ``.geojson``, ``.fgb`` (FlatGeobuf), ``.csv`` and ``.kml`` hold
one layer each: ``objects`` (else the first layer) goes to the named file, and with
all_layers every layer goes to ``<stem>.<layer><suffix>`` beside it. A CSV has ``lat`` and
``lon`` columns (degrees) then the attributes for a point layer, and a ``wkt`` column for
any other geometry. ``read_layer`` reads each format back to the same columns.

Every layer is EPSG:4326 (lon, lat). A write goes to a temporary folder beside the target
(files.make_staging_dir) and is moved into place with ``os.replace`` only once every file
is complete, so a crash or a full disk never leaves a half-written map behind; a failed
write is a RunError naming the file and why (the disk full, the name too long).

A CSV text cell that a spreadsheet would run as a formula (it starts with = + - @, tab or
CR: an image named ``=HYPERLINK(...).jpg``) is written with a leading ``'``
(files.spreadsheet_text) and read back without it. GeoJSON and KML keep no columns for a
layer without features: ``read_layer`` gives such a layer of ours its columns back
(``LAYER_COLUMNS``), so an empty map reads as an empty map in every format.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pyogrio.errors
import shapely

from geograph_cli.errors import DataError, RunError, UsageError
from geograph_cli.files import (
    apply_umask,
    make_staging_dir,
    name_too_long,
    plain_text,
    printable,
    release_staging,
    spreadsheet_text,
    write_failure,
)

CRS = "EPSG:4326"
# suffix -> GDAL driver; only GPKG holds several layers (and attribute tables) in one file.
SUFFIXES = {".gpkg": "GPKG", ".geojson": "GeoJSON", ".fgb": "FlatGeobuf", ".csv": "CSV",
            ".kml": "KML"}
MULTI_LAYER = (".gpkg",)
PRIMARY_LAYER = "objects"
# Columns the KML reader adds (the KML schema's own); the Placemark id takes "id", so ours
# comes back as "id2".
_KML_COLUMNS = ("Name", "description", "timestamp", "begin", "end", "altitudeMode",
                "tessellate", "extrude", "visibility", "drawOrder", "icon")
_LAYER_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_WRITE_ERRORS = (OSError, pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError,
                 pyogrio.errors.FieldError, pyogrio.errors.GeometryError,
                 pyogrio.errors.FeatureError)


def check_suffix(path: Path, what: str = "") -> str:
    """The lower-case suffix of a map file; UsageError listing the supported ones."""
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise UsageError(f"{what + ' ' if what else ''}{path}: unsupported map format "
                         f"{Path(path).suffix or '(none)'} (use {', '.join(SUFFIXES)})")
    check_name_fits(path, what)
    return suffix


def check_name_fits(path: Path, what: str = "") -> None:
    """UsageError (before any work) for an output whose name the file system cannot hold
    together with the names written beside it (files.name_too_long)."""
    why = name_too_long(path)
    if why is not None:
        raise UsageError(f"{what + ' ' if what else ''}{printable(path)}: {why}")


def layer_paths(path: Path, layer_names: Sequence[str], all_layers: bool = False
                ) -> dict[str, Path]:
    """The file each layer goes to: one GeoPackage for all, or one file per layer.

    A single-layer format (.geojson, .fgb, .csv, .kml) takes the ``objects`` layer (else the
    first) at ``path``; with all_layers every layer goes to ``<stem>.<layer><suffix>``.
    """
    suffix = check_suffix(path)
    if not layer_names:
        raise ValueError("no layers to write")
    if suffix in MULTI_LAYER:
        return {name: path for name in layer_names}
    if all_layers:
        targets = {name: path.with_name(f"{path.stem}.{name}{path.suffix}")
                   for name in layer_names}
        for target in targets.values():
            check_name_fits(target)
        return targets
    first = PRIMARY_LAYER if PRIMARY_LAYER in layer_names else layer_names[0]
    return {first: path}


def write_layers(path: Path, layers: Mapping[str, gpd.GeoDataFrame], overwrite: bool = False,
                 all_layers: bool = False,
                 tables: Mapping[str, pd.DataFrame] | None = None) -> list[Path]:
    """Write layers to ``path`` by its suffix (see the module notes and layer_paths).

    tables: attribute tables without geometry (e.g. ``meta``, ``layer_styles``), written
    into a .gpkg after the layers and left out of single-layer formats. Returns the files
    written. Raises UsageError for an existing target without overwrite, RunError when the
    writer fails (nothing is left behind then).
    """
    path = Path(path)
    for name in layers:
        if not _LAYER_NAME.match(name):
            raise ValueError(f"layer name {name!r} must be a plain identifier")
    targets = layer_paths(path, list(layers), all_layers)
    for target in sorted(set(targets.values())):
        if target.is_dir():
            raise UsageError(f"{target} is a folder, not a file")
        if target.exists() and not overwrite:
            raise UsageError(f"{target} exists (use --overwrite to replace it)")
    driver = SUFFIXES[path.suffix.lower()]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = make_staging_dir(path)
    except OSError as exc:
        raise RunError(write_failure(path, exc)) from exc
    try:
        staged: dict[Path, Path] = {}
        for name, target in targets.items():
            tmp = staged.setdefault(target, staging / target.name)
            frame = _in_wgs84(layers[name])
            try:
                _write_one(frame, tmp, name, driver)
            except _WRITE_ERRORS as exc:
                raise RunError(f"layer {name!r}: {write_failure(target, exc)}") from exc
        if driver == "GPKG":
            for name, table in (tables or {}).items():
                if not _LAYER_NAME.match(name) or name in layers:
                    raise ValueError(f"table name {name!r} must be a new plain identifier")
                try:
                    pyogrio.write_dataframe(table, staging / path.name, layer=name,
                                            driver="GPKG")
                except _WRITE_ERRORS as exc:
                    raise RunError(f"table {name!r}: {write_failure(path, exc)}") from exc
        for target, tmp in staged.items():
            try:
                if tmp.is_file():
                    apply_umask(tmp, directory=False)
                os.replace(tmp, target)
            except OSError as exc:
                raise RunError(write_failure(target, exc)) from exc
        return sorted(staged)
    finally:
        release_staging(staging)


def _write_one(frame: gpd.GeoDataFrame, tmp: Path, name: str, driver: str) -> None:
    """One layer into tmp with the driver (tmp may already hold other GPKG layers)."""
    if driver == "CSV":
        write_csv_frame(_csv_frame(frame), tmp)
    elif driver == "KML":
        # KML's schema has no 64-bit integers (GDAL would write them as strings).
        kml = frame.copy()
        for column in kml.columns:
            if kml[column].dtype.kind in "iu":
                kml[column] = kml[column].astype(np.int32)
        kml.to_file(tmp, layer=name, driver="KML", engine="pyogrio")
    elif driver == "FlatGeobuf":
        # No spatial index: it would reorder the features (ids are positions elsewhere).
        frame.to_file(tmp, layer=name, driver=driver, engine="pyogrio", SPATIAL_INDEX="NO")
    else:
        frame.to_file(tmp, layer=name, driver=driver, engine="pyogrio")


def _csv_frame(frame: gpd.GeoDataFrame) -> pd.DataFrame:
    """lat, lon (degrees) then the attributes for points; attributes then wkt otherwise."""
    attributes = pd.DataFrame(frame.drop(columns=frame.geometry.name))
    geometry = frame.geometry
    if len(frame) == 0 or bool((geometry.geom_type == "Point").all()):
        coords = pd.DataFrame({"lat": geometry.y.to_numpy(), "lon": geometry.x.to_numpy()},
                              index=frame.index)
        return pd.concat([coords, attributes], axis=1)
    return attributes.assign(wkt=shapely.to_wkt(geometry.to_numpy(), rounding_precision=-1))


def spreadsheet_safe(table: pd.DataFrame) -> pd.DataFrame:
    """table with every text cell (and column name) that a spreadsheet would run as a
    formula quoted (files.spreadsheet_text); numbers stay numbers."""
    out = table.rename(columns=lambda c: spreadsheet_text(c) if isinstance(c, str) else c)
    for column in out.columns:
        if out[column].dtype.kind in "OSU" or isinstance(out[column].dtype, pd.StringDtype):
            out[column] = out[column].map(spreadsheet_text).astype(out[column].dtype)
    return out


def write_csv_frame(table: pd.DataFrame, path: Path) -> None:
    """The one way a table goes to a CSV file: formula starts quoted (spreadsheet_safe),
    lines ended by CRLF as RFC 4180 has them, so a cell holding a CR is quoted too (with
    LF endings the csv module leaves it bare, and a reader splits the row there)."""
    spreadsheet_safe(table).to_csv(path, index=False, lineterminator="\r\n")


def _unquoted(table: pd.DataFrame) -> pd.DataFrame:
    """spreadsheet_safe undone on a CSV read back."""
    table = table.rename(columns=lambda c: plain_text(c) if isinstance(c, str) else c)
    for column in table.columns:
        if table[column].dtype.kind == "O":
            table[column] = table[column].map(plain_text)
    return table


def read_layer(path: Path, layer: str | None = None) -> gpd.GeoDataFrame:
    """A map layer of any supported format as written by write_layers (EPSG:4326 for
    .csv and .kml; the file's own CRS otherwise). layer: a .gpkg layer (None: the first).

    Raises DataError naming the file when it cannot be read.
    """
    path = Path(path)
    suffix = check_suffix(path)
    try:
        if suffix == ".csv":
            table = _unquoted(pd.read_csv(path, keep_default_na=True))
            if {"lat", "lon"} <= set(table.columns):
                points = shapely.points(table.pop("lon").to_numpy(float),
                                        table.pop("lat").to_numpy(float))
                frame = gpd.GeoDataFrame(table, geometry=gpd.GeoSeries(points, crs=CRS))
            elif "wkt" in table.columns:
                shapes = shapely.from_wkt(table.pop("wkt").to_numpy(str))
                frame = gpd.GeoDataFrame(table, geometry=gpd.GeoSeries(shapes, crs=CRS))
            else:
                raise DataError("a map CSV needs lat and lon (or wkt) columns", path=path)
        else:
            frame = gpd.read_file(path, layer=layer if suffix in MULTI_LAYER else None,
                                  engine="pyogrio")
    except (OSError, ValueError, pd.errors.ParserError, pyogrio.errors.DataSourceError,
            pyogrio.errors.DataLayerError, shapely.errors.GEOSException) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"cannot read it as a map layer ({exc.__class__.__name__})",
                        path=path) from exc
    if suffix == ".kml":
        frame = frame.drop(columns=[c for c in (*_KML_COLUMNS, "id") if c in frame.columns])
        frame = frame.rename(columns={"id2": "id"})
        frame = frame.set_geometry(shapely.force_2d(frame.geometry.to_numpy()), crs=CRS)
    if len(frame) == 0 and suffix not in MULTI_LAYER:
        frame = _with_layer_columns(frame, path)
    return frame


def _with_layer_columns(frame: gpd.GeoDataFrame, path: Path) -> gpd.GeoDataFrame:
    """An empty layer of ours with its columns (GeoJSON and KML keep none when there is no
    feature; a CSV keeps them untyped): the layer's name is the file's layer name."""
    try:
        names = [str(n) for n in pyogrio.list_layers(path)[:, 0]] if \
            path.suffix.lower() != ".csv" else []
    except (OSError, pyogrio.errors.DataSourceError):
        names = []
    have = set(frame.columns) - {frame.geometry.name}
    name = next((n for n in names if n in LAYER_COLUMNS), None)
    if name is None and have:  # a CSV, or a layer named otherwise: by the columns it has
        fits = [n for n, columns in LAYER_COLUMNS.items() if set(columns) <= have]
        name = max(fits, key=lambda n: len(LAYER_COLUMNS[n]), default=None)
    elif name is None:
        name = PRIMARY_LAYER
    if name is None:
        return frame
    out = {column: pd.Series([], dtype=dtype) for column, dtype in LAYER_COLUMNS[name].items()}
    for column in frame.columns:
        if column != frame.geometry.name and column not in out:
            out[column] = frame[column]
    return gpd.GeoDataFrame(out, geometry=gpd.GeoSeries([], crs=frame.crs or CRS))


def read_meta(path: Path) -> dict[str, str]:
    """A map GeoPackage's ``meta`` table (key -> value); {} for other formats or a
    GeoPackage without one (e.g. written by another tool)."""
    path = Path(path)
    if path.suffix.lower() not in MULTI_LAYER or not path.is_file():
        return {}
    try:
        if "meta" not in pyogrio.list_layers(path)[:, 0]:
            return {}
        table = pyogrio.read_dataframe(path, layer="meta", read_geometry=False)
    except (OSError, pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError):
        return {}
    if not {"key", "value"} <= set(table.columns):
        return {}
    return {str(k): str(v) for k, v in zip(table["key"], table["value"], strict=True)}


def _in_wgs84(frame: gpd.GeoDataFrame) -> gpd.GeoDataFrame:
    """The layer in EPSG:4326 (a layer without a CRS is taken to be in it already)."""
    if frame.crs is None:
        return frame.set_crs(CRS)
    return frame if frame.crs.to_epsg() == 4326 else frame.to_crs(CRS)


def _column(values: object, n: int, dtype: type | str, name: str) -> np.ndarray:
    """values broadcast to (n,) with dtype; a scalar repeats."""
    arr = np.asarray(values, dtype=dtype)
    if arr.ndim == 0:
        return np.full(n, arr.item(), dtype=dtype)
    arr = arr.reshape(-1)
    if len(arr) != n:
        raise ValueError(f"column {name!r} has {len(arr)} values for {n} features")
    return arr


def _extra_columns(extra: Mapping[str, np.ndarray] | None, n: int) -> dict[str, np.ndarray]:
    """Extra layer columns (name -> (n,) values), each keeping its own dtype."""
    out = {}
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        out[name] = _column(values, n, values.dtype.type, name)
    return out


def _finite_or_nan(values: np.ndarray) -> np.ndarray:
    """Infinite floats as NaN: GeoJSON has no infinity and NaN reads back as missing."""
    out = np.asarray(values, dtype=float).copy()
    out[~np.isfinite(out)] = np.nan
    return out


def points_layer(lat: np.ndarray, lon: np.ndarray,
                 columns: Mapping[str, np.ndarray] | None = None) -> gpd.GeoDataFrame:
    """A Point layer at (lat, lon) degrees (N,) with the given attribute columns (N,)."""
    lat = np.asarray(lat, dtype=float).reshape(-1)
    lon = np.asarray(lon, dtype=float).reshape(-1)
    if len(lat) != len(lon):
        raise ValueError(f"{len(lat)} latitudes but {len(lon)} longitudes")
    data = {}
    for name, values in (columns or {}).items():
        arr = np.asarray(values)
        if arr.ndim == 0:
            arr = np.full(len(lat), arr.item())
        if len(arr) != len(lat):
            raise ValueError(f"column {name!r} has {len(arr)} values for {len(lat)} features")
        data[name] = _finite_or_nan(arr) if arr.dtype.kind == "f" else arr
    return gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(shapely.points(lon, lat), crs=CRS))


def objects_layer(lat: np.ndarray, lon: np.ndarray, score: np.ndarray,
                  n_views: np.ndarray, uncertainty_m: np.ndarray,
                  class_name: str | Sequence[str] = "object",
                  object_id: np.ndarray | None = None,
                  extra: dict[str, np.ndarray] | None = None) -> gpd.GeoDataFrame:
    """Map objects as Points: id, class, score, n_views, uncertainty_m (metres, NaN unknown),
    then the extra columns (name -> (n,) values) in order."""
    n = len(np.atleast_1d(lat))
    ids = np.arange(n) if object_id is None else object_id
    columns = {
        "id": _column(ids, n, np.int64, "id"),
        "class": _column(class_name, n, object, "class"),
        "score": _column(score, n, float, "score"),
        "n_views": _column(n_views, n, np.int64, "n_views"),
        "uncertainty_m": _column(uncertainty_m, n, float, "uncertainty_m"),
    }
    return points_layer(lat, lon, {**columns, **_extra_columns(extra, n)})


def detections_layer(image: Sequence[str], boxes: np.ndarray, score: np.ndarray,
                     object_id: np.ndarray, lat: np.ndarray, lon: np.ndarray,
                     class_name: str | Sequence[str] = "object",
                     extra: dict[str, np.ndarray] | None = None) -> gpd.GeoDataFrame:
    """Detections as Points at their per-view ground position (degrees).

    boxes (N, 4) xyxy pixels; object_id (N,): the map object each belongs to, -1 none;
    then the extra columns (name -> (n,) values) in order.
    """
    n = len(np.atleast_1d(lat))
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    if len(boxes) != n:
        raise ValueError(f"{len(boxes)} boxes for {n} detections")
    return points_layer(lat, lon, {
        "image": _column(image, n, object, "image"),
        "class": _column(class_name, n, object, "class"),
        "xmin": boxes[:, 0], "ymin": boxes[:, 1], "xmax": boxes[:, 2], "ymax": boxes[:, 3],
        "score": _column(score, n, float, "score"),
        "object_id": _column(object_id, n, np.int64, "object_id"),
        **_extra_columns(extra, n),
    })


def cameras_layer(lat: np.ndarray, lon: np.ndarray, heading_deg: np.ndarray,
                  image: Sequence[str], extra: dict[str, np.ndarray] | None = None
                  ) -> gpd.GeoDataFrame:
    """Camera positions as Points with heading (degrees clockwise from north) and image,
    then the extra columns (name -> (n,) values) in order."""
    n = len(np.atleast_1d(lat))
    columns = {
        "image": _column(image, n, object, "image"),
        "heading": _column(heading_deg, n, float, "heading"),
    }
    return points_layer(lat, lon, {**columns, **_extra_columns(extra, n)})


def rays_layer(cam_lat: np.ndarray, cam_lon: np.ndarray, end_lat: np.ndarray,
               end_lon: np.ndarray, object_id: np.ndarray,
               columns: Mapping[str, np.ndarray] | None = None) -> gpd.GeoDataFrame:
    """LineStrings from each camera to its object (or a ray's end), degrees (N,)."""
    coords = [np.asarray(a, dtype=float).reshape(-1) for a in (cam_lon, cam_lat, end_lon, end_lat)]
    n = len(coords[0])
    if any(len(c) != n for c in coords):
        raise ValueError("ray end point arrays differ in length")
    lines = shapely.linestrings(np.stack([np.column_stack(coords[:2]),
                                          np.column_stack(coords[2:])], axis=1))
    data: dict[str, np.ndarray] = {"object_id": _column(object_id, n, np.int64, "object_id")}
    for name, values in (columns or {}).items():
        arr = np.asarray(values).reshape(-1)
        data[name] = _finite_or_nan(arr) if arr.dtype.kind == "f" else arr
    return gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(lines, crs=CRS))


def _layer_columns() -> dict[str, dict[str, object]]:
    """Each map layer's own columns and their dtypes, as the layer builders make them."""
    none = np.zeros(0)
    layers = {
        "objects": objects_layer(none, none, none, none.astype(int), none, []),
        "detections": detections_layer([], np.zeros((0, 4)), none, none.astype(int), none,
                                       none, []),
        "cameras": cameras_layer(none, none, none, []),
        "rays": rays_layer(none, none, none, none, none.astype(int),
                           {"image": np.array([], dtype=object), "bearing_deg": none}),
    }
    return {name: {c: layer[c].dtype for c in layer.columns if c != layer.geometry.name}
            for name, layer in layers.items()}


LAYER_COLUMNS = _layer_columns()
