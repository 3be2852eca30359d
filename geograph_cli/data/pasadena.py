"""Reader for the Pasadena Multi-View ReID layout (VOC style, 360-degree Street View panoramas).

Layout (DESIGN.md "What we know of the real data"):
``Annotations/<id>.xml``, ``Images/<id>.jpg`` (often ``<panoid>_z2``), split files under
``ImageSets/Main/`` and optionally pickled scene lists (``*.pkl``).

Quirks handled here:
- ``<yaw>`` is degrees in one version of the authors' code and radians in another. The unit
  is decided once for the whole dataset: radians when every |yaw| <= 2 pi and at least one
  yaw is not an integer; otherwise degrees. The choice is reported in the notes.
- ``<size>`` has width and height swapped in files written by the annotation tool. The
  real size is read from each image file's header; the notes say how many XML files had
  it swapped.
- The instance id is ``<ID>`` or ``<target>``; absent, ``None`` or -1 means no instance.
- ``<location>`` is ``lat,lng`` or the text ``None``.
- Split files and pickles may name images with or without the ``_z2`` zoom suffix.
"""

from __future__ import annotations

import io
import math
import pickle
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from geograph_cli.data.imageinfo import IMAGE_SUFFIXES, SkipLog, image_size
from geograph_cli.data.records import (
    NO_INSTANCE,
    AnnotationRecord,
    CameraRecord,
    DatasetRecords,
    SceneRecord,
)
from geograph_cli.errors import DataError
from geograph_cli.geometry import Equirectangular

CAMERA_HEIGHT_M = 3.0  # Street View car roof camera (DESIGN.md)
BOX_TOLERANCE_PX = 1.0  # VOC boxes are 1-based: xmax may equal the width
SPLIT_NAMES = ("train", "val", "test")
SOURCE = "pasadena"


@dataclass
class _RawObject:
    element_index: int
    name: str
    difficult: bool
    box: tuple[float, float, float, float]
    instance_id: int
    obj_lat: float
    obj_lon: float


@dataclass
class _RawImage:
    image_id: str
    xml_path: Path
    image_file: Path
    lat: float
    lon: float
    yaw: float
    size: tuple[int, int]  # from the image header
    xml_size: tuple[int, int] | None
    objects: list[_RawObject] = field(default_factory=list)


def zoom_key(image_id: str) -> str:
    """The id without a trailing ``_z2`` zoom suffix or image extension (for matching)."""
    stem = image_id.strip()
    for suffix in IMAGE_SUFFIXES:
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    return stem[:-3] if stem.endswith("_z2") else stem


def _text(elem: ET.Element, tag: str) -> str | None:
    child = elem.find(tag)
    if child is None or child.text is None:
        return None
    return child.text.strip()


def parse_latlon(text: str | None) -> tuple[float, float] | None:
    """'lat,lng' -> (lat, lon) degrees; None for absent/'None'; ValueError if malformed."""
    if text is None or text.strip() in ("", "None", "none", "null"):
        return None
    parts = text.replace(";", ",").split(",")
    if len(parts) != 2:
        raise ValueError(f"expected 'lat,lng', got {text!r}")
    lat, lon = float(parts[0]), float(parts[1])
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 360.0) or math.isnan(lat + lon):
        raise ValueError(f"coordinates out of range: {text!r}")
    return lat, lon


def parse_instance_id(obj: ET.Element) -> int:
    """``<ID>`` or else ``<target>`` as an int; NO_INSTANCE when absent, 'None' or -1."""
    text = _text(obj, "ID")
    if text is None:
        text = _text(obj, "target")
    if text is None or text in ("", "None", "none", "null"):
        return NO_INSTANCE
    value = float(text)
    if value != int(value):
        raise ValueError(f"instance id {text!r} is not an integer")
    return NO_INSTANCE if int(value) < 0 else int(value)


def _find_image(image_dir: Path, filename: str | None, xml_stem: str) -> Path | None:
    candidates = []
    if filename:
        candidates.append(image_dir / filename)
    stems = [xml_stem, f"{zoom_key(xml_stem)}_z2", zoom_key(xml_stem)]
    candidates += [image_dir / f"{s}{ext}" for s in stems for ext in (".jpg", ".jpeg", ".png")]
    return next((c for c in candidates if c.is_file()), None)


def _parse_objects(root: ET.Element, xml_path: Path, log: SkipLog) -> list[_RawObject]:
    objects = []
    for k, obj in enumerate(root.findall("object")):
        where = f"{xml_path}#object{k}"
        name = _text(obj, "name")
        if not name:
            log.skip(where, "object without <name>")
            continue
        bnd = obj.find("bndbox")
        try:
            if bnd is None:
                raise ValueError("no <bndbox>")
            box = tuple(float(_text(bnd, t) or "nan") for t in ("xmin", "ymin", "xmax", "ymax"))
            if any(math.isnan(v) for v in box):
                raise ValueError("missing coordinate")
        except ValueError as exc:
            log.skip(where, f"bad box: {exc}")
            continue
        try:
            instance_id = parse_instance_id(obj)
        except ValueError as exc:
            log.skip(where, f"bad instance id: {exc}")
            continue
        try:
            loc = parse_latlon(_text(obj, "location"))
        except ValueError as exc:
            log.skip(where, f"bad location: {exc}")
            continue
        difficult = (_text(obj, "difficult") or "0") not in ("0", "", "false", "False")
        lat, lon = loc if loc else (math.nan, math.nan)
        objects.append(_RawObject(k, name, difficult, box, instance_id, lat, lon))  # type: ignore[arg-type]
    return objects


def _parse_xml(xml_path: Path, image_dir: Path, log: SkipLog) -> _RawImage | None:
    try:
        root = ET.parse(xml_path).getroot()
    except (ET.ParseError, OSError) as exc:
        log.skip(xml_path, f"XML does not parse: {exc}")
        return None
    try:
        coords = parse_latlon(_text(root, "panocoords"))
        yaw_text = _text(root, "yaw")
        yaw = float(yaw_text) if yaw_text not in (None, "", "None") else math.nan
    except ValueError as exc:
        log.skip(xml_path, f"image without pose: {exc}")
        return None
    if coords is None or not math.isfinite(yaw):
        missing = "<panocoords>" if coords is None else "<yaw>"
        log.skip(xml_path, f"image without pose: no {missing}")
        return None
    image_file = _find_image(image_dir, _text(root, "filename"), xml_path.stem)
    if image_file is None:
        log.skip(xml_path, f"image file missing: {_text(root, 'filename') or xml_path.stem}")
        return None
    try:
        size = image_size(image_file)
    except DataError as exc:
        log.skip(image_file, exc.reason)
        return None
    xml_size = None
    size_elem = root.find("size")
    if size_elem is not None:
        try:
            xml_size = (int(float(_text(size_elem, "width") or "")),
                        int(float(_text(size_elem, "height") or "")))
        except ValueError:
            xml_size = None
    raw = _RawImage(xml_path.stem, xml_path, image_file, coords[0], coords[1], yaw, size, xml_size)
    raw.objects = _parse_objects(root, xml_path, log)
    return raw


def yaw_is_radians(yaws: Iterable[float]) -> bool:
    """True when every |yaw| <= 2 pi and at least one is not an integer (see module doc)."""
    values = list(yaws)
    if not values:
        return False
    within = all(abs(v) <= 2.0 * math.pi + 1e-9 for v in values)
    fractional = any(v != round(v) for v in values)
    return within and fractional


def _box_problem(box: tuple[float, float, float, float], width: int, height: int) -> str | None:
    xmin, ymin, xmax, ymax = box
    if xmax <= xmin or ymax <= ymin:
        return f"zero-area box: {box} (xmax <= xmin or ymax <= ymin)"
    tol = BOX_TOLERANCE_PX
    if xmin < -tol or ymin < -tol or xmax > width + tol or ymax > height + tol:
        return f"box outside image: {box} in a {width}x{height} image"
    return None


def _clip_box(box: tuple[float, float, float, float], width: int, height: int
              ) -> tuple[float, float, float, float]:
    xmin, ymin, xmax, ymax = box
    return (max(0.0, xmin), max(0.0, ymin), min(float(width), xmax), min(float(height), ymax))


class _SceneUnpickler(pickle.Unpickler):
    """Unpickles plain containers of strings only: every global except list/tuple/str is refused.

    Plain lists, tuples, dicts and strings are built by opcodes and need no global at all,
    so refusing find_class for anything else forbids running code from a crafted pickle.
    """

    ALLOWED = {("builtins", "list"), ("builtins", "tuple"), ("builtins", "str"),
               ("__builtin__", "list"), ("__builtin__", "tuple"), ("__builtin__", "str")}

    def find_class(self, module: str, name: str):  # noqa: ANN201 - pickle's signature
        if (module, name) in self.ALLOWED:
            return {"list": list, "tuple": tuple, "str": str}[name]
        raise pickle.UnpicklingError(
            f"refused global {module}.{name} (only list/tuple/str allowed)")


def safe_unpickle(data: bytes) -> object:
    """Unpickle data allowing only builtins list/tuple/str; UnpicklingError otherwise."""
    return _SceneUnpickler(io.BytesIO(data), encoding="utf-8").load()


def _as_id_list(group: object) -> list[str] | None:
    if not isinstance(group, list | tuple) or not group:
        return None
    ids = []
    for item in group:
        if isinstance(item, bytes):
            item = item.decode("utf-8", "replace")
        if not isinstance(item, str):
            return None
        ids.append(item)
    return ids


def _split_from_name(name: str) -> str:
    lowered = name.lower()
    return next((s for s in SPLIT_NAMES if s in lowered), "")


def read_scene_pickle(path: Path) -> list[tuple[str, list[str]]]:
    """A pickled list of image-id lists (or {split: list}) -> [(split, ids)].

    Raises DataError for a refused or unexpected pickle.
    """
    try:
        obj = safe_unpickle(path.read_bytes())
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, UnicodeDecodeError, OSError) as exc:
        raise DataError(f"pickle refused or unreadable: {exc}", path=path,
                        reason=f"bad scene pickle: {exc}") from exc
    groups: list[tuple[str, object]]
    if isinstance(obj, dict):
        groups = [(str(k), g) for k, v in obj.items() if isinstance(v, list | tuple) for g in v]
    elif isinstance(obj, list | tuple):
        groups = [(_split_from_name(path.stem), g) for g in obj]
    else:
        raise DataError("pickle holds neither a list of scenes nor {split: scenes}", path=path,
                        reason="bad scene pickle: not a list of scenes")
    scenes = []
    for split, group in groups:
        ids = _as_id_list(group)
        if ids is None:
            raise DataError("a scene in the pickle is not a list of image-id strings", path=path,
                            reason="bad scene pickle: scene is not a list of strings")
        scenes.append((split, ids))
    return scenes


def _split_files(src: Path) -> list[Path]:
    main = src / "ImageSets" / "Main"
    if not main.is_dir():
        return []
    files = sorted(main.glob("*.txt"))
    named = [f for f in files if f.stem in SPLIT_NAMES]
    return named or files


def _read_split_file(path: Path) -> list[str]:
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    return [line.split()[0] for line in lines if line.strip()]


def _chunks(ids: list[str], size: int) -> list[list[str]]:
    return [ids[i:i + size] for i in range(0, len(ids), size)]


def _scenes_and_splits(src: Path, cameras: dict[str, CameraRecord], log: SkipLog,
                       notes: list[str]) -> list[SceneRecord]:
    """Assign each camera its split (split files) and build the dataset's scenes.

    Scenes come from pickles when any are found, else from every 4 lines of a split file.
    """
    by_key = {zoom_key(i): i for i in cameras}
    unknown = 0

    def resolve(ids: list[str]) -> list[str]:
        nonlocal unknown
        found = [by_key[zoom_key(i)] for i in ids if zoom_key(i) in by_key]
        unknown += len(ids) - len(found)
        return found

    split_scenes: list[SceneRecord] = []
    for path in _split_files(src):
        ids = resolve(_read_split_file(path))
        for image_id in ids:
            cameras[image_id].split = path.stem
        for n, group in enumerate(_chunks(ids, 4)):
            split_scenes.append(SceneRecord(f"{path.stem}-{n:05d}", group, path.stem, "dataset"))

    pickles = sorted(set(src.glob("*.pkl")) | set((src / "ImageSets").rglob("*.pkl")))
    pickle_scenes: list[SceneRecord] = []
    for path in pickles:
        try:
            groups = read_scene_pickle(path)
        except DataError as exc:
            log.skip(path, exc.reason)
            continue
        for n, (split, ids) in enumerate(groups):
            members = resolve(ids)
            if not members:
                continue
            split = split or cameras[members[0]].split
            for image_id in members:
                cameras[image_id].split = cameras[image_id].split or split
            pickle_scenes.append(SceneRecord(f"{path.stem}-{n:05d}", members, split, "dataset"))
    if unknown:
        notes.append(f"{unknown} image id(s) in split files or pickles match no prepared image")
    if pickle_scenes:
        notes.append(f"scenes: {len(pickle_scenes)} from {len(pickles)} pickle file(s)")
        return pickle_scenes
    if split_scenes:
        notes.append(f"scenes: {len(split_scenes)} from every 4 lines of the split files")
    return split_scenes


def _size_note(raws: list[_RawImage]) -> str:
    swapped = sum(1 for r in raws if r.xml_size and r.xml_size != r.size
                  and r.xml_size[::-1] == r.size)
    other = sum(1 for r in raws if r.xml_size and r.xml_size != r.size
                and r.xml_size[::-1] != r.size)
    note = (f"image size: read from each image file's header; <size> had width and height "
            f"swapped in {swapped} of {len(raws)} XML file(s)")
    return note + (f", and disagreed otherwise in {other}" if other else "")


def read_pasadena(src: Path, strict: bool = False) -> DatasetRecords:
    """Read a Pasadena VOC folder into records (images referenced by absolute path).

    strict: stop at the first bad item with DataError instead of skipping and counting it.
    """
    src = Path(src).resolve()
    ann_dir = src / "Annotations"
    image_dir = next((d for d in (src / "Images", src / "JPEGImages") if d.is_dir()),
                     src / "Images")
    xml_files = sorted(ann_dir.glob("*.xml"))
    if not xml_files:
        raise DataError("no Annotations/*.xml: not a Pasadena VOC folder", path=src)
    log = SkipLog(strict)
    raws = [r for r in (_parse_xml(p, image_dir, log) for p in xml_files) if r is not None]
    radians = yaw_is_radians(r.yaw for r in raws)
    notes = [f"yaw unit: {'radians' if radians else 'degrees'} (decided over all "
             f"{len(raws)} images: radians iff all |yaw| <= 2 pi and some are not integers)",
             _size_note(raws)]

    cameras: dict[str, CameraRecord] = {}
    annotations: list[AnnotationRecord] = []
    for raw in raws:
        width, height = raw.size
        heading = (math.degrees(raw.yaw) if radians else raw.yaw) % 360.0
        cameras[raw.image_id] = CameraRecord(
            image_id=raw.image_id, image_path=str(raw.image_file), lat=raw.lat, lon=raw.lon,
            heading_deg=heading, camera=Equirectangular(width, height).to_dict(),
            height_m=CAMERA_HEIGHT_M, heading_ref="true", source=SOURCE,
        )
        for obj in raw.objects:
            problem = _box_problem(obj.box, width, height)
            if problem:
                log.skip(f"{raw.xml_path}#object{obj.element_index}", problem)
                continue
            annotations.append(AnnotationRecord(
                image_id=raw.image_id, box=_clip_box(obj.box, width, height),
                class_name=obj.name, instance_id=obj.instance_id, difficult=obj.difficult,
                obj_lat=obj.obj_lat, obj_lon=obj.obj_lon,
            ))
    scenes = _scenes_and_splits(src, cameras, log, notes)
    return DatasetRecords(cameras=list(cameras.values()), annotations=annotations,
                          scenes=scenes, skipped=log.items, notes=notes)
