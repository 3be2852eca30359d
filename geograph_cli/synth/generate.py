"""Generate a synthetic city on disk: images, annotations, splits, truth and parameters.

The output is built in a hidden sibling staging folder (files.make_staging_dir) and renamed
into place at the end, so an interrupted or failed run leaves OUT as it was; a write that
fails (the disk full) is a RunError naming the file, with nothing left behind.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2

from geograph_cli import __version__
from geograph_cli.errors import RunError, UsageError
from geograph_cli.files import (
    apply_umask,
    backup_prefix,
    make_staging_dir,
    release_staging,
    swap_folder_into_place,
    write_failure,
)
from geograph_cli.geometry import LocalFrame
from geograph_cli.synth.city import City, build_city
from geograph_cli.synth.config import PANORAMA, SynthConfig
from geograph_cli.synth.render import Renderer, ViewAnnotation
from geograph_cli.synth.writers import (
    BoxRecord,
    coco_annotation,
    voc_xml,
    write_csv,
    write_json,
    write_split_files,
)

ProgressCallback = Callable[[int, int], None]  # (images done, images in all)


@dataclass(frozen=True)
class SynthSummary:
    """What was written: counts, and the wall time in seconds."""

    out_dir: Path
    kind: str
    images: int
    objects: int
    annotations: int
    seconds: float
    split_images: dict[str, int]


def generate_city(config: SynthConfig, out_dir: Path | str,
                  progress: ProgressCallback | None = None, overwrite: bool = False
                  ) -> SynthSummary:
    """Build the city of `config` and write it to out_dir: images, annotations (Pasadena
    VOC for panoramas, COCO for dashcam frames), truth/objects.csv, truth/cameras.csv and
    synth.json; progress(done, total) after each image.

    Raises UsageError if out_dir is a file, or a non-empty folder without overwrite;
    RunError if the finished folder cannot be moved into place.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    _check_output(out_dir, overwrite)
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = make_staging_dir(out_dir)
    except OSError as exc:
        raise RunError(write_failure(out_dir, exc)) from exc
    try:
        apply_umask(tmp, directory=True)  # mkdtemp's 0700 -> what mkdir() would give
        try:
            counts = _write_all(config, tmp, progress)
        except OSError as exc:
            raise RunError(write_failure(_in_out(exc, tmp, out_dir), exc)) from exc
        _move_into_place(tmp, out_dir)
    finally:
        release_staging(tmp)
    images, objects, annotations, split_images = counts
    return SynthSummary(out_dir, config.kind, images, objects, annotations,
                        time.perf_counter() - started, split_images)


def _in_out(exc: OSError, tmp: Path, out_dir: Path) -> Path:
    """The file a failed write was for, as it would have been named inside out_dir."""
    try:
        return out_dir / Path(str(exc.filename)).relative_to(tmp)
    except ValueError:
        return out_dir


def _check_output(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir} exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise UsageError(f"{out_dir} exists and is not empty (use --overwrite to replace it)")


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """Replace out_dir by tmp; the old folder is removed only once the new one is in place
    (files.swap_folder_into_place); RunError if a rename fails."""
    try:
        swap_folder_into_place(tmp, out_dir, backup_prefix(out_dir))
    except OSError as exc:
        raise RunError(write_failure(out_dir, exc)) from exc


def _box_records(anns: list[ViewAnnotation], frame: LocalFrame) -> list[BoxRecord]:
    out = []
    for a in anns:
        lat = lon = None
        if a.obj.labelled:
            glat, glon = frame.to_geo(a.obj.east, a.obj.north)
            lat, lon = float(glat), float(glon)
        out.append(BoxRecord(a.obj.class_name, a.box, a.difficult,
                             a.obj.instance_id if a.obj.labelled else None, lat, lon))
    return out


def _write_all(config: SynthConfig, root: Path, progress: ProgressCallback | None
               ) -> tuple[int, int, int, dict[str, int]]:
    """Render and write everything into root -> (images, objects, annotations, per split)."""
    city = build_city(config)
    frame = LocalFrame(*config.origin)
    renderer = Renderer(config)
    streets = {s.street_id: s for s in city.streets}
    on_street = {sid: city.objects_on(sid) for sid in streets}
    panorama = config.kind == PANORAMA
    image_dir = root / ("Images" if panorama else "images")
    image_dir.mkdir(parents=True)
    if panorama:
        (root / "Annotations").mkdir()
    coco_images: list[dict] = []
    coco_anns: list[dict] = []
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    n_annotations = 0
    encode = [int(cv2.IMWRITE_JPEG_QUALITY), config.jpeg_quality]
    for done, cam in enumerate(city.cameras, start=1):
        view = renderer.render(cam, streets[cam.street_id], on_street[cam.street_id],
                               city.facades[cam.street_id])
        ok, jpeg = cv2.imencode(".jpg", view.image, encode)
        if not ok:
            raise RunError(f"JPEG encoding failed for {cam.image_id}")
        (image_dir / f"{cam.image_id}.jpg").write_bytes(jpeg.tobytes())
        lat, lon = (float(v) for v in frame.to_geo(cam.noisy_east, cam.noisy_north))
        boxes = _box_records(view.annotations, frame)
        n_annotations += len(boxes)
        splits[cam.split].append(cam.image_id)
        if panorama:
            xml = voc_xml(cam.image_id, config.width, config.height, lat, lon,
                          cam.noisy_heading_deg, boxes)
            (root / "Annotations" / f"{cam.image_id}.xml").write_bytes(xml)
        else:
            image_num = cam.index + 1
            coco_images.append({
                "id": image_num, "file_name": f"{cam.image_id}.jpg",
                "width": config.width, "height": config.height,
                "pano_lat": lat, "pano_lng": lon,
                "projection": {"type": "perspective", "heading_deg": cam.noisy_heading_deg,
                               "hfov_deg": config.hfov_deg},
                "split": cam.split, "scene_id": cam.scene_id})
            for b in boxes:
                coco_anns.append(coco_annotation(len(coco_anns) + 1, image_num, b, 1))
        if progress is not None:
            progress(done, len(city.cameras))
    if panorama:
        write_split_files(root / "ImageSets" / "Main", splits)
    else:
        write_json(root / "annotations" / "instances.json", {
            "images": coco_images, "annotations": coco_anns,
            "categories": [{"id": 1, "name": config.annotated_class}],
            "scenes": _coco_scenes(city)})
    n_objects = _write_truth(city, frame, root / "truth")
    write_json(root / "synth.json", {
        "generator": "geograph synth", "geograph_version": __version__,
        "seed": config.seed, "parameters": config.to_dict(),
        "layout": "pasadena-voc" if panorama else "coco",
        "annotation_rule": {
            "min_visible_fraction": config.min_visible_fraction,
            "min_box_px": config.min_box_px,
            "difficult_below_fraction": config.difficult_below_fraction},
        "counts": {"images": len(city.cameras), "objects": n_objects,
                   "annotations": n_annotations,
                   "split_images": {k: len(v) for k, v in splits.items()}}})
    return len(city.cameras), n_objects, n_annotations, {k: len(v) for k, v in splits.items()}


def _coco_scenes(city: City) -> list[dict]:
    scenes: dict[int, dict] = {}
    for cam in city.cameras:
        entry = scenes.setdefault(cam.scene_id, {"id": cam.scene_id, "image_ids": [],
                                                 "split": cam.split})
        entry["image_ids"].append(cam.index + 1)
    return [scenes[k] for k in sorted(scenes)]


def _write_truth(city: City, frame: LocalFrame, folder: Path) -> int:
    """truth/objects.csv (objects of the annotated class) and truth/cameras.csv (true poses)."""
    annotated = [o for o in city.objects if o.annotated]
    rows = []
    for obj in annotated:
        lat, lon = (float(v) for v in frame.to_geo(obj.east, obj.north))
        rows.append([obj.instance_id, obj.class_name, lat, lon, int(obj.labelled),
                     obj.kind_detail, f"{obj.height_m:.2f}"])
    write_csv(folder / "objects.csv",
              ["instance_id", "class_name", "lat", "lon", "labelled", "species", "height_m"], rows)
    cams = []
    for cam in city.cameras:
        lat, lon = (float(v) for v in frame.to_geo(cam.east, cam.north))
        heading = cam.heading_deg % 360.0
        cams.append([cam.image_id, lat, lon, f"{heading:.6f}"])
    write_csv(folder / "cameras.csv", ["image_id", "lat", "lon", "heading_deg"], cams)
    return len(annotated)

