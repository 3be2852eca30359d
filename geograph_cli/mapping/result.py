"""What a finished map run holds, for the layers, the pictures and the summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.merge import FusedObjects
from geograph_cli.mapping.options import MapStats


@dataclass
class MapResult:
    """Everything the map layers need; labels (N,) map object per detection (-1 none)."""

    images: MapImages
    ok_image: np.ndarray  # (M,) bool: decoded and detected
    table: DetectionTable
    places: DetectionPlaces
    labels: np.ndarray
    fused: FusedObjects
    frame: LocalFrame
    classes: list[str]
    stats: MapStats
    camera_shift_m: np.ndarray | None = None  # (M, 2) refined minus GPS, metres
    heading_shift_deg: np.ndarray | None = None  # (M,) refined minus compass, degrees
