"""What a map run reads: posed images and the scenes that group them.

``read_map_input`` takes a folder of posed photos (grouped by camera proximity) or a
prepared DATA folder (its own scenes, unless a radius or view count asks to regroup) and
returns a MapInput; images without a usable pose are listed in ``skipped``, never mapped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geograph_cli.data.records import CameraRecord, SceneRecord, SkippedItem
from geograph_cli.errors import DataError


@dataclass
class MapInput:
    """Posed images to map, their files, scenes (index lists into them) and what was skipped."""

    records: list[CameraRecord]
    paths: list[Path]
    scenes: list[list[int]]
    scene_names: list[str]
    skipped: list[SkippedItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    annotation_classes: frozenset[str] = frozenset()  # a prepared DATA's annotated classes


def skip_reason(message: str) -> str:
    """The category of a skip message: the part before the first ': '."""
    return message.split(": ", 1)[0] if ": " in message else message


def read_map_input(src: Path, split: str | None = None, limit: int | None = None,
                   radius_m: float | None = None, views: int | None = None,
                   max_heading_diff_deg: float = 60.0,
                   max_pixels: int | None = None) -> MapInput:
    """Images and scenes from a folder of posed photos or a prepared DATA folder.

    A prepared folder (with index.gpkg) keeps its own scenes unless radius_m or views is
    given; a photo folder is always grouped by camera proximity (group_cameras, defaults
    30 m and 4 views). limit: the first N images by id. Images whose heading is unknown
    are skipped ("no heading"). max_pixels: the folder reader's pixel cap (None: its
    default, 100 Mpx).
    """
    from geograph_cli.data.folder import read_folder
    from geograph_cli.data.grouping import group_cameras
    from geograph_cli.data.index import INDEX_NAME, PreparedDataset, drop_undecodable

    src = Path(src)
    skipped: list[SkippedItem] = []
    notes: list[str] = []
    dataset_scenes: list[SceneRecord] | None = None
    annotated: frozenset[str] = frozenset()
    if (src / INDEX_NAME).is_file():
        data = PreparedDataset.open(src)
        annotated = frozenset(a.class_name for boxes in data.annotations.values()
                              for a in boxes)
        cams = list(data.cameras.values())
        paths = {c.image_id: data.image_path(c.image_id) for c in cams}
        if radius_m is None and views is None and data.scenes:
            dataset_scenes = data.scenes_in(split)
            in_scenes = {i for s in dataset_scenes for i in s.image_ids}
            cams = [c for c in cams if c.image_id in in_scenes]
    else:
        from geograph_cli.data.imageinfo import ReadLimits

        limits = ReadLimits() if max_pixels is None else ReadLimits(max_pixels=max_pixels)
        records = read_folder(src.resolve(), limits=limits)
        drop_undecodable(records)  # the map's layers hold UTF-8 text only
        skipped.extend(records.skipped)
        notes.extend(records.notes)
        cams = records.cameras
        paths = {c.image_id: src / c.image_path if not Path(c.image_path).is_absolute()
                 else Path(c.image_path) for c in cams}
    if split is not None and dataset_scenes is None:
        cams = [c for c in cams if c.split == split]
    cams = sorted(cams, key=lambda c: c.image_id)
    if limit is not None:
        cams = cams[:limit]
    usable = []
    for c in cams:
        if np.isfinite(c.heading_deg) and np.isfinite(c.lat) and np.isfinite(c.lon):
            usable.append(c)
        else:
            skipped.append(SkippedItem(str(paths[c.image_id]),
                                       "no heading: the camera heading is unknown, so its "
                                       "boxes cannot be placed"))
    index = {c.image_id: k for k, c in enumerate(usable)}
    if dataset_scenes is None:
        grouped = group_cameras(usable, radius_m=30.0 if radius_m is None else radius_m,
                                views=4 if views is None else views,
                                max_heading_diff_deg=max_heading_diff_deg)
    else:
        grouped = dataset_scenes
    scenes, names = [], []
    for s in grouped:
        members = [index[i] for i in s.image_ids if i in index]
        if members:
            scenes.append(members)
            names.append(s.scene_id)
    return MapInput(usable, [paths[c.image_id] for c in usable], scenes, names, skipped, notes,
                    annotated)


def class_mismatch(inputs: MapInput, model_classes: list[str], src: Path) -> str | None:
    """A warning when a prepared DATA's annotations name none of the model's classes (a
    tree model on a city of signs maps nothing the data holds), else None."""
    if not inputs.annotation_classes or inputs.annotation_classes & set(model_classes):
        return None
    return (f"{src}: its annotations are of class {', '.join(sorted(inputs.annotation_classes))}"
            f" but the model finds {', '.join(model_classes)}: the map will hold none of "
            f"them (train a model on it: geograph train --data {src})")


def require_images(inputs: MapInput, src: Path) -> None:
    """DataError when nothing is left to map."""
    if not inputs.records:
        raise DataError("no image with a usable pose to map", path=src)
