"""A plain folder of geotagged photos (JPEG / PNG, searched recursively) -> DatasetRecords.

Each photo's pose comes from a sidecar CSV row when there is one, else from its own
metadata (geograph_cli.data.exif). The sidecar is ``poses.csv`` in the folder, or the only
``*.csv`` there, or a file given explicitly; its columns are

    image,lat,lon,heading[,camera][,hfov_deg][,height_m][,split]

with image a path relative to the folder (or a bare file name when that is unique), lat/lon
in degrees, heading in degrees clockwise from true north, camera 'equirectangular' or
'pinhole', hfov_deg the pinhole's horizontal field of view, height_m the camera height above
the ground in metres. The image file is still opened (header only) for its pixel size.

A photo found through a symlink that leads outside the folder is skipped ('path outside
dataset') unless ``ReadLimits(allow_absolute_paths=True)``; a photo whose header claims
more than ``ReadLimits.max_pixels`` pixels is skipped ('image too large'); whatever
Pillow raises on one photo's header skips that photo, never the run.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geograph_cli.data.exif import (
    DEFAULT_HFOV_DEG,
    PoseNote,
    camera_for_image,
    read_image_metadata,
    read_image_pose_notes,
)
from geograph_cli.data.imageinfo import PARSE_ERRORS, ReadLimits, resolve_inside
from geograph_cli.data.records import CameraRecord, DatasetRecords, SkippedItem
from geograph_cli.errors import DataError
from geograph_cli.geometry import Equirectangular, Pinhole

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png"}
REQUIRED_COLUMNS = ("image", "lat", "lon", "heading")
OPTIONAL_COLUMNS = ("camera", "hfov_deg", "height_m", "split")
CAMERA_KINDS = ("equirectangular", "pinhole")


@dataclass
class SidecarRow:
    """One CSV row: the pose of one image. Angles in degrees, height in metres."""

    line: int
    image: str
    lat: float
    lon: float
    heading_deg: float
    camera_kind: str | None = None
    hfov_deg: float | None = None
    height_m: float | None = None
    split: str = ""


def find_images(src: Path) -> list[Path]:
    """JPEG and PNG files under src (any case of extension), hidden folders skipped, sorted."""
    found = []
    for path in src.rglob("*"):
        relative = path.relative_to(src).parts
        if any(part.startswith(".") for part in relative):
            continue
        if path.suffix.lower() in IMAGE_SUFFIXES and path.is_file():
            found.append(path)
    return sorted(found)


def find_sidecar(src: Path, notes: list[str]) -> Path | None:
    """poses.csv in src, else the single *.csv in src; None (with a note) when ambiguous."""
    candidates = sorted(p for p in src.iterdir() if p.suffix.lower() == ".csv" and p.is_file())
    for path in candidates:
        if path.name.lower() == "poses.csv":
            return path
    if len(candidates) == 1:
        return candidates[0]
    if len(candidates) > 1:
        names = ", ".join(p.name for p in candidates)
        notes.append(f"several CSV files and no poses.csv in {src} ({names}): none used as sidecar")
    return None


def _number(row: dict[str, str], column: str, where: str, csv_path: Path) -> float:
    text = (row.get(column) or "").strip()
    try:
        value = float(text)
    except ValueError:
        raise DataError(
            f"{where}: {column} {text!r} is not a number", csv_path, "bad csv row"
        ) from None
    if not math.isfinite(value):
        raise DataError(f"{where}: {column} {text!r} is not finite", csv_path, "bad csv row")
    return value


def _optional_number(row: dict[str, str], column: str, where: str, csv_path: Path) -> float | None:
    if not (row.get(column) or "").strip():
        return None
    return _number(row, column, where, csv_path)


def parse_sidecar_row(row: dict[str, str], line: int, csv_path: Path) -> SidecarRow:
    """Validate one CSV row (keys already lower-case); DataError names the file and line."""
    where = f"line {line}"

    def bad(message: str) -> DataError:
        return DataError(f"{where}: {message}", csv_path, "bad csv row")

    image = (row.get("image") or "").strip()
    if not image:
        raise bad("image is empty")
    lat = _number(row, "lat", where, csv_path)
    lon = _number(row, "lon", where, csv_path)
    heading = _number(row, "heading", where, csv_path)
    if not -90.0 <= lat <= 90.0:
        raise bad(f"lat {lat:g} is outside -90..90")
    if not -180.0 <= lon <= 180.0:
        raise bad(f"lon {lon:g} is outside -180..180")
    if not -360.0 <= heading <= 360.0:
        raise bad(f"heading {heading:g} is outside -360..360 degrees")
    kind = (row.get("camera") or "").strip().lower() or None
    if kind is not None and kind not in CAMERA_KINDS:
        raise bad(f"camera {kind!r} is not one of {', '.join(CAMERA_KINDS)}")
    hfov = _optional_number(row, "hfov_deg", where, csv_path)
    if hfov is not None and not 0.0 < hfov < 180.0:
        raise bad(f"hfov_deg {hfov:g} is outside (0, 180)")
    height = _optional_number(row, "height_m", where, csv_path)
    if height is not None and height <= 0.0:
        raise bad(f"height_m {height:g} must be positive")
    return SidecarRow(
        line=line,
        image=image.replace("\\", "/").removeprefix("./"),
        lat=lat,
        lon=lon,
        heading_deg=heading % 360.0,
        camera_kind=kind,
        hfov_deg=hfov,
        height_m=height,
        split=(row.get("split") or "").strip(),
    )


def read_sidecar(csv_path: Path) -> tuple[list[SidecarRow], list[DataError]]:
    """All rows of a sidecar CSV: (good rows, one DataError per bad row).

    A file that cannot be read or lacks a required column raises DataError at once.
    """
    try:
        with open(csv_path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if header is None:
                raise DataError("the CSV file is empty", csv_path, "bad csv")
            columns = [name.strip().lower() for name in header]
            missing = [name for name in REQUIRED_COLUMNS if name not in columns]
            if missing:
                raise DataError(
                    f"missing column(s) {', '.join(missing)}; the header must have "
                    f"{','.join(REQUIRED_COLUMNS)} (optional: {','.join(OPTIONAL_COLUMNS)})",
                    csv_path,
                    "bad csv",
                )
            rows: list[SidecarRow] = []
            errors: list[DataError] = []
            for cells in reader:
                line = reader.line_num
                if not any(cell.strip() for cell in cells):
                    continue
                if len(cells) != len(columns):
                    errors.append(
                        DataError(
                            f"line {line}: {len(cells)} fields, the header has {len(columns)}",
                            csv_path,
                            "bad csv row",
                        )
                    )
                    continue
                try:
                    row = dict(zip(columns, cells, strict=True))
                    rows.append(parse_sidecar_row(row, line, csv_path))
                except DataError as exc:
                    errors.append(exc)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"cannot read the CSV file ({exc})", csv_path, "bad csv") from exc
    return rows, errors


def _sidecar_camera(row: SidecarRow, image: Path, notes: list[PoseNote],
                    max_pixels: int | None) -> dict[str, Any]:
    """The camera for a CSV row: its camera / hfov_deg columns, else the image's metadata."""
    meta = read_image_metadata(image, max_pixels)
    if row.camera_kind == "equirectangular":
        return Equirectangular(meta.width, meta.height).to_dict()
    if row.hfov_deg is not None:
        return Pinhole(meta.width, meta.height, row.hfov_deg).to_dict()
    if meta.exif_error is None and row.camera_kind is None:
        return camera_for_image(meta, notes)
    if meta.exif_error is None:
        # camera 'pinhole' without hfov_deg: the EXIF 35 mm focal length if it has one.
        camera = camera_for_image(meta, notes)
        if camera["kind"] == "pinhole":
            return camera
    notes.append(
        PoseNote(
            f"sidecar row without hfov_deg and no usable EXIF focal length: pinhole with "
            f"a default {DEFAULT_HFOV_DEG:g} degree field of view"
        )
    )
    return Pinhole(meta.width, meta.height, DEFAULT_HFOV_DEG).to_dict()


def _record_from_row(row: SidecarRow, image: Path, notes: list[PoseNote],
                     max_pixels: int | None) -> CameraRecord:
    record = CameraRecord(
        image_id=image.stem,
        image_path=str(image),
        lat=row.lat,
        lon=row.lon,
        heading_deg=row.heading_deg,
        camera=_sidecar_camera(row, image, notes, max_pixels),
        split=row.split,
        heading_ref="true",
        source="csv",
    )
    if row.height_m is not None:
        record.height_m = row.height_m
    return record


def _match_rows(
    rows: list[SidecarRow], images: list[Path], src: Path
) -> tuple[dict[Path, SidecarRow], list[SidecarRow]]:
    """CSV rows by image path (relative path first, then a unique file name); unmatched rows."""
    by_relative = {image.relative_to(src).as_posix(): image for image in images}
    by_name: dict[str, list[Path]] = defaultdict(list)
    for image in images:
        by_name[image.name].append(image)
    matched: dict[Path, SidecarRow] = {}
    unmatched: list[SidecarRow] = []
    for row in rows:
        image = by_relative.get(row.image)
        if image is None and len(by_name.get(row.image, [])) == 1:
            image = by_name[row.image][0]
        if image is None:
            unmatched.append(row)
        else:
            matched[image] = row  # a later row for the same image wins, as in a dict
    return matched, unmatched


def summarise_notes(per_image: list[tuple[Path, list[PoseNote]]]) -> list[str]:
    """'N images: <text> (e.g. a.jpg)' per distinct note, with the range of any values."""
    grouped: dict[str, list[tuple[Path, float | None]]] = defaultdict(list)
    for path, notes in per_image:
        for note in notes:
            grouped[note.text].append((path, note.value))
    lines = []
    for text, items in grouped.items():
        values = [v for _, v in items if v is not None]
        span = ""
        if values:
            low, high = min(values), max(values)
            span = f" {low:.2f}" if math.isclose(low, high) else f" {low:.2f} to {high:.2f}"
        count = len(items)
        noun = "image" if count == 1 else "images"
        lines.append(f"{count} {noun}: {text}{span} (e.g. {items[0][0].name})")
    return lines


def _image_id(image: Path, src: Path) -> str:
    """The image path relative to src, without its suffix, with '/' separators."""
    return image.relative_to(src).with_suffix("").as_posix()


def read_folder(src: Path, strict: bool = False, sidecar: Path | None = None,
                limits: ReadLimits | None = None,
                images: list[Path] | None = None) -> DatasetRecords:
    """Poses of every JPEG / PNG under src (recursive), from a sidecar CSV or image metadata.

    strict: raise the DataError of the first bad item (image or CSV row) instead of skipping
    it; by default bad items land in ``skipped`` with their reason and reading goes on.
    limits: the pixel cap and whether symlinks may lead outside src (ReadLimits); images:
    the photos to read (files under src) instead of every one found below src.
    Returns DatasetRecords with cameras (image_id = path relative to src without suffix) and
    notes (one line per kind of remark, with counts). Reads headers only.
    """
    src = Path(src)
    limits = limits or ReadLimits()
    if not src.is_dir():
        raise DataError("not a folder", src, "not a folder")
    records = DatasetRecords()
    images = find_images(src) if images is None else sorted(images)
    if not images:
        raise DataError("no JPEG or PNG images in this folder or below it", src, "no images")
    sidecar_path = Path(sidecar) if sidecar is not None else find_sidecar(src, records.notes)
    if sidecar is not None and not sidecar_path.is_file():
        raise DataError("sidecar CSV not found", sidecar_path, "bad csv")

    def skip(path: Path | str, error: DataError) -> None:
        if strict:
            raise error
        message = str(error)
        if error.path and message.startswith(f"{error.path}: "):
            message = message[len(error.path) + 2 :]
        if not message.startswith(f"{error.reason}: "):
            message = f"{error.reason}: {message}"  # the summary counts the part before ': '
        records.skipped.append(SkippedItem(str(path), message))

    rows_by_image: dict[Path, SidecarRow] = {}
    if sidecar_path is not None:
        try:
            rows, row_errors = read_sidecar(sidecar_path)
        except DataError as exc:
            # Any lone CSV is only a guess at a sidecar: one that is not a pose table
            # (e.g. a tracks file beside the photos) is left alone. poses.csv or a file
            # given explicitly must be right.
            if sidecar is not None or sidecar_path.name.lower() == "poses.csv":
                raise
            records.notes.append(f"{sidecar_path.name} is not a pose table, not used ({exc})")
            sidecar_path, rows, row_errors = None, [], []
    if sidecar_path is not None:
        for error in row_errors:
            skip(sidecar_path, error)
        rows_by_image, unmatched = _match_rows(rows, images, src)
        for row in unmatched:
            skip(
                sidecar_path,
                DataError(
                    f"line {row.line}: image {row.image!r} is not under {src}",
                    sidecar_path,
                    "image not found",
                ),
            )
        records.notes.append(
            f"{len(rows_by_image)} of {len(images)} images posed by the sidecar {sidecar_path}"
        )

    per_image_notes: list[tuple[Path, list[PoseNote]]] = []
    seen_ids: dict[str, Path] = {}
    for image in images:
        image_id = _image_id(image, src)
        if image_id in seen_ids:
            skip(
                image,
                DataError(
                    f"{image_id!r} is also {seen_ids[image_id].name}",
                    image,
                    "duplicate image id",
                ),
            )
            continue
        notes: list[PoseNote] = []
        try:  # the per-photo boundary
            resolve_inside(src, image.relative_to(src).as_posix(), limits)
            row = rows_by_image.get(image)
            if row is not None:
                record = _record_from_row(row, image, notes, limits.max_pixels)
            else:
                record, notes = read_image_pose_notes(image, limits.max_pixels)
        except DataError as exc:
            skip(image, exc)
            continue
        except PARSE_ERRORS as exc:  # a parser failure no narrower handler foresaw
            skip(image, DataError(f"corrupt metadata: {type(exc).__name__}: {str(exc)[:200]}",
                                  image, "corrupt metadata"))
            continue
        record.image_id = image_id
        seen_ids[image_id] = image
        records.cameras.append(record)
        per_image_notes.append((image, notes))

    records.notes.extend(summarise_notes(per_image_notes))
    return records
