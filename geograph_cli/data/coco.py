"""Reader for the COCO variant with camera poses (Mapillary signs subset; ``synth --kind dashcam``).

Layout: ``annotations/*.json`` and ``images/<file_name>`` (or ``<file_name>`` beside the
json's folder). Per image: ``pano_lat``, ``pano_lng``, a heading (``projection.pano_yaw_deg``,
``projection.heading_deg`` or a plain ``heading``) and a camera model (``projection.type``
'equirectangular' or 'perspective' with ``hfov_deg``; without a projection a 2:1 image is
taken as a panorama). Per annotation: ``bbox`` xywh pixels, ``category_id``,
``detection_key`` (instance id; 99 or absent = none), ``obj_lat``/``obj_lng`` (may be null).
Scenes come from a top-level ``scenes`` list, else from images' ``scene_id``.

The image id is the ``file_name`` without its extension (unique across json files).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from geograph_cli.data.imageinfo import SkipLog, image_size
from geograph_cli.data.records import (
    NO_INSTANCE,
    AnnotationRecord,
    CameraRecord,
    DatasetRecords,
    SceneRecord,
)
from geograph_cli.errors import DataError
from geograph_cli.geometry import Equirectangular, Pinhole

NO_DETECTION_KEY = 99  # the format's "no instance" marker
# The project default (DESIGN.md); an image entry's "camera_height_m" overrides it.
CAMERA_HEIGHT_M = 3.0
BOX_TOLERANCE_PX = 1.0
SOURCE = "coco"


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def _heading(image: dict[str, Any], projection: dict[str, Any]) -> float | None:
    for value in (projection.get("pano_yaw_deg"), projection.get("heading_deg"),
                  image.get("heading_deg"), image.get("heading")):
        heading = _number(value)
        if heading is not None:
            return heading % 360.0
    return None


def _camera_model(image: dict[str, Any], projection: dict[str, Any], width: int,
                  height: int) -> tuple[dict[str, Any] | None, str]:
    """(camera dict, '') or (None, why not)."""
    kind = str(projection.get("type", "")).lower()
    if not kind:
        kind = "equirectangular" if width == 2 * height else "perspective"
    if kind in ("equirectangular", "panorama", "spherical", "equirect"):
        return Equirectangular(width, height).to_dict(), ""
    if kind in ("perspective", "pinhole", "fisheye_undistorted"):
        hfov = _number(projection.get("hfov_deg", image.get("hfov_deg")))
        if hfov is None or not 0.0 < hfov < 180.0:
            return None, "perspective image without a valid hfov_deg"
        return Pinhole(width, height, hfov).to_dict(), ""
    return None, f"unknown projection type {kind!r}"


def _find_image(src: Path, json_path: Path, file_name: str) -> Path | None:
    for base in (src / "images", src, json_path.parent.parent / "images"):
        candidate = base / file_name
        if candidate.is_file():
            return candidate
    return None


def _split_from_name(name: str) -> str:
    lowered = name.lower()
    return next((s for s in ("train", "val", "test") if s in lowered), "")


class _CocoFile:
    """One instances json being read: its images by COCO id, categories, and the skip log."""

    def __init__(self, src: Path, path: Path, doc: dict[str, Any], log: SkipLog,
                 taken_ids: set[str]):
        self.src, self.path, self.doc, self.log = src, path, doc, log
        self.taken_ids = taken_ids
        self.categories = {c.get("id"): str(c.get("name")) for c in doc.get("categories", [])
                           if isinstance(c, dict)}
        self.image_ids: dict[Any, str] = {}  # COCO id -> our image id
        self.sizes: dict[str, tuple[int, int]] = {}

    def camera(self, image: dict[str, Any]) -> CameraRecord | None:
        where = f"{self.path}#image{image.get('id')}"
        file_name = image.get("file_name")
        if not isinstance(file_name, str) or not file_name:
            self.log.skip(where, "image entry without file_name")
            return None
        image_id = Path(file_name).with_suffix("").as_posix()
        if image_id in self.taken_ids:
            self.log.skip(where, f"duplicate image: {file_name} is listed twice")
            return None
        lat, lon = _number(image.get("pano_lat")), _number(image.get("pano_lng"))
        projection = image.get("projection") if isinstance(image.get("projection"), dict) else {}
        heading = _heading(image, projection)
        if lat is None or lon is None or heading is None:
            missing = "pano_lat/pano_lng" if lat is None or lon is None else "heading"
            self.log.skip(where, f"image without pose: no {missing}")
            return None
        image_file = _find_image(self.src, self.path, file_name)
        if image_file is None:
            self.log.skip(where, f"image file missing: {file_name}")
            return None
        try:
            width, height = image_size(image_file)
        except DataError as exc:
            self.log.skip(image_file, exc.reason)
            return None
        json_size = (_number(image.get("width")), _number(image.get("height")))
        if None not in json_size and json_size != (width, height):
            self.log.skip(where, f"size mismatch: the file is {width}x{height}, the json says "
                                 f"{json_size[0]:g}x{json_size[1]:g}")
            return None
        camera, why = _camera_model(image, projection, width, height)
        if camera is None:
            self.log.skip(where, f"no camera model: {why}")
            return None
        self.taken_ids.add(image_id)
        self.image_ids[image.get("id")] = image_id
        self.sizes[image_id] = (width, height)
        split = str(image.get("split") or _split_from_name(self.path.stem))
        return CameraRecord(
            image_id=image_id, image_path=str(image_file), lat=lat, lon=lon,
            heading_deg=heading, camera=camera,
            height_m=_number(image.get("camera_height_m")) or CAMERA_HEIGHT_M,
            split=split, heading_ref="true", source=SOURCE,
        )

    def annotation(self, ann: dict[str, Any]) -> AnnotationRecord | None:
        where = f"{self.path}#annotation{ann.get('id')}"
        image_id = self.image_ids.get(ann.get("image_id"))
        if image_id is None:
            return None  # its image was skipped (and counted) or never listed
        bbox = ann.get("bbox")
        values = [_number(v) for v in bbox] if isinstance(bbox, list) else []
        if len(values) != 4 or None in values:
            self.log.skip(where, f"bad box: bbox {bbox!r} is not [x, y, w, h]")
            return None
        x, y, w, h = values  # type: ignore[misc]
        width, height = self.sizes[image_id]
        if w <= 0 or h <= 0:
            self.log.skip(where, f"zero-area box: bbox {bbox} has w or h <= 0")
            return None
        tol = BOX_TOLERANCE_PX
        if x < -tol or y < -tol or x + w > width + tol or y + h > height + tol:
            self.log.skip(where, f"box outside image: bbox {bbox} in a {width}x{height} image")
            return None
        name = self.categories.get(ann.get("category_id"))
        if name is None:
            self.log.skip(where, f"unknown category: category_id {ann.get('category_id')!r}")
            return None
        key = _number(ann.get("detection_key"))
        instance_id = NO_INSTANCE if key is None or int(key) in (NO_DETECTION_KEY, -1) else int(key)
        obj_lat, obj_lon = _number(ann.get("obj_lat")), _number(ann.get("obj_lng"))
        if obj_lat is None or obj_lon is None:
            obj_lat = obj_lon = math.nan
        box = (max(0.0, x), max(0.0, y), min(float(width), x + w), min(float(height), y + h))
        return AnnotationRecord(image_id=image_id, box=box, class_name=name,
                                instance_id=instance_id,
                                difficult=bool(ann.get("difficult", ann.get("iscrowd", 0))),
                                obj_lat=obj_lat, obj_lon=obj_lon)

    def scenes(self, cameras: dict[str, CameraRecord], prefix: str) -> list[SceneRecord]:
        listed = self.doc.get("scenes")
        groups: list[tuple[Any, list[Any], str]] = []
        if isinstance(listed, list):
            groups = [(s.get("id"), list(s.get("image_ids") or []), str(s.get("split") or ""))
                      for s in listed if isinstance(s, dict)]
        else:
            by_scene: dict[Any, list[Any]] = defaultdict(list)
            for image in self.doc.get("images", []):
                if isinstance(image, dict) and image.get("scene_id") is not None:
                    by_scene[image["scene_id"]].append(image.get("id"))
            groups = [(sid, ids, "") for sid, ids in by_scene.items()]
        scenes = []
        for sid, coco_ids, split in groups:
            members = [self.image_ids[i] for i in coco_ids if i in self.image_ids]
            if members:
                split = split or cameras[members[0]].split
                scenes.append(SceneRecord(f"{prefix}{sid}", members, split, "dataset"))
        return scenes


def _load_json(path: Path, log: SkipLog) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as exc:
        log.skip(path, f"JSON does not parse: {exc}")
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), list):
        log.skip(path, "not a COCO file: no 'images' list")
        return None
    return doc


def read_coco(src: Path, strict: bool = False) -> DatasetRecords:
    """Read a COCO-with-poses folder into records (images referenced by absolute path).

    strict: stop at the first bad item with DataError instead of skipping and counting it.
    """
    src = Path(src).resolve()
    json_files = sorted((src / "annotations").glob("*.json"))
    if not json_files:
        raise DataError("no annotations/*.json: not a COCO folder", path=src)
    log = SkipLog(strict)
    cameras: dict[str, CameraRecord] = {}
    annotations: list[AnnotationRecord] = []
    scenes: list[SceneRecord] = []
    taken: set[str] = set()
    for path in json_files:
        doc = _load_json(path, log)
        if doc is None:
            continue
        reader = _CocoFile(src, path, doc, log, taken)
        for k, image in enumerate(doc["images"]):
            if not isinstance(image, dict):
                log.skip(f"{path}#images[{k}]", "bad image entry: not a JSON object")
                continue
            camera = reader.camera(image)
            if camera is not None:
                cameras[camera.image_id] = camera
        for k, ann in enumerate(doc.get("annotations") or []):
            if not isinstance(ann, dict):
                log.skip(f"{path}#annotations[{k}]", "bad annotation entry: not a JSON object")
                continue
            annotation = reader.annotation(ann)
            if annotation is not None:
                annotations.append(annotation)
        prefix = f"{path.stem}:" if len(json_files) > 1 else ""
        scenes += reader.scenes(cameras, prefix)
    notes = [f"read {len(json_files)} annotation file(s); camera height "
             f"{CAMERA_HEIGHT_M:g} m unless an image gives camera_height_m"]
    return DatasetRecords(cameras=list(cameras.values()), annotations=annotations,
                          scenes=scenes, skipped=log.items, notes=notes)
