"""Writing map layers (objects, detections, cameras, rays) by the file's suffix.

Formats (``SUFFIXES``): ``.gpkg`` holds every layer in one file, plus attribute tables
(``meta``, ``layer_styles``); ``.geojson``, ``.fgb`` (FlatGeobuf), ``.csv`` and ``.kml`` hold
one layer each: ``objects`` (else the first layer) goes to the named file, and with
all_layers every layer goes to ``<stem>.<layer><suffix>`` beside it. ``read_layer`` reads
each format back to the same columns.

What GIS tools read beside the features:

- every layer keeps its geometry type (``LAYER_GEOMETRY``) when it has no features, in the
  formats that declare one (GeoPackage, FlatGeobuf, CSV through its ``.csvt``);
- a GeoPackage describes the columns of a layer that carries descriptions
  (``frame.attrs[DESCRIPTIONS_ATTR]``; the map's: ``COLUMN_DESCRIPTIONS``, with units) in
  ``gpkg_data_columns`` (the GeoPackage schema extension), which GDAL reads as field
  aliases and comments;
- a CSV has ``lat`` and ``lon`` columns (degrees) then the attributes then ``geometry``
  (WKT, ``POINT (lon lat)``) for a point layer, the attributes then ``geometry`` for any
  other, and a ``.csvt`` beside it with the column types (GDAL's CSV driver: ``Point(Y)``
  and ``Point(X)`` make lat/lon the point geometry, ``WKT`` a line layer's);
- a KML placemark is named for what it is (``tree 12``: class and id) and styled by score
  in the bins and colours of the GeoPackage's QGIS style (qgis.score_bin); a KML layer
  without features is a Document holding its Schema, so its columns are still declared.

Every layer is EPSG:4326 (lon, lat). A write goes to a temporary folder beside the target
(files.make_staging_dir) and is moved into place with ``os.replace`` only once every file
is complete, so a crash or a full disk never leaves a half-written map behind; a failed
write is a RunError naming the file and why (the disk full, the name too long).

A CSV text cell that a spreadsheet would run as a formula (it starts with = + - @, tab or
CR: an image named ``=HYPERLINK(...).jpg``) is written with a leading ``'``
(files.spreadsheet_text) and read back without it. GeoJSON keeps no columns or geometry
type for a layer without features, and GDAL reads every KML layer's geometry type as
Unknown: ``read_layer`` gives such a layer of ours its columns back (``LAYER_COLUMNS``), so
an empty map reads as an empty map in every format.
"""

from __future__ import annotations

import contextlib
import os
import re
import sqlite3
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pyogrio
import pyogrio.errors
import shapely

from geograph_cli.errors import DataError, RunError, UsageError
from geograph_cli.export.qgis import SCORE_COLOURS, score_bin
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
_WRITE_ERRORS = (OSError, sqlite3.Error, ET.ParseError, pyogrio.errors.DataSourceError,
                 pyogrio.errors.DataLayerError, pyogrio.errors.FieldError,
                 pyogrio.errors.GeometryError, pyogrio.errors.FeatureError)
KML_NS = "http://www.opengis.net/kml/2.2"
# KML colours are aabbggrr; a missing score and a layer without scores are drawn grey.
_NO_SCORE_RGB = (150, 150, 150)
_PLAIN_RGB = {"Point": (60, 60, 60), "LineString": (120, 120, 120)}
_PLAIN_ALPHA = {"Point": 255, "LineString": 160}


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


def csvt_path(path: Path) -> Path:
    """The ``.csvt`` beside a CSV: its column types, which GDAL's CSV driver reads."""
    path = Path(path)
    return path.with_suffix(path.suffix + ("T" if path.suffix.isupper() else "t"))


def output_files(path: Path, layer_names: Sequence[str], all_layers: bool = False
                 ) -> list[Path]:
    """Every file write_layers writes for these layers: layer_paths' targets, and each
    CSV's ``.csvt``."""
    targets = sorted(set(layer_paths(path, layer_names, all_layers).values()))
    sidecars = [csvt_path(t) for t in targets if t.suffix.lower() == ".csv"]
    return sorted({*targets, *sidecars})


def write_layers(path: Path, layers: Mapping[str, gpd.GeoDataFrame], overwrite: bool = False,
                 all_layers: bool = False,
                 tables: Mapping[str, pd.DataFrame] | None = None) -> list[Path]:
    """Write layers to ``path`` by its suffix (see the module notes and layer_paths).

    tables: attribute tables without geometry (e.g. ``meta``, ``layer_styles``), written
    into a .gpkg after the layers and left out of single-layer formats. Returns the layer
    files written (a CSV's ``.csvt``, written beside it, is not listed). Raises UsageError
    for an existing target without overwrite, RunError when the writer fails (nothing is
    left behind then).
    """
    path = Path(path)
    for name in layers:
        if not _LAYER_NAME.match(name):
            raise ValueError(f"layer name {name!r} must be a plain identifier")
    targets = layer_paths(path, list(layers), all_layers)
    for target in output_files(path, list(layers), all_layers):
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
        written: dict[str, gpd.GeoDataFrame] = {}
        for name, target in targets.items():
            tmp = staged.setdefault(target, staging / target.name)
            if driver == "CSV":
                staged[csvt_path(target)] = csvt_path(tmp)
            frame = written[name] = _in_wgs84(layers[name])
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
            try:
                describe_columns(staging / path.name, {
                    name: (frame, layers[name].attrs.get(DESCRIPTIONS_ATTR))
                    for name, frame in written.items()})
            except _WRITE_ERRORS as exc:
                raise RunError(f"gpkg_data_columns: {write_failure(path, exc)}") from exc
        for target, tmp in staged.items():
            try:
                if tmp.is_file():
                    apply_umask(tmp, directory=False)
                os.replace(tmp, target)
            except OSError as exc:
                raise RunError(write_failure(target, exc)) from exc
        return sorted(set(targets.values()))
    finally:
        release_staging(staging)


def geometry_type(frame: gpd.GeoDataFrame, name: str) -> str:
    """The layer's one geometry type ("Point", "LineString"); for a layer without features
    the type its name has (LAYER_GEOMETRY); "Unknown" for mixed or unknown ones."""
    kinds = set(frame.geometry.geom_type.dropna())
    if len(kinds) == 1:
        return str(kinds.pop())
    return LAYER_GEOMETRY.get(name, "Unknown") if not kinds else "Unknown"


def _write_one(frame: gpd.GeoDataFrame, tmp: Path, name: str, driver: str) -> None:
    """One layer into tmp with the driver (tmp may already hold other GPKG layers)."""
    kind = geometry_type(frame, name)
    if driver == "CSV":
        table, types = _csv_frame(frame, kind)
        write_csv_frame(table, tmp)
        # GDAL reads the types as a CSV line; quoted, as its documentation writes them.
        csvt_path(tmp).write_bytes((",".join(f'"{t}"' for t in types) + "\r\n").encode())
    elif driver == "KML":
        _write_kml(frame, tmp, name, kind)
    elif driver == "FlatGeobuf":
        # No spatial index: it would reorder the features (ids are positions elsewhere).
        frame.to_file(tmp, layer=name, driver=driver, engine="pyogrio", SPATIAL_INDEX="NO",
                      geometry_type=kind)
    else:
        frame.to_file(tmp, layer=name, driver=driver, engine="pyogrio", geometry_type=kind)


def _csv_frame(frame: gpd.GeoDataFrame, kind: str) -> tuple[pd.DataFrame, list[str]]:
    """The CSV table and its .csvt types: lat, lon (degrees), the attributes and the WKT
    ``geometry`` for a point layer (kind "Point"); the attributes and ``geometry`` else."""
    attributes = pd.DataFrame(frame.drop(columns=frame.geometry.name))
    geometry = frame.geometry
    wkt = shapely.to_wkt(geometry.to_numpy(), rounding_precision=-1)
    types = [_csvt_type(attributes[column]) for column in attributes.columns]
    if kind == "Point":
        coords = pd.DataFrame({"lat": geometry.y.to_numpy(), "lon": geometry.x.to_numpy()},
                              index=frame.index)
        # lat/lon as GDAL's Point(Y)/Point(X) give the layer its point type even without
        # rows; the WKT column stays text there (two geometry columns would be two layers).
        return (pd.concat([coords, attributes], axis=1).assign(geometry=wkt),
                ["Point(Y)", "Point(X)", *types, "String"])
    return attributes.assign(geometry=wkt), [*types, "WKT"]


def _csvt_type(column: pd.Series) -> str:
    """A column's type as a .csvt names it."""
    kind = column.dtype.kind
    if kind in "iu":
        return "Integer64"
    if kind == "f":
        return "Real"
    if kind == "M":
        return "DateTime"
    return "String"


def _placemark_names(frame: gpd.GeoDataFrame) -> list[str] | None:
    """What each feature is, as a KML placemark's name: class and id for an object
    ("tree 12"), class and object for a detection, image and object for a ray, the image
    for a camera; None for a layer without such columns."""
    columns = set(frame.columns)

    def text(column: str) -> list[str]:
        return [str(v) for v in frame[column]]

    if {"class", "id"} <= columns:
        return [f"{c} {i}" for c, i in zip(text("class"), text("id"), strict=True)]
    if {"class", "object_id"} <= columns:
        return [f"{c} {o}" if int(o) >= 0 else f"{c} (no object)"
                for c, o in zip(text("class"), frame["object_id"], strict=True)]
    if {"image", "object_id"} <= columns:
        return [f"{i} -> {o}" for i, o in zip(text("image"), text("object_id"), strict=True)]
    if "image" in columns:
        return text("image")
    return None


def _write_kml(frame: gpd.GeoDataFrame, tmp: Path, name: str, kind: str) -> None:
    """The layer as KML (GDAL's writer), then named and styled (see the module notes)."""
    kml = frame.copy()
    # KML's schema has no 64-bit integers (GDAL would write them as strings).
    for column in kml.columns:
        if kml[column].dtype.kind in "iu":
            kml[column] = kml[column].astype(np.int32)
    names = _placemark_names(frame)
    if names is not None and "Name" not in kml.columns:
        kml.insert(0, "Name", names)  # GDAL's KML writer makes "Name" the <name>
    kml.to_file(tmp, layer=name, driver="KML", engine="pyogrio")
    tree = ET.parse(tmp)
    document = tree.getroot().find(_kml("Document"))
    if document is None:
        raise ET.ParseError(f"{tmp.name}: no KML Document")
    scores = score_bin(frame["score"]) if "score" in frame.columns else None
    _add_styles(document, scores, kind)
    if len(frame) == 0:
        _declare_empty_layer(document, kml.drop(columns=[c for c in ("Name", kml.geometry.name)
                                                         if c in kml.columns]), name)
    ET.register_namespace("", KML_NS)
    tree.write(tmp, encoding="utf-8", xml_declaration=True)


def _kml(tag: str) -> str:
    return f"{{{KML_NS}}}{tag}"


def _kml_colour(rgb: Sequence[int], alpha: int = 255) -> str:
    """KML's aabbggrr hex."""
    return f"{alpha:02x}{rgb[2]:02x}{rgb[1]:02x}{rgb[0]:02x}"


def _kml_style(style_id: str, rgb: Sequence[int], kind: str, alpha: int = 255
               ) -> ET.Element:
    """A shared <Style>: a tinted icon and a smaller label for points, a line for lines."""
    style = ET.Element(_kml("Style"), id=style_id)
    if kind == "LineString":
        line = ET.SubElement(style, _kml("LineStyle"))
        ET.SubElement(line, _kml("color")).text = _kml_colour(rgb, alpha)
        ET.SubElement(line, _kml("width")).text = "1.5"
    else:
        icon = ET.SubElement(style, _kml("IconStyle"))
        ET.SubElement(icon, _kml("color")).text = _kml_colour(rgb, alpha)
        ET.SubElement(icon, _kml("scale")).text = "0.8"
        label = ET.SubElement(style, _kml("LabelStyle"))
        ET.SubElement(label, _kml("scale")).text = "0.7"
    return style


def _add_styles(document: ET.Element, scores: np.ndarray | None, kind: str) -> None:
    """Shared styles at the top of the Document and a styleUrl on every Placemark, in
    feature order: score bins (qgis.score_bin) where the layer has a score, else one
    grey style. GDAL's own inline line style (red) is dropped, as it would win."""
    if scores is not None:
        styles = [_kml_style(f"score{i}", rgb, kind) for i, rgb in enumerate(SCORE_COLOURS)]
        styles.append(_kml_style("score-none", _NO_SCORE_RGB, kind))
        urls = [f"#score{b}" if b >= 0 else "#score-none" for b in scores]
    else:
        styles = [_kml_style("plain", _PLAIN_RGB.get(kind, _NO_SCORE_RGB), kind,
                             _PLAIN_ALPHA.get(kind, 255))]
        urls = None
    # KML orders a Document's styles before its Schema and features.
    first = next((i for i, child in enumerate(document)
                  if child.tag in {_kml(t) for t in ("Schema", "Folder", "Document",
                                                     "Placemark")}), len(document))
    for offset, style in enumerate(styles):
        style.tail = "\n"
        document.insert(first + offset, style)
    placemarks = list(document.iter(_kml("Placemark")))
    if urls is not None and len(urls) != len(placemarks):
        raise ET.ParseError(f"{len(placemarks)} placemarks for {len(urls)} features")
    for k, placemark in enumerate(placemarks):
        for inline in placemark.findall(_kml("Style")):
            placemark.remove(inline)
        # A Placemark's styleUrl follows its name and description.
        at = sum(1 for child in placemark if child.tag in (_kml("name"), _kml("description")))
        url = ET.Element(_kml("styleUrl"))
        url.text = urls[k] if urls is not None else "#plain"
        url.tail = "\n\t"
        placemark.insert(at, url)


_KML_TYPES = {"i": "int", "u": "int", "f": "float", "b": "bool"}


def _declare_empty_layer(document: ET.Element, attributes: pd.DataFrame, name: str) -> None:
    """GDAL writes a layer's Schema with its first feature: without one, the layer's
    Folder becomes a Document holding the Schema, where GDAL's reader finds the columns."""
    folder = document.find(_kml("Folder"))
    if folder is None or document.find(_kml("Schema")) is not None:
        return
    layer = ET.Element(_kml("Document"))
    ET.SubElement(layer, _kml("name")).text = name
    schema = ET.SubElement(layer, _kml("Schema"), name=name, id=name)
    for column in attributes.columns:
        ET.SubElement(schema, _kml("SimpleField"), name=str(column),
                      type=_KML_TYPES.get(attributes[column].dtype.kind, "string"))
    layer.tail = folder.tail
    document.insert(list(document).index(folder), layer)
    document.remove(folder)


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
            # "wkt": the geometry column's name in maps of earlier versions.
            wkt = next((c for c in ("geometry", "wkt") if c in table.columns), None)
            if {"lat", "lon"} <= set(table.columns):
                if wkt is not None:  # the same points as lat/lon
                    table = table.drop(columns=wkt)
                points = shapely.points(table.pop("lon").to_numpy(float),
                                        table.pop("lat").to_numpy(float))
                frame = gpd.GeoDataFrame(table, geometry=gpd.GeoSeries(points, crs=CRS))
            elif wkt is not None:
                text = table.pop(wkt)
                shapes = shapely.from_wkt(np.where(text.isna(), None, text.astype(str)))
                frame = gpd.GeoDataFrame(table, geometry=gpd.GeoSeries(shapes, crs=CRS))
            else:
                raise DataError("a map CSV needs lat and lon (or geometry) columns",
                                path=path)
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
# Each map layer's geometry type, which a layer without features cannot show by itself.
LAYER_GEOMETRY = {"objects": "Point", "detections": "Point", "cameras": "Point",
                  "rays": "LineString"}

# layer -> column -> (name, description): every column the map's layers have (the
# builders' above and the extra ones of mapping.layers), for a GeoPackage's
# gpkg_data_columns. The name is the field's alias in GIS tools; units in the description.
# A layer carries its own in frame.attrs[DESCRIPTIONS_ATTR] (mapping.layers sets the map's):
# the builders also make triangulate's layers, whose score means something else.
DESCRIPTIONS_ATTR = "column_descriptions"
_IMAGE = ("Image", "Image id: the photo's path relative to the mapped folder or DATA")
COLUMN_DESCRIPTIONS: dict[str, dict[str, tuple[str, str]]] = {
    "objects": {
        "id": ("Object id", "Object number in this map (0 to N-1); detections.object_id "
                            "and rays.object_id refer to it"),
        "class": ("Class", "Object class (a class name of the model, e.g. tree)"),
        "score": ("Evidence score", "Evidence score, 0 to 1: mean detection score x "
                                    "sqrt(views seen / views expected) x ray agreement"),
        "n_views": ("Views", "Number of images the object was detected in (count)"),
        "uncertainty_m": ("Uncertainty (m)", "1-sigma radial position uncertainty, metres; "
                                             "empty when unknown"),
        "expected_views": ("Expected views", "Number of mapped cameras whose field of view "
                                             "and visible range hold the object (count)"),
        "residual_m": ("Ray residual (m)", "RMS distance from the object to its bearing "
                                           "rays, metres"),
        "detection_score": ("Detection score", "Mean detector score of the object's "
                                               "detections, 0 to 1"),
    },
    "detections": {
        "image": _IMAGE,
        "class": ("Class", "Detected class (a class name of the model)"),
        "xmin": ("Box left (px)", "Box left edge, image pixels from the left"),
        "ymin": ("Box top (px)", "Box top edge, image pixels from the top"),
        "xmax": ("Box right (px)", "Box right edge, image pixels from the left"),
        "ymax": ("Box bottom (px)", "Box bottom edge, image pixels from the top"),
        "score": ("Detection score", "Detector confidence, 0 to 1"),
        "object_id": ("Object id", "objects.id of the object this detection belongs to; "
                                   "-1 when it belongs to none"),
        "image_path": ("Photo", "Absolute path of the photo file"),
    },
    "cameras": {
        "image": _IMAGE,
        "heading": ("Heading (deg)", "Camera heading, degrees clockwise from north "
                                     "(refined where the map refined it)"),
        "gps_lat": ("GPS latitude (deg)", "Latitude of the GPS fix as read, degrees "
                                          "(WGS 84)"),
        "gps_lon": ("GPS longitude (deg)", "Longitude of the GPS fix as read, degrees "
                                           "(WGS 84)"),
        "gps_heading": ("GPS heading (deg)", "Heading as read, degrees clockwise from "
                                             "north"),
        "shift_m": ("Position shift (m)", "Distance from the GPS fix to the mapped camera "
                                          "position, metres"),
        "heading_shift_deg": ("Heading shift (deg)", "Mapped heading minus the heading as "
                                                     "read, degrees (clockwise positive)"),
    },
    "rays": {
        "object_id": ("Object id", "objects.id of the object the ray points to"),
        "image": _IMAGE,
        "bearing_deg": ("Bearing (deg)", "Bearing from the camera to the detection, "
                                         "degrees clockwise from north"),
    },
}

_SCHEMA_DEFINITION = "http://www.geopackage.org/spec/#extension_schema"
# The GeoPackage schema extension's tables, as the standard defines them.
_SCHEMA_TABLES = """
CREATE TABLE IF NOT EXISTS gpkg_extensions (table_name TEXT, column_name TEXT,
  extension_name TEXT NOT NULL, definition TEXT NOT NULL, scope TEXT NOT NULL,
  CONSTRAINT ge_tce UNIQUE (table_name, column_name, extension_name));
CREATE TABLE IF NOT EXISTS gpkg_data_columns (table_name TEXT NOT NULL,
  column_name TEXT NOT NULL, name TEXT, title TEXT, description TEXT, mime_type TEXT,
  constraint_name TEXT, CONSTRAINT pk_gdc PRIMARY KEY (table_name, column_name),
  CONSTRAINT gdc_tn UNIQUE (table_name, name));
CREATE TABLE IF NOT EXISTS gpkg_data_column_constraints (constraint_name TEXT NOT NULL,
  constraint_type TEXT NOT NULL, value TEXT, min NUMERIC, min_is_inclusive BOOLEAN,
  max NUMERIC, max_is_inclusive BOOLEAN, description TEXT,
  CONSTRAINT gdcc_ntv UNIQUE (constraint_name, constraint_type, value));
"""


def describe_columns(gpkg: Path, layers: Mapping[str, tuple[gpd.GeoDataFrame,
                                                              Mapping[str, tuple[str, str]]
                                                              | None]]) -> int:
    """Rows in the GeoPackage's gpkg_data_columns (and the gpkg_schema extension's rows in
    gpkg_extensions) for the columns each layer's descriptions (column -> (name,
    description), or None) describe; the number of columns described (0: the file is
    left as it was)."""
    rows = [(name, column, *described[column])
            for name, (frame, described) in layers.items() if described
            for column in frame.columns
            if column != frame.geometry.name and column in described]
    if not rows:
        return 0
    with contextlib.closing(sqlite3.connect(gpkg)) as db, db:
        db.executescript(_SCHEMA_TABLES)
        db.executemany("INSERT OR REPLACE INTO gpkg_data_columns (table_name, column_name, "
                       "name, title, description) VALUES (?, ?, ?, ?, ?)",
                       [(t, c, n, n, d) for t, c, n, d in rows])
        for table in ("gpkg_data_columns", "gpkg_data_column_constraints"):
            db.execute("INSERT INTO gpkg_extensions (table_name, column_name, extension_name,"
                       " definition, scope) SELECT ?, NULL, 'gpkg_schema', ?, 'read-write' "
                       "WHERE NOT EXISTS (SELECT 1 FROM gpkg_extensions WHERE table_name = ? "
                       "AND column_name IS NULL AND extension_name = 'gpkg_schema')",
                       (table, _SCHEMA_DEFINITION, table))
    return len(rows)
