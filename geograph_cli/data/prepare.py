"""``geograph prepare``: any supported dataset -> one prepared folder with ``index.gpkg``.

The output is built in a hidden temporary folder beside DATA and renamed into place at the
end, so an interrupted or failed run leaves no half-written DATA (and an existing DATA is
only replaced, with --overwrite, once the new one is complete).
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

from geograph_cli.data.imageinfo import IMAGE_SUFFIXES, reason_category
from geograph_cli.data.index import write_index
from geograph_cli.data.records import NO_INSTANCE, DatasetRecords, SkippedItem
from geograph_cli.errors import DataError, UsageError

FORMATS = ("auto", "pasadena", "coco", "folder")


def _has_images(folder: Path) -> bool:
    if not folder.is_dir():
        return False
    return any(p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() for p in folder.iterdir())


def detect_format(src: Path) -> str:
    """'pasadena' (Annotations/*.xml), 'coco' (annotations/*.json) or 'folder' (images only).

    Raises DataError "unknown layout" naming src otherwise.
    """
    src = Path(src)
    if not src.is_dir():
        raise DataError("not a folder", path=src)
    if any((src / "Annotations").glob("*.xml")):
        return "pasadena"
    if any((src / "annotations").glob("*.json")):
        return "coco"
    if _has_images(src) or _has_images(src / "images") or _has_images(src / "Images"):
        return "folder"
    raise DataError("unknown layout: expected Annotations/*.xml (Pasadena VOC), "
                    "annotations/*.json (COCO) or a folder of geotagged images", path=src)


def read_source(src: Path, fmt: str, strict: bool = False) -> DatasetRecords:
    """Read src with the reader of fmt ('pasadena', 'coco' or 'folder')."""
    if fmt == "pasadena":
        from geograph_cli.data.pasadena import read_pasadena

        return read_pasadena(src, strict=strict)
    if fmt == "coco":
        from geograph_cli.data.coco import read_coco

        return read_coco(src, strict=strict)
    if fmt == "folder":
        from geograph_cli.data.folder import read_folder

        return read_folder(src, strict=strict)
    raise UsageError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")


@dataclass
class PrepareSummary:
    """Counts for the summary table; views per instance = distinct images showing it."""

    source: Path
    out: Path
    fmt: str
    images: int
    annotations: int
    instances: int
    views_min: int
    views_median: float
    views_max: int
    scenes: int
    classes: list[str]
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_items: list[SkippedItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def class_order(records: DatasetRecords) -> list[str]:
    """Class names in model order: sorted, so the order never depends on file order."""
    return sorted({a.class_name for a in records.annotations})


def summarise(records: DatasetRecords, src: Path, out: Path, fmt: str,
              classes: list[str]) -> PrepareSummary:
    """The counts a user checks after prepare."""
    views: dict[int, set[str]] = defaultdict(set)
    for ann in records.annotations:
        if ann.instance_id != NO_INSTANCE:
            views[ann.instance_id].add(ann.image_id)
    counts = sorted(len(v) for v in views.values())
    skipped = Counter(reason_category(item.reason) for item in records.skipped)
    return PrepareSummary(
        source=src, out=out, fmt=fmt, images=len(records.cameras),
        annotations=len(records.annotations), instances=len(views),
        views_min=counts[0] if counts else 0,
        views_median=float(statistics.median(counts)) if counts else 0.0,
        views_max=counts[-1] if counts else 0, scenes=len(records.scenes), classes=classes,
        skipped=dict(sorted(skipped.items())), skipped_items=list(records.skipped),
        notes=list(records.notes),
    )


def _check_paths(src: Path, out: Path, overwrite: bool) -> None:
    if not src.is_dir():
        raise UsageError(f"SRC {src} is not a folder")
    if out == src or out in src.parents:
        raise UsageError(f"--out {out} would contain or replace SRC {src}; choose another folder")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UsageError(f"--out {out} exists and is not empty (use --overwrite to replace it)")


def _stored_path(image: Path, out: Path) -> str:
    """Relative to DATA when the image lies inside it, else absolute."""
    try:
        return image.relative_to(out).as_posix()
    except ValueError:
        return str(image)


def _place_images(records: DatasetRecords, src: Path, staging: Path, out: Path,
                  copy: bool) -> None:
    """Copy images into staging/images/ (with --copy) and set the paths the index stores.

    A reader's relative image path is taken relative to src.
    """
    cameras = []
    for cam in records.cameras:
        image = Path(cam.image_path)
        image = image if image.is_absolute() else src / image
        if copy:
            rel = Path("images") / f"{cam.image_id}{image.suffix.lower()}"
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(image, staging / rel)
            cameras.append(replace(cam, image_path=rel.as_posix()))
        else:
            cameras.append(replace(cam, image_path=_stored_path(image.resolve(), out)))
    records.cameras = cameras


def _drop_unknown_scene_members(records: DatasetRecords) -> None:
    known = {c.image_id for c in records.cameras}
    scenes = []
    for scene in records.scenes:
        members = [i for i in scene.image_ids if i in known]
        if members:
            scenes.append(replace(scene, image_ids=members))
    records.scenes = scenes


def _swap_into_place(staging: Path, out: Path) -> None:
    """Rename staging to out; an existing out is moved aside first and removed after."""
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / out.name)
    try:
        os.replace(staging, out)
    except OSError:
        if old is not None:
            os.replace(old / out.name, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def prepare_dataset(src: Path, out: Path, fmt: str = "auto", strict: bool = False,
                    copy: bool = False, overwrite: bool = False) -> PrepareSummary:
    """Read src (format fmt or auto-detected) and write the prepared folder out.

    strict: the first bad item raises DataError (nothing is written); copy: images are
    copied into out/images/ instead of referenced; overwrite: replace a non-empty out.
    """
    src, out = Path(src).resolve(), Path(out).resolve()
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    _check_paths(src, out, overwrite)
    fmt = detect_format(src) if fmt == "auto" else fmt
    if fmt == "folder" and src in out.parents:
        # The folder reader walks src recursively: it would read DATA's own copies next time.
        raise UsageError(f"--out {out} lies inside SRC {src}; with --format folder choose a "
                         "folder outside it")
    records = read_source(src, fmt, strict=strict)
    if not records.cameras:
        reasons = Counter(reason_category(s.reason) for s in records.skipped)
        detail = ", ".join(f"{n} {r}" for r, n in reasons.most_common()) or "none found"
        raise DataError(f"no usable image with a pose ({detail})", path=src)
    _drop_unknown_scene_members(records)
    classes = class_order(records)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _place_images(records, src, staging, out, copy)
        write_index(records, staging, classes,
                    extra_meta={"source_format": fmt, "source_path": str(src),
                                "notes": "\n".join(records.notes)})
        _swap_into_place(staging, out)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return summarise(records, src, out, fmt, classes)
