"""``geograph prepare``: any supported dataset -> one prepared folder with ``index.gpkg``.

The output is built in a hidden temporary folder beside DATA and renamed into place at the
end, so an interrupted or failed run leaves no half-written DATA (and an existing DATA is
only replaced, with --overwrite, once the new one is complete). The two renames of that
swap run with Ctrl-C held back; should the process die between them all the same (kill -9,
power loss), the next ``prepare`` to the same DATA puts the old copy back from its hidden
``.DATA.old-*`` folder first. A staging folder left by a killed run is removed by the next
run writing the same DATA (files.remove_stale_staging); a write that fails (the disk full)
is a RunError naming DATA, with nothing left behind. Images whose file name is not UTF-8
are skipped and counted (index.drop_undecodable): the index holds UTF-8 text only.

--overwrite replaces only a folder that is a prepared dataset (it holds ``index.gpkg``),
never SRC or a folder that contains SRC or the images the new index refers to.
"""

from __future__ import annotations

import errno
import os
import shutil
import statistics
import uuid
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

from geograph_cli.data.imageinfo import IMAGE_SUFFIXES, ReadLimits, reason_category
from geograph_cli.data.index import INDEX_NAME, drop_undecodable, write_index
from geograph_cli.data.records import NO_INSTANCE, DatasetRecords, SkippedItem
from geograph_cli.errors import DataError, RunError, UsageError
from geograph_cli.files import (
    apply_umask,
    backup_prefix,
    make_staging_dir,
    release_staging,
    swap_folder_into_place,
    write_failure,
)

# A copy that fails with one of these failed at DATA, not at the image read.
_OUT_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.ENAMETOOLONG)

FORMATS = ("auto", "pasadena", "coco", "yolo", "folder")


def _has_images(folder: Path) -> bool:
    if not folder.is_dir():
        return False
    return any(p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() for p in folder.iterdir())


def detect_format(src: Path) -> str:
    """'pasadena' (Annotations/*.xml), 'coco' (annotations/*.json), 'yolo' (labels/*.txt and
    classes.txt or data.yaml) or 'folder' (images only).

    Raises DataError "unknown layout" naming src otherwise.
    """
    src = Path(src)
    if not src.is_dir():
        raise DataError("not a folder", path=src)
    if any((src / "Annotations").glob("*.xml")):
        return "pasadena"
    if any((src / "annotations").glob("*.json")):
        return "coco"
    from geograph_cli.data.yolo import looks_like_yolo

    if looks_like_yolo(src):
        return "yolo"
    if _has_images(src) or _has_images(src / "images") or _has_images(src / "Images"):
        return "folder"
    raise DataError("unknown layout: expected Annotations/*.xml (Pasadena VOC), "
                    "annotations/*.json (COCO), labels/*.txt with classes.txt or data.yaml "
                    "(YOLO) or a folder of geotagged images", path=src)


def read_source(src: Path, fmt: str, strict: bool = False,
                limits: ReadLimits | None = None) -> DatasetRecords:
    """Read src with the reader of fmt ('pasadena', 'coco', 'yolo' or 'folder')."""
    if fmt == "pasadena":
        from geograph_cli.data.pasadena import read_pasadena

        return read_pasadena(src, strict=strict, limits=limits)
    if fmt == "coco":
        from geograph_cli.data.coco import read_coco

        return read_coco(src, strict=strict, limits=limits)
    if fmt == "yolo":
        from geograph_cli.data.yolo import read_yolo

        return read_yolo(src, strict=strict, limits=limits)
    if fmt == "folder":
        from geograph_cli.data.folder import read_folder

        return read_folder(src, strict=strict, limits=limits)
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
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UsageError(f"--out {out} exists and is not empty (use --overwrite to replace "
                             "it)")
        if not (out / INDEX_NAME).is_file():
            raise UsageError(f"--out {out} is not a prepared dataset (no {INDEX_NAME}): "
                             "--overwrite replaces only what prepare writes; remove it "
                             "yourself or choose another folder")


def _check_images_outside(records: DatasetRecords, src: Path, out: Path) -> None:
    """Refuse to replace an out that holds images the new index would refer to."""
    if not out.is_dir():
        return
    for cam in records.cameras:
        image = Path(cam.image_path)
        image = (image if image.is_absolute() else src / image).resolve()
        if image.is_relative_to(out):
            raise UsageError(f"--out {out} holds {image}, an image of SRC: replacing it would "
                             "delete the images the new index refers to")


def _copy_name(image_id: str, suffix: str) -> Path:
    """images/<image_id><suffix>, or a flattened name when the id is not a plain
    relative path (absolute, '..', empty parts), so a copy never lands outside images/."""
    parts = image_id.split("/")
    if all(part not in ("", ".", "..") for part in parts) and "\\" not in image_id \
            and "\x00" not in image_id and not Path(image_id).is_absolute():
        return Path("images", *parts[:-1], f"{parts[-1]}{suffix}")
    flat = "".join(c if c.isalnum() or c in "-_." else "_" for c in image_id).strip("._")
    tag = uuid.uuid5(uuid.NAMESPACE_URL, image_id).hex[:8]  # keeps flattened names apart
    return Path("images") / f"{flat[:80] or 'image'}-{tag}{suffix}"


def _stored_path(image: Path, out: Path) -> str:
    """Relative to DATA when the image lies inside it, else absolute."""
    try:
        return image.relative_to(out).as_posix()
    except ValueError:
        return str(image)


class PrepareProgress:
    """What prepare_dataset reports as it goes; the defaults report nothing.

    begin(stage, total): stage 'read', 'copy' (with copy=True; total images) or 'index'
    starts (total None: size unknown); advance(count): count more items of it done;
    end(stage, summary): it ended, summary its counts in words.
    """

    def begin(self, stage: str, total: int | None = None) -> None:
        pass

    def advance(self, count: int = 1) -> None:
        pass

    def end(self, stage: str, summary: str) -> None:
        pass


def _place_images(records: DatasetRecords, src: Path, staging: Path, out: Path,
                  copy: bool, progress: PrepareProgress | None = None) -> None:
    """Copy images into staging/images/ (with --copy) and set the paths the index stores.

    A reader's relative image path is taken relative to src; progress hears each copy.
    """
    progress = progress or PrepareProgress()
    cameras = []
    images_dir = (staging / "images").resolve()
    for cam in records.cameras:
        image = Path(cam.image_path)
        image = image if image.is_absolute() else src / image
        if copy:
            rel = _copy_name(cam.image_id, image.suffix.lower())
            target = staging / rel
            if not target.resolve().is_relative_to(images_dir):  # never write outside DATA
                raise DataError(f"image id {cam.image_id!r} would be copied outside "
                                f"{out / 'images'}", path=image)
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                shutil.copy2(image, target)
            except OSError as exc:
                if exc.errno in _OUT_ERRNOS:
                    raise RunError(write_failure(out / rel, exc)) from exc
                raise DataError(f"cannot copy the image into DATA ({exc.strerror})",
                                path=image) from exc
            apply_umask(target, directory=False)
            cameras.append(replace(cam, image_path=rel.as_posix()))
            progress.advance(1)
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
    """Rename staging to out (files.swap_folder_into_place); an existing out is moved aside
    to .OUT.old-*/, which recover_interrupted_swap undoes after a harder kill."""
    swap_folder_into_place(staging, out, backup_prefix(out))


def recover_interrupted_swap(out: Path) -> str | None:
    """Put back an out that a killed prepare had moved aside (.OUT.old-*/OUT) and not yet
    replaced; returns a note saying so, or None when there was nothing to recover."""
    if out.exists() or not out.parent.is_dir():
        return None
    hidden = sorted((p / out.name for p in out.parent.glob(f"{backup_prefix(out)}*")
                     if (p / out.name / INDEX_NAME).is_file()),
                    key=lambda p: p.stat().st_mtime)
    if not hidden:
        return None
    os.replace(hidden[-1], out)
    shutil.rmtree(hidden[-1].parent, ignore_errors=True)
    return (f"{out} was missing after an interrupted prepare: restored the previous "
            f"dataset from {hidden[-1].parent.name}")


def prepare_dataset(src: Path, out: Path, fmt: str = "auto", strict: bool = False,
                    copy: bool = False, overwrite: bool = False,
                    limits: ReadLimits | None = None,
                    progress: PrepareProgress | None = None) -> PrepareSummary:
    """Read src (format fmt or auto-detected) and write the prepared folder out.

    strict: the first bad item raises DataError (nothing is written); copy: images are
    copied into out/images/ instead of referenced; overwrite: replace a non-empty out
    that is a prepared dataset; limits: the readers' pixel cap and path policy; progress
    hears the stages read, copy (with copy) and index.
    """
    progress = progress or PrepareProgress()
    src, out = Path(src).resolve(), Path(out).resolve()
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    recovered = recover_interrupted_swap(out)
    _check_paths(src, out, overwrite)
    fmt = detect_format(src) if fmt == "auto" else fmt
    if fmt in ("folder", "yolo") and src in out.parents:
        # The folder reader walks src recursively: it would read DATA's own copies next time.
        raise UsageError(f"--out {out} lies inside SRC {src}; with --format {fmt} choose a "
                         "folder outside it")
    progress.begin("read")
    records = read_source(src, fmt, strict=strict, limits=limits)
    progress.end("read", f"{len(records.cameras)} image(s), {len(records.annotations)} "
                         f"annotation(s) ({fmt}), {len(records.skipped)} skipped")
    if recovered:
        records.notes.insert(0, recovered)
    drop_undecodable(records, strict=strict)
    if not records.cameras:
        reasons = Counter(reason_category(s.reason) for s in records.skipped)
        detail = ", ".join(f"{n} {r}" for r, n in reasons.most_common()) or "none found"
        raise DataError(f"no usable image with a pose ({detail})", path=src)
    _drop_unknown_scene_members(records)
    if not copy:
        _check_images_outside(records, src, out)
    classes = class_order(records)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = make_staging_dir(out)
    except OSError as exc:
        raise RunError(write_failure(out, exc)) from exc
    try:
        apply_umask(staging, directory=True)  # mkdtemp makes it 0700; DATA gets the umask
        if copy:
            progress.begin("copy", len(records.cameras))
        _place_images(records, src, staging, out, copy, progress)
        if copy:
            progress.end("copy", f"{len(records.cameras)} image(s) to {out / 'images'}")
        progress.begin("index")
        write_index(records, staging, classes,
                    extra_meta={"source_format": fmt, "source_path": str(src),
                                "notes": "\n".join(records.notes)},
                    shown_as=out / INDEX_NAME)
        _swap_into_place(staging, out)
        progress.end("index", f"{out / INDEX_NAME}")
    except OSError as exc:
        raise RunError(write_failure(out, exc)) from exc
    finally:
        release_staging(staging)
    return summarise(records, src, out, fmt, classes)
