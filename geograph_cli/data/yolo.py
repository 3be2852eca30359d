"""Reader for YOLO (Ultralytics) exports: CVAT, Label Studio, Roboflow, Ultralytics.

Layout. Images lie under a folder named ``images`` (``images/train/a.jpg``, or Roboflow's
``train/images/a.jpg``) or, when there is none, anywhere in SRC outside ``labels/``. The
label file of an image is its path with the last ``images`` folder replaced by ``labels``
and the suffix by ``.txt`` (Ultralytics' rule; ``labels/<path>.txt`` for images without an
``images`` folder). Each line is ``class cx cy w h`` normalised to 0..1 of the image's width
and height, or a polygon ``class x1 y1 x2 y2 ...`` (more than 5 numbers, at least 3 points;
its bounding box is taken). An image without a label file, or with an empty one, shows no
objects. Class names come from ``classes.txt`` (line k names class k) or ``data.yaml``
(``names:`` a list or an {index: name} mapping).

Poses come from the folder reader (geograph_cli.data.folder.read_folder): a ``poses.csv``
sidecar in SRC, else each photo's EXIF/XMP. The split is the sidecar's split column, else
a folder of the image's path named train, val, valid or test (valid and validation read as
val). No scenes are made: ``geograph group`` groups the images by position.

Each bad line is skipped and counted by reason with ``file:line``; with strict the first
one raises DataError. Boxes are converted to xyxy pixels of the stored image and clipped
to it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace
from pathlib import Path, PurePosixPath
from typing import Any

from geograph_cli.data.exif import TAG_ORIENTATION, read_image_metadata
from geograph_cli.data.folder import IMAGE_SUFFIXES, find_images, read_folder
from geograph_cli.data.imageinfo import ReadLimits, SkipLog, resolve_inside, skip_reason
from geograph_cli.data.records import AnnotationRecord, CameraRecord, DatasetRecords
from geograph_cli.errors import DataError

CLASSES_TXT = "classes.txt"
DATA_YAML = "data.yaml"
IMAGES_DIR, LABELS_DIR = "images", "labels"
# Normalised coordinates may overshoot 0..1 by this much (rounding in exporters) before a
# line counts as outside the image; the box is then clipped to the image.
TOLERANCE = 0.005
MAX_LABEL_BYTES = 16 * 2**20  # far above any real label file (a line is ~40 bytes)
MAX_NAMES_BYTES = 4 * 2**20
SPLIT_NAMES = {"train": "train", "val": "val", "valid": "val", "validation": "val",
               "test": "test"}


def _read_text(path: Path, cap: int) -> str:
    """The UTF-8 text of path; DataError when unreadable, over cap bytes or not UTF-8."""
    try:
        with open(path, "rb") as handle:
            raw = handle.read(cap + 1)
    except OSError as exc:
        raise DataError(f"cannot read the file ({exc.strerror})", path) from None
    if len(raw) > cap:
        raise DataError(f"the file is over {cap // 2**20} MiB", path)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DataError("not UTF-8 text", path) from None


def _names_from_txt(path: Path) -> list[str]:
    lines = [line.strip() for line in _read_text(path, MAX_NAMES_BYTES).splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    for k, name in enumerate(lines):
        if not name:
            raise DataError(f"line {k + 1} is empty: class {k} has no name", path)
    return lines


def _name(value: Any, index: int, path: Path) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int | float) or \
            not str(value).strip():
        raise DataError(f"class {index} has no name (names: gives {str(value)[:40]!r})", path)
    return str(value).strip()


def _names_from_yaml(path: Path) -> list[str]:
    import yaml

    try:
        doc = yaml.safe_load(_read_text(path, MAX_NAMES_BYTES))
    except (yaml.YAMLError, RecursionError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(f"does not parse as YAML ({first[:160]})", path) from None
    if not isinstance(doc, dict) or "names" not in doc:
        raise DataError("no 'names:' (the class names, a list or {index: name})", path)
    listed = doc["names"]
    if isinstance(listed, list):
        names = [_name(value, k, path) for k, value in enumerate(listed)]
    elif isinstance(listed, dict):
        by_index: dict[int, str] = {}
        for key, value in listed.items():
            index = key if isinstance(key, int) and not isinstance(key, bool) else None
            if isinstance(key, str) and key.strip().isdigit():
                index = int(key)
            if index is None or index < 0:
                raise DataError(f"names: key {str(key)[:40]!r} is not a class index "
                                "(0, 1, 2, ...)", path)
            by_index[index] = _name(value, index, path)
        missing = [k for k in range(len(by_index)) if k not in by_index]
        if missing:
            raise DataError(f"class {missing[0]} has no name (names: runs to index "
                            f"{max(by_index)})", path)
        names = [by_index[k] for k in range(len(by_index))]
    else:
        raise DataError("names: is neither a list nor an {index: name} mapping", path)
    nc = doc.get("nc")
    if isinstance(nc, int) and not isinstance(nc, bool) and nc != len(names):
        raise DataError(f"nc: {nc} but names: gives {len(names)} class name(s)", path)
    if not names:
        raise DataError("names: is empty", path)
    return names


def read_class_names(src: Path) -> tuple[list[str], Path]:
    """(names, file): line k of classes.txt or entry k of data.yaml's names: is class k.

    DataError naming the file for a class index without a name, neither file present, or
    both present and disagreeing.
    """
    txt, yml = src / CLASSES_TXT, src / DATA_YAML
    from_yaml = _names_from_yaml(yml) if yml.is_file() else None
    from_txt = _names_from_txt(txt) if txt.is_file() else None
    if from_yaml is not None and from_txt is not None and from_yaml != from_txt:
        raise DataError(f"the class names differ from those of {txt.name} "
                        f"({', '.join(from_yaml[:5])} vs {', '.join(from_txt[:5])}): keep one",
                        yml)
    if from_yaml is not None:
        return from_yaml, yml
    if from_txt is not None:
        if not from_txt:
            raise DataError("no class names (the file is empty)", txt)
        return from_txt, txt
    raise DataError(f"no class names: expected {CLASSES_TXT} or {DATA_YAML} in the folder", src)


def label_path(image_rel: PurePosixPath) -> PurePosixPath:
    """The label file of an image (both relative to SRC): the last 'images' folder becomes
    'labels' (labels/<path> when there is none) and the suffix '.txt'."""
    parts, folders = image_rel.parts, image_rel.parts[:-1]
    if IMAGES_DIR in folders:
        k = len(folders) - 1 - folders[::-1].index(IMAGES_DIR)
        parts = (*parts[:k], LABELS_DIR, *parts[k + 1:])
    else:
        parts = (LABELS_DIR, *parts)
    return PurePosixPath(*parts).with_suffix(".txt")


def _image_stem(label_rel: PurePosixPath, by_images_dir: bool) -> PurePosixPath:
    """Where the image of a label file would lie (without suffix): label_path inverted."""
    parts, folders = label_rel.parts, label_rel.parts[:-1]
    if by_images_dir and LABELS_DIR in folders:
        k = len(folders) - 1 - folders[::-1].index(LABELS_DIR)
        parts = (*parts[:k], IMAGES_DIR, *parts[k + 1:])
    elif parts[0] == LABELS_DIR:
        parts = parts[1:]
    return PurePosixPath(*parts).with_suffix("")


def _visible(path: Path, src: Path) -> bool:
    return not any(part.startswith(".") for part in path.relative_to(src).parts)


def _pick_images(src: Path) -> tuple[list[Path], bool, int]:
    """(images, by_images_dir, left out): those under an 'images' folder when there are
    any (True), else every image outside 'labels' folders (False)."""
    found = find_images(src)
    in_images = [p for p in found if IMAGES_DIR in p.relative_to(src).parts[:-1]]
    if in_images:
        return in_images, True, len(found) - len(in_images)
    picked = [p for p in found if LABELS_DIR not in p.relative_to(src).parts[:-1]]
    return picked, False, len(found) - len(picked)


def split_from_path(image_rel: PurePosixPath) -> str:
    """'train', 'val' or 'test' from a folder of the path (valid -> val); '' if none."""
    for part in image_rel.parts[:-1]:
        split = SPLIT_NAMES.get(part.lower())
        if split:
            return split
    return ""


def _image_id(image_rel: PurePosixPath) -> str:
    """The path without its suffix and without its last 'images' folder: train/a."""
    folders = list(image_rel.parts[:-1])
    if IMAGES_DIR in folders:
        del folders[len(folders) - 1 - folders[::-1].index(IMAGES_DIR)]
    return PurePosixPath(*folders, image_rel.stem).as_posix()


def _in_range(values: list[float]) -> bool:
    return all(-TOLERANCE <= v <= 1.0 + TOLERANCE for v in values)


class _LabelFile:
    """The lines of one label file -> annotations of its image (boxes in pixels)."""

    def __init__(self, path: Path, shown: str, camera: CameraRecord, names: list[str],
                 names_file: Path, log: SkipLog):
        self.path, self.shown, self.camera = path, shown, camera
        self.names, self.names_file, self.log = names, names_file, log

    def line(self, number: int, text: str) -> AnnotationRecord | None:
        where = f"{self.shown}:{number}"
        tokens = text.split()
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            bad = next(t for t in tokens if not _is_float(t))
            self.log.skip(where, f"not a number: {bad[:40]!r}")
            return None
        if not all(math.isfinite(v) for v in values):
            bad = next(t for t, v in zip(tokens, values, strict=True) if not math.isfinite(v))
            self.log.skip(where, f"not a number: {bad[:40]!r}")
            return None
        coords = values[1:]
        if len(coords) != 4 and (len(coords) < 6 or len(coords) % 2):
            self.log.skip(where, f"bad label line: {len(values)} values (expected class cx cy "
                                 "w h, or class and 3 or more x y points)")
            return None
        cls = values[0]
        if cls != int(cls) or not 0 <= cls < len(self.names):
            self.log.skip(where, f"unknown class: {tokens[0][:40]} is not a class index of "
                                 f"{self.names_file.name} (0..{len(self.names) - 1})")
            return None
        if not _in_range(coords):
            self.log.skip(where, f"box outside image: a coordinate outside 0..1 ({text[:80]})")
            return None
        if len(coords) == 4:
            cx, cy, w, h = coords
            if w <= 0 or h <= 0:
                self.log.skip(where, f"zero-size box: w {tokens[3]} h {tokens[4]}")
                return None
            x1, y1, x2, y2 = cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2
            if not _in_range([x1, y1, x2, y2]):
                self.log.skip(where, f"box outside image: edges {x1:.4g} {y1:.4g} "
                                     f"{x2:.4g} {y2:.4g} outside 0..1")
                return None
        else:
            xs, ys = coords[0::2], coords[1::2]
            x1, y1, x2, y2 = min(xs), min(ys), max(xs), max(ys)
            if x2 <= x1 or y2 <= y1:
                self.log.skip(where, "zero-size box: the polygon has no width or height")
                return None
        width, height = self.camera.width, self.camera.height
        box = (min(max(x1, 0.0), 1.0) * width, min(max(y1, 0.0), 1.0) * height,
               min(max(x2, 0.0), 1.0) * width, min(max(y2, 0.0), 1.0) * height)
        return AnnotationRecord(image_id=self.camera.image_id, box=box,
                                class_name=self.names[int(cls)])


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _orientation(image: Path, limits: ReadLimits) -> int:
    """The EXIF Orientation of a photo (1 when it has none or its EXIF is unusable)."""
    try:
        value = read_image_metadata(image, limits.max_pixels).ifd0.get(TAG_ORIENTATION)
    except DataError:
        return 1
    return value if isinstance(value, int) and value > 0 else 1


def read_yolo(src: Path, strict: bool = False, limits: ReadLimits | None = None
              ) -> DatasetRecords:
    """Read a YOLO export into records (images referenced by absolute path, no scenes).

    strict: stop at the first bad item (image, sidecar row, label line) with DataError;
    limits: the pixel cap and whether paths may lead outside src (ReadLimits). DataError
    naming the file when the class names are missing or incomplete.
    """
    src = Path(src).resolve()
    limits = limits or ReadLimits()
    if not src.is_dir():
        raise DataError("not a folder", src)
    names, names_file = read_class_names(src)
    images, by_images_dir, left_out = _pick_images(src)
    if not images:
        raise DataError("no JPEG or PNG images in this folder or below it", src)
    records = read_folder(src, strict=strict, limits=limits, images=images)
    log = SkipLog(strict, records.skipped)
    claimed = {label_path(PurePosixPath(p.relative_to(src).as_posix())) for p in images}
    by_path = {Path(c.image_path): c for c in records.cameras}
    new_ids = {c.image_id: _image_id(PurePosixPath(Path(c.image_path).relative_to(src)
                                                   .as_posix())) for c in records.cameras}
    taken = Counter(new_ids.values())
    cameras: list[CameraRecord] = []
    annotations: list[AnnotationRecord] = []
    background = label_files = 0
    for image in images:
        camera = by_path.get(image)
        if camera is None:
            continue  # skipped (and counted) by the folder reader
        rel = PurePosixPath(image.relative_to(src).as_posix())
        image_id = new_ids[camera.image_id] if taken[new_ids[camera.image_id]] == 1 \
            else camera.image_id
        split = SPLIT_NAMES.get(camera.split.lower(), camera.split) or split_from_path(rel)
        camera = replace(camera, image_id=image_id, split=split)
        label_rel = label_path(rel)
        label = src / label_rel
        if not label.is_file():
            background += 1
            cameras.append(camera)
            continue
        try:
            resolve_inside(src, label_rel.as_posix(), limits)
            text = _read_text(label, MAX_LABEL_BYTES)
        except DataError as exc:
            log.skip(label, f"bad label file: {skip_reason(exc)}")
            continue
        lines = [(k + 1, line) for k, line in enumerate(text.splitlines()) if line.strip()]
        orientation = _orientation(image, limits) if lines else 1
        if orientation != 1:
            log.skip(image, f"rotated image: EXIF Orientation {orientation}; YOLO boxes are "
                            "drawn on the turned picture, the camera on the stored pixels: "
                            "save the photo upright and prepare again")
            continue
        label_files += 1
        reader = _LabelFile(label, str(label), camera, names, names_file, log)
        found = [a for a in (reader.line(k, line) for k, line in lines) if a is not None]
        background += not lines
        annotations += found
        cameras.append(camera)
    _skip_orphan_labels(src, claimed, by_images_dir, log)
    records.cameras, records.annotations = cameras, annotations
    records.notes.insert(0, f"{len(names)} class name(s) from {names_file.name}; "
                            f"{label_files} label file(s) read, {background} image(s) "
                            "without objects (no or empty label file)")
    if left_out:
        where = "outside the images/ folders" if by_images_dir else "inside labels/ folders"
        records.notes.insert(1, f"{left_out} image(s) {where} not read")
    return records


def _skip_orphan_labels(src: Path, claimed: set[PurePosixPath], by_images_dir: bool,
                        log: SkipLog) -> None:
    """Count each label file under a 'labels' folder that no image claims."""
    for label in sorted(src.rglob("*.txt")):
        rel = PurePosixPath(label.relative_to(src).as_posix())
        if LABELS_DIR not in rel.parts[:-1] or rel in claimed or not _visible(label, src):
            continue
        stem = src / _image_stem(rel, by_images_dir)
        others = sorted(p.name for p in stem.parent.glob(f"{_glob_escape(stem.name)}.*")
                        if p.is_file() and p.suffix.lower() not in IMAGE_SUFFIXES)
        if others:
            log.skip(label, f"image format not read: {others[0]} (JPEG and PNG are read)")
        else:
            log.skip(label, f"label without image: no {stem.relative_to(src).as_posix()}"
                            ".jpg/.jpeg/.png")


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def looks_like_yolo(src: Path) -> bool:
    """classes.txt or data.yaml in src, and .txt files under labels/ (or */labels/)."""
    if not ((src / CLASSES_TXT).is_file() or (src / DATA_YAML).is_file()):
        return False
    return any(src.glob(f"{LABELS_DIR}/**/*.txt")) or any(src.glob(f"*/{LABELS_DIR}/*.txt"))
