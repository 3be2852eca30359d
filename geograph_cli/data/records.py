"""The records every reader produces and every consumer (train, map, eval) reads.

A prepared dataset is cameras (one per image), annotations (boxes with class, instance id
and true object position) and scenes (groups of image ids seen together).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

NO_INSTANCE = -1  # an annotated object without an instance label (a distractor)


@dataclass
class CameraRecord:
    """One image and its coarse pose.

    image_path: as the index stores it, relative to the prepared folder or absolute;
    lat, lon: degrees (EPSG:4326); heading_deg: clockwise from true north;
    camera: a camera model's to_dict() (kind, width, height[, hfov_deg]) in pixels;
    height_m: camera height above the ground in metres;
    heading_ref: 'true', 'magnetic', 'track' (course over ground) or 'unknown'.
    """

    image_id: str
    image_path: str
    lat: float
    lon: float
    heading_deg: float
    camera: dict[str, Any]
    height_m: float = 3.0
    split: str = ""
    heading_ref: str = "true"
    source: str = ""

    @property
    def width(self) -> int:
        return int(self.camera["width"])

    @property
    def height(self) -> int:
        return int(self.camera["height"])


@dataclass
class AnnotationRecord:
    """One ground-truth box: xyxy in pixels of the original image.

    instance_id: NO_INSTANCE (-1) when the object carries no instance label;
    obj_lat, obj_lon: the object's true position in degrees, NaN when unknown.
    """

    image_id: str
    box: tuple[float, float, float, float]
    class_name: str
    instance_id: int = NO_INSTANCE
    difficult: bool = False
    obj_lat: float = math.nan
    obj_lon: float = math.nan


@dataclass
class SceneRecord:
    """A group of images that look at the same place; source 'dataset' or 'group'."""

    scene_id: str
    image_ids: list[str]
    split: str = ""
    source: str = "dataset"


@dataclass
class SkippedItem:
    """An input item a reader could not use: the file and the reason, for the summary."""

    path: str
    reason: str


@dataclass
class DatasetRecords:
    """Everything a reader found, and what it skipped."""

    cameras: list[CameraRecord] = field(default_factory=list)
    annotations: list[AnnotationRecord] = field(default_factory=list)
    scenes: list[SceneRecord] = field(default_factory=list)
    skipped: list[SkippedItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
