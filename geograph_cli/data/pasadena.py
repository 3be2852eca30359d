"""Reader for the Pasadena Multi-View ReID layout (VOC style, 360-degree Street View panoramas).

Layout: ``Annotations/<id>.xml``, ``Images/<id>.jpg`` (often ``<panoid>_z2``; or
``JPEGImages/``), split files under ``ImageSets/Main/`` (one image id per line) and
optionally pickled scene lists (``*.pkl`` beside them or in ``ImageSets/``: a list of lists
of image ids, or ``{split: [[ids], ...]}``). Every panorama is a full equirectangular
360 x 180 degree Street View image taken from a car roof (camera height 3 m).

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
- ``<location>`` and ``<panocoords>`` longitudes in 180..360 (a 0..360 convention) are
  wrapped to -180..180.

Hostile files are refused one by one: an XML file that expat cannot parse (an unknown
encoding included) or that holds values the reader cannot use (``<ID>inf</ID>``, an id
beyond int64) is skipped and counted; ``<filename>`` must stay inside the image folder.
Scene pickles are read by ``safe_unpickle``: no code (only list/tuple/str constructors,
themselves restricted), at most ``MAX_PICKLE_BYTES``, containers nested at most
``MAX_PICKLE_DEPTH`` deep (checked on the opcodes before anything is built: a deeply
nested tuple would crash the interpreter when hashed), and at most ``MAX_SCENE_IDS``
image ids once shared (memoised) lists are expanded.
"""

from __future__ import annotations

import io
import math
import pickle
import pickletools
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from geograph_cli.data.imageinfo import (
    IMAGE_SUFFIXES,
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
from geograph_cli.geometry import Equirectangular

CAMERA_HEIGHT_M = 3.0  # the Street View car's roof camera, metres above the ground
MAX_INSTANCE_ID = 2**63 - 1  # the index stores instance ids as int64
MAX_PICKLE_BYTES = 16 * 2**20  # a scene list of 100,000 scenes is a few MB
MAX_PICKLE_DEPTH = 8  # {split: [[ids]]} is 3 deep
MAX_SCENE_IDS = 2_000_000  # image ids over all scenes of one pickle, shared lists expanded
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
    return lat, (lon - 360.0 if lon > 180.0 else lon)


def parse_instance_id(obj: ET.Element) -> int:
    """``<ID>`` or else ``<target>`` as an int; NO_INSTANCE when absent, 'None' or negative.

    ValueError for text that is not an integer ('7.5', 'inf', 'x') or one beyond int64.
    """
    text = _text(obj, "ID")
    if text is None:
        text = _text(obj, "target")
    if text is None or text in ("", "None", "none", "null"):
        return NO_INSTANCE
    try:
        value = int(text)
    except ValueError:
        number = float(text)  # '7.0', '1e3'; ValueError for anything else
        if not math.isfinite(number) or number != int(number):
            raise ValueError(f"instance id {text[:40]!r} is not an integer") from None
        value = int(number)
    if value > MAX_INSTANCE_ID:
        raise ValueError(f"instance id {text[:40]!r} is beyond int64")
    return NO_INSTANCE if value < 0 else value


def _find_image(image_dir: Path, filename: str | None, xml_stem: str,
                limits: ReadLimits) -> Path | None:
    """The image of one XML file: <filename>, else <stem>[_z2].jpg/.jpeg/.png; None if absent.

    DataError 'path outside dataset' when <filename> (or the file found) leads outside
    image_dir.
    """
    if not image_dir.is_dir():
        return None
    if filename:
        named = resolve_inside(image_dir, filename, limits)
        if named.is_file():
            return named
    stems = [xml_stem, f"{zoom_key(xml_stem)}_z2", zoom_key(xml_stem)]
    for candidate in (image_dir / f"{s}{ext}" for s in stems for ext in (".jpg", ".jpeg", ".png")):
        if candidate.is_file():  # a symlink in the image folder may lead out too
            return resolve_inside(image_dir, candidate.name, limits)
    return None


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


def _parse_xml(xml_path: Path, image_dir: Path, log: SkipLog,
               limits: ReadLimits) -> _RawImage | None:
    """One annotation file; the per-file boundary: whatever expat or a value conversion
    raises on a crafted file skips that file (and only its own skip entries are kept)."""
    mark = len(log.items)
    try:
        return _parse_xml_file(xml_path, image_dir, log, limits)
    except PARSE_ERRORS as exc:  # ParseError, LookupError (unknown encoding), ...
        del log.items[mark:]
        log.skip(xml_path, f"XML does not parse: {type(exc).__name__}: {str(exc)[:200]}")
        return None


def _parse_xml_file(xml_path: Path, image_dir: Path, log: SkipLog,
                    limits: ReadLimits) -> _RawImage | None:
    root = ET.parse(xml_path).getroot()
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
    try:
        image_file = _find_image(image_dir, _text(root, "filename"), xml_path.stem, limits)
    except DataError as exc:
        log.skip(xml_path, skip_reason(exc))
        return None
    if image_file is None:
        log.skip(xml_path, f"image file missing: {_text(root, 'filename') or xml_path.stem}")
        return None
    try:
        size = image_size(image_file, limits.max_pixels)
    except DataError as exc:
        log.skip(image_file, skip_reason(exc))
        return None
    xml_size = None
    size_elem = root.find("size")
    if size_elem is not None:
        try:
            xml_size = (int(float(_text(size_elem, "width") or "")),
                        int(float(_text(size_elem, "height") or "")))
        except (ValueError, OverflowError):  # OverflowError: 'inf'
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


def _restricted_str(value: object = "", encoding: object = None, errors: object = None) -> str:
    """str() as a pickle may call it: of a string, or bytes with an encoding; nothing else.

    (str() of a container would print it, expanding every shared reference.)
    """
    if isinstance(value, str) and encoding is None and errors is None:
        return value
    if isinstance(value, bytes | bytearray) and isinstance(encoding, str) and (
            errors is None or isinstance(errors, str)):
        return str(value, encoding, errors or "strict")
    raise pickle.UnpicklingError("refused str() call: only str(text) or str(bytes, encoding)")


def _restricted_container(kind: type) -> object:
    def build(items: object = ()) -> object:
        if not isinstance(items, list | tuple | str):
            raise pickle.UnpicklingError(f"refused {kind.__name__}() of a "
                                         f"{type(items).__name__}")
        return kind(items)

    return build


class _SceneUnpickler(pickle.Unpickler):
    """Unpickles plain containers of strings only: every global except list/tuple/str is refused.

    Plain lists, tuples, dicts and strings are built by opcodes and need no global at all,
    so refusing find_class for anything else forbids running code from a crafted pickle;
    the three allowed names are stand-ins that accept only strings and plain containers.
    """

    ALLOWED = {("builtins", "list"), ("builtins", "tuple"), ("builtins", "str"),
               ("__builtin__", "list"), ("__builtin__", "tuple"), ("__builtin__", "str")}
    _BUILDERS = {"list": _restricted_container(list), "tuple": _restricted_container(tuple),
                 "str": _restricted_str}

    def find_class(self, module: str, name: str):  # noqa: ANN201 - pickle's signature
        if (module, name) in self.ALLOWED:
            return self._BUILDERS[name]
        raise pickle.UnpicklingError(
            f"refused global {module}.{name} (only list/tuple/str allowed)")

    def persistent_load(self, pid: object):  # noqa: ANN201 - pickle's signature
        raise pickle.UnpicklingError("refused persistent id")


class _Depth:
    """The nesting depth of one object being built (shared by the stack and the memo)."""

    __slots__ = ("value",)

    def __init__(self, value: int = 0) -> None:
        self.value = value


_MARK = object()
# Opcodes that build one container from the items above the topmost MARK.
_FROM_MARK = {"LIST", "TUPLE", "DICT", "FROZENSET", "INST", "OBJ"}
# Opcodes that add the items above the topmost MARK to the container below it.
_ADD_FROM_MARK = {"APPENDS", "SETITEMS", "ADDITEMS"}


def check_pickle_shape(data: bytes, max_depth: int = MAX_PICKLE_DEPTH) -> None:
    """Refuse (pickle.UnpicklingError) a pickle nested deeper than max_depth.

    Walks the opcodes with pickletools.genops, which builds nothing, and follows how deep
    each object on the unpickler's stack (and in its memo) would be. The C unpickler
    builds any depth, but hashing a tuple nested 200,000 deep (as a dict key) overflows
    the C stack and kills the interpreter, so this must happen before pickle.loads.
    """
    stack: list[object] = []
    memo: dict[object, _Depth] = {}

    def pop_mark() -> list[_Depth]:
        items: list[_Depth] = []
        while stack:
            item = stack.pop()
            if item is _MARK:
                return items
            items.append(item)  # type: ignore[arg-type]
        raise pickle.UnpicklingError("pickle has no MARK where one is needed")

    def pop(n: int) -> list[_Depth]:
        if len(stack) < n or any(item is _MARK for item in stack[len(stack) - n:]):
            raise pickle.UnpicklingError("pickle stack underflow")
        items = stack[len(stack) - n:]
        del stack[len(stack) - n:]
        return items  # type: ignore[return-value]

    def deeper(items: list[_Depth]) -> int:
        depth = 1 + max((item.value for item in items), default=0)
        if depth > max_depth:
            raise pickle.UnpicklingError(f"pickle nested deeper than {max_depth} levels")
        return depth

    marks = 0
    try:
        for opcode, arg, _ in pickletools.genops(data):
            name = opcode.name
            if name == "MARK":
                marks += 1
                if marks > max_depth + 2:
                    raise pickle.UnpicklingError(f"pickle nested deeper than {max_depth} levels")
                stack.append(_MARK)
            elif name in _FROM_MARK:
                marks -= 1
                stack.append(_Depth(deeper(pop_mark())))
            elif name in _ADD_FROM_MARK:
                marks -= 1
                items = pop_mark()
                target = pop(1)[0]
                target.value = max(target.value, deeper(items))
                stack.append(target)
            elif name in ("APPEND", "SETITEM"):
                items = pop(1 if name == "APPEND" else 2)
                target = pop(1)[0]
                target.value = max(target.value, deeper(items))
                stack.append(target)
            elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
                stack.append(_Depth(deeper(pop(int(name[-1])))))
            elif name in ("EMPTY_LIST", "EMPTY_DICT", "EMPTY_TUPLE", "EMPTY_SET"):
                stack.append(_Depth(1))
            elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
                top = pop(1)[0]
                memo[len(memo) if name == "MEMOIZE" else arg] = top
                stack.append(top)
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                stack.append(memo.get(arg, _Depth(0)))
            elif name == "POP_MARK":
                marks -= 1
                pop_mark()
            elif name == "DUP":
                stack.append(pop(1)[0])
                stack.append(stack[-1])
            elif name == "STOP":
                break
            else:  # scalars, globals, REDUCE, BUILD, NEWOBJ, FRAME, PROTO, ...
                before = [s for s in opcode.stack_before if s is not pickletools.markobject]
                args = pop(len(before))
                stack.extend(_Depth(deeper(args) if args else 0)
                             for _ in opcode.stack_after)
    except ValueError as exc:  # genops: an unknown opcode, truncated data
        raise pickle.UnpicklingError(f"not a valid pickle ({exc})") from None


def safe_unpickle(data: bytes) -> object:
    """Unpickle data allowing only builtins list/tuple/str; UnpicklingError otherwise.

    Refuses a pickle over MAX_PICKLE_BYTES or nested deeper than MAX_PICKLE_DEPTH before
    anything is built (check_pickle_shape).
    """
    if len(data) > MAX_PICKLE_BYTES:
        raise pickle.UnpicklingError(f"pickle of {len(data)} bytes is over the "
                                     f"{MAX_PICKLE_BYTES // 2**20} MiB limit for a scene list")
    check_pickle_shape(data)
    return _SceneUnpickler(io.BytesIO(data), encoding="utf-8").load()


def _as_id_list(group: object, budget: list[int]) -> list[str] | None:
    """A scene's image ids, or None if it is not a list of strings.

    budget: [ids still allowed]; DataError once the pickle's scenes exceed MAX_SCENE_IDS.
    """
    if not isinstance(group, list | tuple) or not group:
        return None
    budget[0] -= len(group)
    if budget[0] < 0:
        raise DataError(f"pickle holds over {MAX_SCENE_IDS:,} image ids (shared lists "
                        "expanded)", reason="bad scene pickle: too many image ids")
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
        with open(path, "rb") as handle:
            data = handle.read(MAX_PICKLE_BYTES + 1)
        obj = safe_unpickle(data)
    except (pickle.UnpicklingError, *PARSE_ERRORS) as exc:
        # The restricted stand-ins run no code, but a crafted pickle can still make them
        # (or the unpickler) raise almost anything: str(b'a', 'nosuch') is a LookupError.
        detail = f"{type(exc).__name__}: {str(exc)[:200]}"
        raise DataError(f"pickle refused or unreadable: {detail}", path=path,
                        reason=f"bad scene pickle: {detail}") from None
    groups: list[tuple[str, object]]
    if isinstance(obj, dict):
        groups = [(k if isinstance(k, str) else "", g) for k, v in obj.items()
                  if isinstance(v, list | tuple) for g in v]
    elif isinstance(obj, list | tuple):
        groups = [(_split_from_name(path.stem), g) for g in obj]
    else:
        raise DataError("pickle holds neither a list of scenes nor {split: scenes}", path=path,
                        reason="bad scene pickle: not a list of scenes")
    scenes = []
    budget = [MAX_SCENE_IDS]
    for split, group in groups:
        try:
            ids = _as_id_list(group, budget)
        except DataError as exc:
            raise DataError(str(exc), path=path, reason=exc.reason) from None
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


def _read_split_file(path: Path, log: SkipLog) -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:  # a folder named train.txt, a file without read permission
        log.skip(path, f"split file unreadable: {exc.strerror}")
        return []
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
        ids = resolve(_read_split_file(path, log))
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


def read_pasadena(src: Path, strict: bool = False, limits: ReadLimits | None = None
                  ) -> DatasetRecords:
    """Read a Pasadena VOC folder into records (images referenced by absolute path).

    strict: stop at the first bad item with DataError instead of skipping and counting it;
    limits: the pixel cap and whether paths may lead outside the dataset (ReadLimits).
    """
    src = Path(src).resolve()
    limits = limits or ReadLimits()
    ann_dir = src / "Annotations"
    image_dir = next((d for d in (src / "Images", src / "JPEGImages") if d.is_dir()),
                     src / "Images")
    xml_files = sorted(ann_dir.glob("*.xml"))
    if not xml_files:
        raise DataError("no Annotations/*.xml: not a Pasadena VOC folder", path=src)
    log = SkipLog(strict)
    raws = [r for r in (_parse_xml(p, image_dir, log, limits) for p in xml_files)
            if r is not None]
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
