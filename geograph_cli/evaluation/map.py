"""A map against the truth (``geograph eval --haversine``): objects matched by distance.

``truth_objects`` reads a split's true objects (unique instance ids with a known position)
from a prepared dataset; ``read_map_objects`` the Point objects of a map file (EPSG:4326
degrees; a layer without a CRS is refused); ``evaluate_map`` matches them greedily in
score order at each threshold (metres) and gives precision, recall, F1 and the geo error
(haversine metres) of the matches within max_dist_m. A map with a ``class`` column is
matched within each class (a pole on a tree's place is a false positive), with figures per
class as well when there are several; ``any_class`` matches regardless of class, as the
single-class Pasadena protocol does. ``read_ignore_positions`` reads places where
unlabelled objects stand (``eval --ignore``): predictions of any class there count as
neither true nor false, like those on difficult objects.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from geograph_cli.errors import DataError
from geograph_cli.metrics.geo import (
    MapMetrics,
    Matching,
    PRCurve,
    map_metrics,
    match_greedy,
    near_any,
    precision_recall_curve,
)

if TYPE_CHECKING:  # geopandas loads when a map is read
    import geopandas as gpd

    from geograph_cli.data.index import PreparedDataset

CLASS_COLUMN = "class"  # the objects layer's class names (export.vector.objects_layer)
UNLABELLED = "unlabelled"  # the class of an ignored place (with_ignored): any class takes it


@dataclass(frozen=True)
class TruthObjects:
    """T true objects of a split: lat, lon (T,) degrees; difficult (T,) bool;
    instance_id (T,) the dataset's ids; class_name: T names."""

    lat: np.ndarray
    lon: np.ndarray
    difficult: np.ndarray
    instance_id: np.ndarray
    class_name: list[str]

    def __len__(self) -> int:
        return len(self.lat)


@dataclass(frozen=True)
class PredictedObjects:
    """P map objects: lat, lon, score (P,), read from a map file's objects layer;
    class_name: P names (None: the layer names no class; an entry None: that object's
    class cell is empty)."""

    lat: np.ndarray
    lon: np.ndarray
    score: np.ndarray
    path: Path
    class_name: list[str | None] | None = None

    def __len__(self) -> int:
        return len(self.lat)


def split_image_ids(dataset: PreparedDataset, split: str | None) -> set[str]:
    """Image ids of a split: the images of its scenes and the cameras tagged with it."""
    if split is None:
        return set(dataset.cameras)
    ids = {i for s in dataset.scenes_in(split) for i in s.image_ids}
    ids |= {i for i, c in dataset.cameras.items() if c.split == split}
    return ids


def map_split(path: Path) -> str | None:
    """The split a map was made from, as its GeoPackage ``meta`` records it: a split
    name, 'all' (the whole input) or None when the map does not say (another format, an
    older map or another tool's)."""
    import json

    from geograph_cli.export.vector import read_meta

    try:
        settings = json.loads(read_meta(path).get("options", "null"))
    except ValueError:
        return None
    if not isinstance(settings, dict) or settings.get("split", "") == "":
        return None
    return "all" if settings["split"] is None else str(settings["split"])


def _degrees(lat: object, lon: object) -> tuple[float, float] | None:
    """(lat, lon) as floats when they are finite numbers in -90..90 and -180..180."""
    try:
        la, lo = float(lat), float(lon)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    if not (np.isfinite(la) and np.isfinite(lo) and abs(la) <= 90.0 and abs(lo) <= 180.0):
        return None
    return la, lo


def _is_nan_pair(lat: object, lon: object) -> bool:
    return isinstance(lat, float) and isinstance(lon, float) and np.isnan(lat) and np.isnan(lon)


def truth_objects(dataset: PreparedDataset, split: str | None,
                  classes: set[str] | None = None,
                  warn: Callable[[str], None] | None = None) -> TruthObjects:
    """The true objects seen in a split's images: unique instance ids with a known position.

    An object's position is the mean of its annotations' positions (they agree in every
    supported format); it is difficult when all its annotations in the split are. An
    annotation whose position is not a finite latitude and longitude is left out, counted
    in one warn(message). DataError when the split has no image or no object with a known
    position.
    """
    ids = split_image_ids(dataset, split)
    if not ids:
        raise DataError(f"no images in split {split!r}", path=dataset.root)
    found: dict[int, list] = {}
    bad = 0
    for image_id in sorted(ids):
        for ann in dataset.annotations.get(image_id, []):
            if ann.instance_id < 0 or (classes is not None and ann.class_name not in classes):
                continue
            place = _degrees(ann.obj_lat, ann.obj_lon)
            if place is None:
                # A missing position (nan) is an object of unknown place, as formats without
                # positions give; anything else unusable is a damaged truth, said once.
                bad += not _is_nan_pair(ann.obj_lat, ann.obj_lon)
                continue
            found.setdefault(int(ann.instance_id), []).append(ann)
    if bad and warn is not None:
        warn(f"{dataset.root}: {bad} true annotation(s) skipped: their object positions are "
             "not finite or not a latitude in -90..90 and a longitude in -180..180")
    if not found:
        raise DataError(f"split {split or 'all'!r} has no object with an instance id and a "
                        "known position to score against", path=dataset.root)
    keys = sorted(found)
    lat = np.array([np.mean([a.obj_lat for a in found[k]]) for k in keys])
    lon = np.array([np.mean([a.obj_lon for a in found[k]]) for k in keys])
    difficult = np.array([all(a.difficult for a in found[k]) for k in keys], dtype=bool)
    return TruthObjects(lat, lon, difficult, np.array(keys, dtype=np.int64),
                        [found[k][0].class_name for k in keys])


def read_map_objects(path: Path, layer: str = "objects", score_column: str = "score",
                     warn: Callable[[str], None] | None = None) -> PredictedObjects:
    """The Point objects of a map (.gpkg layer ``layer``, or a single-layer .geojson, .fgb,
    .csv or .kml file) in degrees.

    A layer in another CRS is reprojected to EPSG:4326; one without a CRS is refused (its
    coordinates could be anything). DataError naming the file for a missing layer or
    score column. Rows that cannot be scored (no geometry, not a point, coordinates that
    are not finite or not a latitude and longitude, a score that is not a finite number)
    are skipped and counted by reason in one warn(message); DataError when that leaves
    none of a layer that had rows (an empty layer is an empty map).
    """
    import geopandas as gpd
    import pyogrio

    path = Path(path)
    if not path.is_file():
        raise DataError("map file not found", path=path)
    from geograph_cli.export.vector import SUFFIXES, read_layer

    suffix = path.suffix.lower()
    if suffix not in (*SUFFIXES, ".json"):
        raise DataError(f"unsupported map format {path.suffix or '(none)'} (use "
                        f"{', '.join(SUFFIXES)})", path=path)
    if suffix in (".csv", ".kml", ".fgb", ".geojson"):  # the formats our writer shapes
        frame = read_layer(path)
    else:
        try:
            layers = [str(n) for n in pyogrio.list_layers(path)[:, 0]]
        except Exception as exc:  # pyogrio raises several error types for unreadable files
            raise DataError(f"not a readable map ({exc.__class__.__name__})",
                            path=path) from exc
        if suffix == ".gpkg" and layer not in layers:
            raise DataError(f"no layer {layer!r} (layers: {', '.join(layers) or 'none'})",
                            path=path)
        try:
            frame = gpd.read_file(path, layer=layer if suffix == ".gpkg" else None,
                                  engine="pyogrio")
        except Exception as exc:
            raise DataError(f"cannot read layer {layer!r} ({exc.__class__.__name__})",
                            path=path) from exc
    if not isinstance(frame, gpd.GeoDataFrame) or "geometry" not in dir(frame) \
            or frame.geometry.name not in frame.columns:
        raise DataError(f"layer {layer!r} has no geometry column (a table, not a map layer)",
                        path=path)
    if score_column not in frame.columns:
        raise DataError(f"layer {layer!r} has no {score_column!r} column (columns: "
                        f"{', '.join(c for c in frame.columns if c != 'geometry') or 'none'})",
                        path=path)
    if len(frame) and frame.crs is None:
        raise DataError(f"layer {layer!r} has no coordinate reference system; write it "
                        "in EPSG:4326 or with its CRS", path=path)
    if len(frame) and frame.crs.to_epsg() != 4326:
        try:
            frame = frame.to_crs("EPSG:4326")
        except Exception as exc:  # pyproj raises its own types for an unusable CRS
            raise DataError(f"layer {layer!r} cannot be put in EPSG:4326 "
                            f"({exc.__class__.__name__})", path=path) from exc
    usable, lat, lon, score, skipped = _usable_rows(frame, score_column)
    total = len(frame)
    if skipped and not usable.any():
        raise DataError(f"layer {layer!r} has no usable object: all {total} skipped "
                        f"({_counted(skipped)})", path=path)
    if skipped and warn is not None:
        warn(f"{path}: {total - int(usable.sum())} of {total} object(s) skipped "
             f"({_counted(skipped)})")
    frame = frame[usable]
    names = ([_class_name(c) for c in frame[CLASS_COLUMN]] if CLASS_COLUMN in frame.columns
             else None)
    return PredictedObjects(lat[usable], lon[usable], score[usable], path, names)


def _counted(reasons: dict[str, int]) -> str:
    return ", ".join(f"{n} {why}" for why, n in reasons.items())


def _usable_rows(frame: gpd.GeoDataFrame, score_column: str
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Which rows of a map layer (in EPSG:4326) can be scored: a point at a finite
    latitude in -90..90 and longitude in -180..180 with a finite number as its score.
    Returns (usable (R,) bool, lat, lon, score (R,) with nan where unusable, the count of
    rows skipped per reason), so that one bad row costs that row, not the map."""
    import pandas as pd

    n = len(frame)
    reasons: dict[str, int] = {}

    def skip(rows: np.ndarray, why: str) -> None:
        count = int(rows.sum())
        if count:
            reasons[why] = reasons.get(why, 0) + count

    geom = frame.geometry
    missing = np.asarray(geom.isna() | geom.is_empty, dtype=bool) if n else np.zeros(0, bool)
    kinds = np.asarray(geom.geom_type.fillna(""), dtype=object) if n else np.zeros(0, object)
    point = ~missing & (kinds == "Point")
    skip(missing, "without geometry")
    for kind in sorted(set(kinds[~missing & ~point])):
        skip(~missing & (kinds == kind), f"{kind} geometry, not points")
    lat, lon = np.full(n, np.nan), np.full(n, np.nan)
    if point.any():
        lat[point] = np.asarray(geom[point].y, dtype=float)
        lon[point] = np.asarray(geom[point].x, dtype=float)
    finite = np.isfinite(lat) & np.isfinite(lon)
    skip(point & ~finite, "with non-finite coordinates")
    inside = finite & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
    skip(point & finite & ~inside, "outside latitude -90..90, longitude -180..180")
    raw = frame[score_column]
    score = np.asarray(pd.to_numeric(raw, errors="coerce"), dtype=float) if n \
        else np.zeros(0)
    number = np.isfinite(score)
    text = np.asarray(raw.map(lambda v: isinstance(v, str) and v.strip() != ""), dtype=bool) \
        if n else np.zeros(0, bool)
    skip(inside & ~number & text, f"with a {score_column!r} that is not a number")
    skip(inside & ~number & ~text, f"with a missing or non-finite {score_column!r}")
    return inside & number, lat, lon, score, reasons


def _class_name(value: object) -> str | None:
    """A class cell as text; None for an empty or missing one."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return None
    text = str(value).strip()
    return text or None


@dataclass(frozen=True)
class MapEvaluation:
    """A map scored against the truth: metrics (MapMetrics), the matching at the error
    threshold, and a precision/recall curve per threshold (metres -> PRCurve); truth holds
    the ignored places too (instance id -1) when there are any."""

    metrics: MapMetrics
    matching: Matching
    curves: dict[float, PRCurve]
    pred: PredictedObjects
    truth: TruthObjects
    ignored_positions: int = 0  # unlabelled places near the map taken as ignore objects
    by_class: bool = False  # whether objects matched within their class
    per_class: dict[str, MapMetrics] = field(default_factory=dict)  # with several classes


def read_ignore_positions(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(lat, lon) degrees of the rows of a CSV with lat and lon columns: places where an
    object stands that carries no label. With a `labelled` column (a ``geograph synth``
    city's truth/objects.csv as it is) only its rows with labelled 0 count. DataError
    naming the file and line for a missing column or a value that is not a number."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"cannot read it as CSV ({exc})", path=path) from None
    missing = [c for c in ("lat", "lon") if c not in fields]
    if missing:
        raise DataError(f"needs columns lat and lon (missing: {', '.join(missing)})",
                        path=path)
    lat, lon = [], []
    for line, row in enumerate(rows, start=2):
        try:
            if "labelled" in row and int(float(row["labelled"])) != 0:
                continue
            la, lo = float(row["lat"]), float(row["lon"])
        except (TypeError, ValueError):
            raise DataError(f"line {line}: lat, lon and labelled must be numbers",
                            path=path) from None
        if not (-90.0 <= la <= 90.0 and -180.0 <= lo <= 180.0):
            raise DataError(f"line {line}: ({la}, {lo}) is not a latitude, longitude",
                            path=path)
        lat.append(la)
        lon.append(lo)
    return np.array(lat, dtype=float), np.array(lon, dtype=float)


def with_ignored(truth: TruthObjects, lat: np.ndarray, lon: np.ndarray) -> TruthObjects:
    """The truth with positions (lat, lon degrees) where predictions are neither true nor
    false: added as difficult objects (metrics.geo's ignore rule), instance id -1."""
    n = len(lat)
    return TruthObjects(np.concatenate([truth.lat, lat]), np.concatenate([truth.lon, lon]),
                        np.concatenate([truth.difficult, np.ones(n, dtype=bool)]),
                        np.concatenate([truth.instance_id, np.full(n, -1, np.int64)]),
                        [*truth.class_name, *([UNLABELLED] * n)])


def class_codes(pred: PredictedObjects, truth: TruthObjects
                ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Integer class codes of predictions (P,) and true objects (T,) and the names they
    index: the truth's classes first, then the map's others (which match nothing); an
    ignored place (instance id -1) is -1, taken by any class. DataError when the map's
    classes share none of the truth's (most likely names that differ, e.g. 'trees' for
    'tree')."""
    assert pred.class_name is not None
    unnamed = sum(c is None for c in pred.class_name)
    if unnamed:
        raise DataError(f"{unnamed} object(s) have an empty {CLASS_COLUMN!r}; fill it or give "
                        "--any-class to match objects regardless of class", path=pred.path)
    true_names = sorted({c for c, i in zip(truth.class_name, truth.instance_id, strict=True)
                         if i >= 0})
    map_names = sorted({str(c) for c in pred.class_name})
    if map_names and true_names and not set(map_names) & set(true_names):
        raise DataError(f"the map's classes ({', '.join(map_names)}) share none of the "
                        f"truth's ({', '.join(true_names)}); give --any-class to match "
                        "objects regardless of class", path=pred.path)
    names = true_names + [c for c in map_names if c not in true_names]
    code = {c: k for k, c in enumerate(names)}
    pred_code = np.array([code[str(c)] for c in pred.class_name], dtype=np.int64)
    true_code = np.array([code[c] if i >= 0 else -1
                          for c, i in zip(truth.class_name, truth.instance_id, strict=True)],
                         dtype=np.int64)
    return pred_code, true_code, names


def _scored(pred_lat: np.ndarray, pred_lon: np.ndarray, pred_score: np.ndarray,
            truth: TruthObjects, keep_true: np.ndarray, thresholds: tuple[float, ...],
            max_dist_m: float, codes: tuple[np.ndarray, np.ndarray] | None) -> MapMetrics:
    """map_metrics of predictions against the true objects where keep_true (T,) bool; the
    ignored places (instance id -1) they hold are left out of the true counts."""
    pred_class, true_class = (None, None) if codes is None else (codes[0], codes[1][keep_true])
    metrics = map_metrics(pred_lat, pred_lon, pred_score, truth.lat[keep_true],
                          truth.lon[keep_true], truth.difficult[keep_true], thresholds,
                          max_dist_m, pred_class, true_class)
    ignored = int(np.sum(truth.instance_id[keep_true] < 0))
    return replace(metrics, n_true=metrics.n_true - ignored,
                   n_difficult=metrics.n_difficult - ignored)


def evaluate_map(pred: PredictedObjects, truth: TruthObjects,
                 thresholds: tuple[float, ...] = (2.0, 4.0, 8.0), max_dist_m: float = 4.0,
                 any_class: bool = False) -> MapEvaluation:
    """Greedy score-order matching at each threshold (metrics.geo, the Pasadena trees
    protocol) and the geo error of the matches within max_dist_m (metres); within each
    class when the map names classes and any_class is False, with per-class metrics where
    map and truth hold two or more classes. Ignored places (instance id -1, with_ignored)
    count in no true total."""
    coded = None if any_class or pred.class_name is None else class_codes(pred, truth)
    codes = None if coded is None else (coded[0], coded[1])
    pred_class, true_class = (None, None) if codes is None else codes
    everything = np.ones(len(truth), dtype=bool)
    metrics = _scored(pred.lat, pred.lon, pred.score, truth, everything, thresholds,
                      max_dist_m, codes)
    curves = {float(t): precision_recall_curve(
        match_greedy(pred.lat, pred.lon, pred.score, truth.lat, truth.lon, truth.difficult,
                     float(t), pred_class, true_class), pred.score) for t in thresholds}
    matching = match_greedy(pred.lat, pred.lon, pred.score, truth.lat, truth.lon,
                            truth.difficult, max_dist_m, pred_class, true_class)
    per_class: dict[str, MapMetrics] = {}
    if coded is not None and len(coded[2]) > 1:
        pred_code, true_code, names = coded
        for k, name in enumerate(names):
            p = pred_code == k
            t = (true_code == k) | (true_code < 0)
            per_class[name] = _scored(pred.lat[p], pred.lon[p], pred.score[p], truth, t,
                                      thresholds, max_dist_m, (pred_code[p], true_code))
    return MapEvaluation(metrics, matching, curves, pred, truth, by_class=coded is not None,
                         per_class=per_class)


def evaluate_map_file(pred: Path, truth: Path, split: str | None, max_dist_m: float,
                      ignore: Path | None = None, any_class: bool = False,
                      warn: Callable[[str], None] | None = None) -> MapEvaluation:
    """``geograph eval --haversine``: a map file's objects against a prepared dataset's true
    objects of split, at 2, 4 and 8 m and max_dist_m (metres), within each class unless
    any_class (evaluate_map); ignore: a CSV of unlabelled positions (read_ignore_positions)
    whose predictions count neither way. The counts in the metrics are the dataset's own
    objects'; ignored_positions says how many ignore positions lay within the widest
    threshold of a prediction (the others cannot matter). warn(message) hears the map
    rows and true annotations skipped as unusable."""
    from geograph_cli.data.index import PreparedDataset

    predicted = read_map_objects(pred, warn=warn)
    truth_set = truth_objects(PreparedDataset.open(truth), split, warn=warn)
    thresholds = tuple(sorted({2.0, 4.0, 8.0, float(max_dist_m)}))
    if ignore is None:
        return evaluate_map(predicted, truth_set, thresholds, max_dist_m, any_class)
    lat, lon = read_ignore_positions(ignore)
    near = near_any(lat, lon, predicted.lat, predicted.lon, max(thresholds))
    ev = evaluate_map(predicted, with_ignored(truth_set, lat[near], lon[near]), thresholds,
                      max_dist_m, any_class)
    return replace(ev, ignored_positions=int(near.sum()))
