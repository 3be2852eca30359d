"""Reader for the COCO variant with camera poses (Mapillary signs subset; ``synth --kind dashcam``).

Layout: ``annotations/*.json`` and ``images/<file_name>`` (or ``<file_name>`` beside the
json's folder). Per image: ``pano_lat``, ``pano_lng``, a heading (``projection.pano_yaw_deg``,
``projection.heading_deg`` or a plain ``heading``) and a camera model (``projection.type``
'equirectangular' or 'perspective' with ``hfov_deg``; without a projection a 2:1 image is
taken as a panorama). Per annotation: ``bbox`` xywh pixels, ``category_id``,
``detection_key`` (instance id; 99 or absent = none), ``obj_lat``/``obj_lng`` (may be null).
Scenes come from a top-level ``scenes`` list, else from images' ``scene_id``.

The image id is the ``file_name`` without its extension (unique across json files).
``file_name`` must be a relative path that stays inside the folder it is found in (no
absolute path, no ``..`` climbing out, no symlink leading out) unless the reader is given
``ReadLimits(allow_absolute_paths=True)``.

Values are checked where they are read: ``pano_lat`` in -90..90, ``pano_lng`` in
-180..180, ``camera_height_m`` a positive number of metres (below 1000), ``obj_lat`` /
``obj_lng`` in range or null, ids plain integers or strings, ``detection_key`` an integer
below 2^63. A json file that does not parse, or in which the parser meets something it
cannot handle (deep nesting, a 5000-digit number), is skipped as a whole and counted.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

from geograph_cli.data.imageinfo import (
    PARSE_ERRORS,
    ReadLimits,
    SkipLog,
    image_size,
    resolve_inside,
    skip_reason,
)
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
# A car-roof camera, the project default (3 m, as for the Pasadena Street View panoramas);
# an image entry's "camera_height_m" (a positive number of metres) overrides it.
CAMERA_HEIGHT_M = 3.0
MAX_CAMERA_HEIGHT_M = 1000.0  # above this a "camera height" is a unit or typing error
MAX_INSTANCE_ID = 2**63 - 1  # the index stores instance ids as int64
BOX_TOLERANCE_PX = 1.0
SOURCE = "coco"


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a 400-digit integer
        return None
    return out if math.isfinite(out) else None


def _key(value: Any) -> int | str | None:
    """A COCO id as a dict key: an int or a str (an integral float becomes an int); else None.

    Lists, dicts and other JSON values are not ids (a list would not even be hashable).
    """
    if isinstance(value, bool):
        return None
    if isinstance(value, int | str):
        return value
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        return int(value)
    return None


def _shown(value: Any) -> str:
    """A JSON value for a message, cut short (a hostile id may be huge)."""
    text = repr(value) if not isinstance(value, int | str) else str(value)
    return text if len(text) <= 40 else text[:37] + "..."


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


def _find_image(src: Path, json_path: Path, file_name: str, limits: ReadLimits) -> Path | None:
    """The image file_name names, in images/ or the dataset folder; None if it is absent.

    DataError 'path outside dataset' when file_name leads outside the folder it is looked
    up in (see resolve_inside).
    """
    bases = dict.fromkeys((src / "images", src, json_path.parent.parent / "images"))
    for base in bases:
        if base.is_dir():
            candidate = resolve_inside(base, file_name, limits)
            if candidate.is_file():
                return candidate
    return None


def _image_id(file_name: str) -> str | None:
    """file_name without its extension, as a relative posix path; None if it is not one."""
    path = Path(file_name.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts or not path.parts:
        return None
    return path.with_suffix("").as_posix()


def _split_from_name(name: str) -> str:
    lowered = name.lower()
    return next((s for s in ("train", "val", "test") if s in lowered), "")


class _CocoFile:
    """One instances json being read: its images by COCO id, categories, and the skip log."""

    def __init__(self, src: Path, path: Path, doc: dict[str, Any], log: SkipLog,
                 taken_ids: set[str], limits: ReadLimits):
        self.src, self.path, self.doc, self.log = src, path, doc, log
        self.taken_ids = taken_ids
        self.limits = limits
        categories = doc.get("categories")
        self.categories = {_key(c.get("id")): str(c.get("name"))
                           for c in (categories if isinstance(categories, list) else [])
                           if isinstance(c, dict) and _key(c.get("id")) is not None}
        self.image_ids: dict[int | str, str] = {}  # COCO id -> our image id
        self.sizes: dict[str, tuple[int, int]] = {}

    def camera(self, image: dict[str, Any]) -> CameraRecord | None:
        where = f"{self.path}#image{_shown(image.get('id'))}"
        file_name = image.get("file_name")
        if not isinstance(file_name, str) or not file_name:
            self.log.skip(where, "image entry without file_name")
            return None
        try:
            image_file = _find_image(self.src, self.path, file_name, self.limits)
        except DataError as exc:
            self.log.skip(where, skip_reason(exc))
            return None
        image_id = _image_id(file_name)
        if image_id is None:  # an absolute file_name, accepted with allow_absolute_paths
            image_id = Path(file_name).stem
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
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            self.log.skip(where, f"bad pose: pano_lat {lat:g}, pano_lng {lon:g} out of range "
                                 "(-90..90, -180..180)")
            return None
        height_m = CAMERA_HEIGHT_M
        if image.get("camera_height_m") is not None:
            given = _number(image.get("camera_height_m"))
            if given is None or not 0.0 < given < MAX_CAMERA_HEIGHT_M:
                self.log.skip(where, f"bad pose: camera_height_m "
                                     f"{_shown(image.get('camera_height_m'))} is not a "
                                     f"height in metres (0 < h < {MAX_CAMERA_HEIGHT_M:g})")
                return None
            height_m = given
        if image_file is None:
            self.log.skip(where, f"image file missing: {file_name}")
            return None
        try:
            width, height = image_size(image_file, self.limits.max_pixels)
        except DataError as exc:
            self.log.skip(image_file, skip_reason(exc))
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
        coco_id = _key(image.get("id"))
        if coco_id is None:
            self.log.skip(where, f"bad image entry: id {_shown(image.get('id'))} is not an "
                                 "integer or string")
            return None
        self.taken_ids.add(image_id)
        self.image_ids[coco_id] = image_id
        self.sizes[image_id] = (width, height)
        split = image.get("split")
        split = split if isinstance(split, str) and split else _split_from_name(self.path.stem)
        return CameraRecord(
            image_id=image_id, image_path=str(image_file), lat=lat, lon=lon,
            heading_deg=heading, camera=camera, height_m=height_m,
            split=split, heading_ref="true", source=SOURCE,
        )

    def annotation(self, ann: dict[str, Any]) -> AnnotationRecord | None:
        where = f"{self.path}#annotation{_shown(ann.get('id'))}"
        ref = _key(ann.get("image_id"))
        image_id = None if ref is None else self.image_ids.get(ref)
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
        category = _key(ann.get("category_id"))
        name = None if category is None else self.categories.get(category)
        if name is None:
            self.log.skip(where, f"unknown category: category_id "
                                 f"{_shown(ann.get('category_id'))}")
            return None
        key = _number(ann.get("detection_key"))
        if key is not None and (key != int(key) or key > MAX_INSTANCE_ID):
            self.log.skip(where, f"bad instance id: detection_key "
                                 f"{_shown(ann.get('detection_key'))} is not an integer "
                                 "below 2^63")
            return None
        instance_id = (NO_INSTANCE if key is None or key < 0 or int(key) == NO_DETECTION_KEY
                       else int(key))
        obj_lat, obj_lon = _number(ann.get("obj_lat")), _number(ann.get("obj_lng"))
        if obj_lat is None or obj_lon is None:
            obj_lat = obj_lon = math.nan
        elif not (-90.0 <= obj_lat <= 90.0 and -180.0 <= obj_lon <= 180.0):
            self.log.skip(where, f"bad location: obj_lat {obj_lat:g}, obj_lng {obj_lon:g} "
                                 "out of range (-90..90, -180..180)")
            return None
        box = (max(0.0, x), max(0.0, y), min(float(width), x + w), min(float(height), y + h))
        return AnnotationRecord(image_id=image_id, box=box, class_name=name,
                                instance_id=instance_id,
                                difficult=bool(ann.get("difficult", ann.get("iscrowd", 0))),
                                obj_lat=obj_lat, obj_lon=obj_lon)

    def scenes(self, cameras: dict[str, CameraRecord], prefix: str) -> list[SceneRecord]:
        listed = self.doc.get("scenes")
        groups: list[tuple[Any, list[Any], str]] = []
        if isinstance(listed, list):
            for s in listed:
                if not isinstance(s, dict):
                    continue
                ids, split = s.get("image_ids"), s.get("split")
                groups.append((_shown(s.get("id")), ids if isinstance(ids, list) else [],
                               split if isinstance(split, str) else ""))
        else:
            by_scene: dict[Any, list[Any]] = defaultdict(list)
            for image in self.doc.get("images", []):
                if isinstance(image, dict) and _key(image.get("scene_id")) is not None:
                    by_scene[_key(image["scene_id"])].append(image.get("id"))
            groups = [(sid, ids, "") for sid, ids in by_scene.items()]
        scenes = []
        for sid, coco_ids, split in groups:
            keys = (_key(i) for i in coco_ids)
            members = [self.image_ids[k] for k in keys if k is not None and k in self.image_ids]
            if members:
                split = split or cameras[members[0]].split
                scenes.append(SceneRecord(f"{prefix}{sid}", members, split, "dataset"))
        return scenes


def _load_json(path: Path, log: SkipLog) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, RecursionError, OSError) as exc:
        # ValueError: JSONDecodeError, UnicodeDecodeError, an integer over 4300 digits;
        # RecursionError: arrays or objects nested thousands deep.
        log.skip(path, f"JSON does not parse: {type(exc).__name__}: {str(exc)[:200]}")
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), list):
        log.skip(path, "not a COCO file: no 'images' list")
        return None
    return doc


def _read_file(src: Path, path: Path, doc: dict[str, Any], log: SkipLog, taken: set[str],
               limits: ReadLimits, prefix: str
               ) -> tuple[dict[str, CameraRecord], list[AnnotationRecord], list[SceneRecord]]:
    """The records of one parsed json file (taken: image ids of earlier files, updated)."""
    reader = _CocoFile(src, path, doc, log, taken, limits)
    cameras: dict[str, CameraRecord] = {}
    annotations: list[AnnotationRecord] = []
    for k, image in enumerate(doc["images"]):
        if not isinstance(image, dict):
            log.skip(f"{path}#images[{k}]", "bad image entry: not a JSON object")
            continue
        camera = reader.camera(image)
        if camera is not None:
            cameras[camera.image_id] = camera
    listed = doc.get("annotations")
    for k, ann in enumerate(listed if isinstance(listed, list) else []):
        if not isinstance(ann, dict):
            log.skip(f"{path}#annotations[{k}]", "bad annotation entry: not a JSON object")
            continue
        annotation = reader.annotation(ann)
        if annotation is not None:
            annotations.append(annotation)
    return cameras, annotations, reader.scenes(cameras, prefix)


def read_coco(src: Path, strict: bool = False, limits: ReadLimits | None = None
              ) -> DatasetRecords:
    """Read a COCO-with-poses folder into records (images referenced by absolute path).

    strict: stop at the first bad item with DataError instead of skipping and counting it;
    limits: the pixel cap and whether paths may lead outside the dataset (ReadLimits).
    """
    src = Path(src).resolve()
    limits = limits or ReadLimits()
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
        prefix = f"{path.stem}:" if len(json_files) > 1 else ""
        mark = len(log.items)
        file_taken = set(taken)
        try:  # the one per-file boundary: a file either counts whole or is skipped whole
            file_cameras, file_annotations, file_scenes = _read_file(
                src, path, doc, log, file_taken, limits, prefix)
        except PARSE_ERRORS as exc:
            del log.items[mark:]
            log.skip(path, f"bad COCO file: {type(exc).__name__}: {str(exc)[:200]}")
            continue
        taken = file_taken
        cameras.update(file_cameras)
        annotations += file_annotations
        scenes += file_scenes
    notes = [f"read {len(json_files)} annotation file(s); camera height "
             f"{CAMERA_HEIGHT_M:g} m unless an image gives camera_height_m"]
    return DatasetRecords(cameras=list(cameras.values()), annotations=annotations,
                          scenes=scenes, skipped=log.items, notes=notes)
