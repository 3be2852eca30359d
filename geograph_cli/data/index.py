"""The prepared index: one GeoPackage that every later step (group, train, map, eval) reads.

Layers of ``DATA/index.gpkg`` (all geometry in EPSG:4326, longitude/latitude degrees):
- ``cameras``: Point at the camera; image_id, image_path (relative to DATA when the image
  lies inside it, else absolute), heading_deg, camera (camera model dict as JSON text),
  height_m, split, heading_ref, source.
- ``annotations``: Point at the object's true location (null geometry when unknown);
  image_id, xmin, ymin, xmax, ymax (pixels), class_name, instance_id (-1 = none), difficult.
- ``scenes``: MultiPoint of the scene's cameras; scene_id, image_ids (JSON list), split, source.
- ``meta``: a key/value attribute table (format_version, classes, created_by, ...).

It opens in QGIS or ``geopandas.read_file(path, layer="cameras")``. Every write goes to a
temporary file beside the index and is renamed over it, so a reader never sees half a file;
a write that fails (the disk full) is a RunError naming the index. A GeoPackage holds
UTF-8 text only: ``drop_undecodable`` takes the images whose file name is not UTF-8 out
of a reader's records, as skipped items, before they reach it.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import geopandas as gpd
import pandas as pd
import pyogrio
import pyogrio.errors
from shapely.geometry import MultiPoint, Point

from geograph_cli import __version__
from geograph_cli.data.records import (
    AnnotationRecord,
    CameraRecord,
    DatasetRecords,
    SceneRecord,
    SkippedItem,
)
from geograph_cli.errors import DataError, RunError
from geograph_cli.files import printable, release_staging, undecodable, write_failure

INDEX_NAME = "index.gpkg"
FORMAT_VERSION = 1
CRS = "EPSG:4326"
NOT_UTF8 = "not UTF-8"  # the skip reason's category (the summary counts it)
_WRITE_ERRORS = (OSError, pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError,
                 pyogrio.errors.FieldError, pyogrio.errors.GeometryError,
                 pyogrio.errors.FeatureError)


def drop_undecodable(records: DatasetRecords, strict: bool = False) -> int:
    """Move the cameras whose image id or path is not UTF-8 (a file name from another
    system: Python keeps its bytes as lone surrogates) to records.skipped, with their
    annotations and scene memberships; annotations whose class name is not UTF-8 too.
    strict: DataError naming the first instead. Returns how many items were dropped."""
    def refuse(path: str, what: str) -> None:
        if strict:
            raise DataError(f"{what} is not valid UTF-8: rename it", path=printable(path))
        records.skipped.append(SkippedItem(printable(path), f"{NOT_UTF8}: {what} (rename "
                                                            "it to use it)"))

    before = len(records.skipped)
    bad_images = set()
    kept = []
    for cam in records.cameras:
        if undecodable(cam.image_id) or undecodable(cam.image_path):
            bad_images.add(cam.image_id)
            refuse(cam.image_path, "the file name")
        else:
            kept.append(cam)
    records.cameras = kept
    annotations = []
    for ann in records.annotations:
        if ann.image_id in bad_images or undecodable(ann.image_id):
            continue
        if undecodable(ann.class_name):
            refuse(ann.image_id, f"the class name {printable(ann.class_name)!r}")
            continue
        annotations.append(ann)
    records.annotations = annotations
    scenes = []
    for scene in records.scenes:
        members = [i for i in scene.image_ids if i not in bad_images and not undecodable(i)]
        if members and not undecodable(scene.scene_id):
            scenes.append(SceneRecord(scene.scene_id, members, scene.split, scene.source)
                          if len(members) < len(scene.image_ids) else scene)
    records.scenes = scenes
    records.notes = [printable(note) for note in records.notes]  # they may name the files
    return len(records.skipped) - before


def _cameras_frame(cameras: Sequence[CameraRecord]) -> gpd.GeoDataFrame:
    data = {
        "image_id": [c.image_id for c in cameras],
        "image_path": [c.image_path for c in cameras],
        "heading_deg": pd.Series([c.heading_deg for c in cameras], dtype="float64"),
        "camera": [json.dumps(c.camera, sort_keys=True) for c in cameras],
        "height_m": pd.Series([c.height_m for c in cameras], dtype="float64"),
        "split": [c.split for c in cameras],
        "heading_ref": [c.heading_ref for c in cameras],
        "source": [c.source for c in cameras],
    }
    geometry = [Point(c.lon, c.lat) for c in cameras]
    return gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(geometry, crs=CRS), crs=CRS)


def _annotations_frame(annotations: Sequence[AnnotationRecord]) -> gpd.GeoDataFrame:
    data = {
        "image_id": [a.image_id for a in annotations],
        "xmin": pd.Series([a.box[0] for a in annotations], dtype="float64"),
        "ymin": pd.Series([a.box[1] for a in annotations], dtype="float64"),
        "xmax": pd.Series([a.box[2] for a in annotations], dtype="float64"),
        "ymax": pd.Series([a.box[3] for a in annotations], dtype="float64"),
        "class_name": [a.class_name for a in annotations],
        "instance_id": pd.Series([a.instance_id for a in annotations], dtype="int64"),
        "difficult": pd.Series([bool(a.difficult) for a in annotations], dtype="bool"),
    }
    geometry = [
        None if math.isnan(a.obj_lat) or math.isnan(a.obj_lon) else Point(a.obj_lon, a.obj_lat)
        for a in annotations
    ]
    return gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(geometry, crs=CRS), crs=CRS)


def _scenes_frame(scenes: Sequence[SceneRecord],
                  positions: dict[str, tuple[float, float]]) -> gpd.GeoDataFrame:
    data = {
        "scene_id": [s.scene_id for s in scenes],
        "image_ids": [json.dumps(list(s.image_ids)) for s in scenes],
        "split": [s.split for s in scenes],
        "source": [s.source for s in scenes],
    }
    geometry = []
    for s in scenes:
        points = [positions[i] for i in s.image_ids if i in positions]
        geometry.append(MultiPoint(points) if points else None)
    return gpd.GeoDataFrame(data, geometry=gpd.GeoSeries(geometry, crs=CRS), crs=CRS)


def _meta_frame(meta: dict[str, str]) -> pd.DataFrame:
    return pd.DataFrame({"key": list(meta), "value": [meta[k] for k in meta]})


def _write_gpkg(path: Path, records: DatasetRecords, meta: dict[str, str]) -> None:
    positions = {c.image_id: (c.lon, c.lat) for c in records.cameras}
    layers = [
        ("cameras", _cameras_frame(records.cameras), "Point"),
        ("annotations", _annotations_frame(records.annotations), "Point"),
        ("scenes", _scenes_frame(records.scenes, positions), "MultiPoint"),
    ]
    for name, frame, geometry_type in layers:
        pyogrio.write_dataframe(frame, path, layer=name, driver="GPKG",
                                geometry_type=geometry_type, promote_to_multi=False)
    pyogrio.write_dataframe(_meta_frame(meta), path, layer="meta", driver="GPKG")


def _atomic_write(out_dir: Path, records: DatasetRecords, meta: dict[str, str],
                  shown_as: Path | None = None) -> Path:
    target = out_dir / INDEX_NAME
    tmp = None
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        # GDAL's GPKG driver wants the .gpkg suffix (and to create the file itself).
        fd, name = tempfile.mkstemp(prefix=".index-tmp-", suffix=".gpkg", dir=out_dir)
        os.close(fd)
        tmp = Path(name)
        tmp.unlink()
        _write_gpkg(tmp, records, meta)
        os.replace(tmp, target)
    except _WRITE_ERRORS as exc:
        raise RunError(write_failure(shown_as or target, exc)) from exc
    finally:
        if tmp is not None:
            for leftover in (tmp, tmp.with_name(tmp.name + "-journal"),
                             tmp.with_name(tmp.name + "-wal")):
                release_staging(leftover)
    return target


def write_index(records: DatasetRecords, out_dir: Path, classes: list[str],
                extra_meta: dict[str, str] | None = None,
                shown_as: Path | None = None) -> Path:
    """Write records as ``out_dir/index.gpkg`` (temp file, then renamed); returns its path.

    classes: the class names in model order (class index = position). extra_meta: further
    key/value pairs for the meta table (source format, notes). RunError naming the index
    (shown_as: the name to give it, when out_dir is a staging folder) if it cannot be
    written.
    """
    meta = {
        "format_version": str(FORMAT_VERSION),
        "classes": json.dumps(list(classes)),
        "created_by": f"geograph {__version__}",
    }
    meta.update(extra_meta or {})
    meta = {key: printable(value) for key, value in meta.items()}  # SRC's own name too
    return _atomic_write(Path(out_dir), records, meta, shown_as)


def _read_layer(path: Path, layer: str) -> gpd.GeoDataFrame | pd.DataFrame:
    try:
        return pyogrio.read_dataframe(path, layer=layer)
    except Exception as exc:  # pyogrio raises several DataSource/Layer error types
        raise DataError(f"cannot read layer {layer!r} of the index ({exc})", path=path) from exc


def _point_latlon(geom: object) -> tuple[float, float]:
    if geom is None or getattr(geom, "is_empty", True):
        return math.nan, math.nan
    return float(geom.y), float(geom.x)  # type: ignore[attr-defined]


def _cameras_from(frame: gpd.GeoDataFrame) -> dict[str, CameraRecord]:
    cameras: dict[str, CameraRecord] = {}
    for row in frame.itertuples(index=False):
        lat, lon = _point_latlon(row.geometry)
        cameras[str(row.image_id)] = CameraRecord(
            image_id=str(row.image_id), image_path=str(row.image_path), lat=lat, lon=lon,
            heading_deg=float(row.heading_deg), camera=json.loads(row.camera),
            height_m=float(row.height_m), split=str(row.split or ""),
            heading_ref=str(row.heading_ref or ""), source=str(row.source or ""),
        )
    return cameras


def _annotations_from(frame: gpd.GeoDataFrame) -> list[AnnotationRecord]:
    annotations = []
    for row in frame.itertuples(index=False):
        lat, lon = _point_latlon(row.geometry)
        annotations.append(AnnotationRecord(
            image_id=str(row.image_id),
            box=(float(row.xmin), float(row.ymin), float(row.xmax), float(row.ymax)),
            class_name=str(row.class_name), instance_id=int(row.instance_id),
            difficult=bool(row.difficult), obj_lat=lat, obj_lon=lon,
        ))
    return annotations


def _scenes_from(frame: gpd.GeoDataFrame) -> list[SceneRecord]:
    return [
        SceneRecord(scene_id=str(row.scene_id),
                    image_ids=[str(i) for i in json.loads(row.image_ids)],
                    split=str(row.split or ""), source=str(row.source or ""))
        for row in frame.itertuples(index=False)
    ]


@dataclass
class PreparedDataset:
    """A prepared dataset folder, read into memory.

    root: the DATA folder; cameras: by image id; annotations: by image id (every camera has
    a list, maybe empty); scenes: all scenes; classes: class names in model order;
    meta: the index's key/value table.
    """

    root: Path
    cameras: dict[str, CameraRecord]
    annotations: dict[str, list[AnnotationRecord]]
    scenes: list[SceneRecord]
    classes: list[str]
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def index_path(self) -> Path:
        return self.root / INDEX_NAME

    @classmethod
    def open(cls, data_dir: Path) -> PreparedDataset:
        """Read ``data_dir/index.gpkg``; DataError if missing, unreadable or of another version."""
        root = Path(data_dir).resolve()
        path = root / INDEX_NAME
        if not path.is_file():
            raise DataError(f"no {INDEX_NAME} here: not a prepared dataset "
                            "(run 'geograph prepare SRC --out DATA' first)", path=root)
        try:
            layers = set(pyogrio.list_layers(path)[:, 0])
        except Exception as exc:
            raise DataError(f"not a readable GeoPackage ({exc})", path=path) from exc
        missing = {"cameras", "annotations", "scenes", "meta"} - layers
        if missing:
            raise DataError(f"index lacks layer(s) {', '.join(sorted(missing))}", path=path)
        try:  # the one boundary for a damaged or hand-edited index
            meta_frame = _read_layer(path, "meta")
            meta = {str(k): str(v)
                    for k, v in zip(meta_frame["key"], meta_frame["value"], strict=True)}
            version = meta.get("format_version")
            if version != str(FORMAT_VERSION):
                raise DataError(f"index format version {version} is not the supported "
                                f"version {FORMAT_VERSION} (prepare the dataset again)",
                                path=path)
            cameras = _cameras_from(_read_layer(path, "cameras"))
            annotations: dict[str, list[AnnotationRecord]] = {i: [] for i in cameras}
            for ann in _annotations_from(_read_layer(path, "annotations")):
                annotations.setdefault(ann.image_id, []).append(ann)
            scenes = _scenes_from(_read_layer(path, "scenes"))
            classes = [str(c) for c in json.loads(meta.get("classes", "[]"))]
        except (ValueError, TypeError, KeyError, AttributeError, OverflowError,
                RecursionError) as exc:  # a column missing, JSON text that does not parse
            raise DataError(f"damaged index ({type(exc).__name__}: {str(exc)[:200]}); "
                            "prepare the dataset again", path=path) from None
        return cls(root=root, cameras=cameras, annotations=annotations, scenes=scenes,
                   classes=classes, meta=meta)

    def image_path(self, image_id: str) -> Path:
        """The absolute path of an image (KeyError for an unknown id)."""
        stored = Path(self.cameras[image_id].image_path)
        return stored if stored.is_absolute() else (self.root / stored).resolve()

    def scenes_in(self, split: str | None) -> list[SceneRecord]:
        """Scenes of one split ('train', 'val', 'test', ...) or all scenes for None."""
        if split is None:
            return list(self.scenes)
        return [s for s in self.scenes if s.split == split]

    def records(self) -> DatasetRecords:
        """Everything as DatasetRecords (annotations flattened in camera order)."""
        annotations = [a for i in self.cameras for a in self.annotations.get(i, [])]
        return DatasetRecords(cameras=list(self.cameras.values()), annotations=annotations,
                              scenes=list(self.scenes))

    def replace_scenes(self, scenes: Sequence[SceneRecord], source: str) -> None:
        """Replace every scene whose source is ``source`` by ``scenes`` (others stay).

        The new scenes are tagged with ``source``; the index is rewritten atomically.
        """
        kept = [s for s in self.scenes if s.source != source]
        added = [SceneRecord(s.scene_id, list(s.image_ids), s.split, source) for s in scenes]
        unknown = sorted({i for s in added for i in s.image_ids} - set(self.cameras))
        if unknown:
            raise DataError(f"scene refers to unknown image id(s) {', '.join(unknown[:5])}",
                            path=self.index_path)
        self.scenes = kept + added
        _atomic_write(self.root, self.records(), self.meta)
