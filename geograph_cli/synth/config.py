"""Parameters of a synthetic city: what `geograph synth` takes, and nothing else.

Lengths are metres, angles degrees, image sizes pixels. A config plus its seed fully
determines the output, byte for byte.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

PANORAMA = "panorama"
DASHCAM = "dashcam"
KINDS = (PANORAMA, DASHCAM)

DEFAULT_SIZES = {PANORAMA: (1664, 832), DASHCAM: (1280, 720)}
PASADENA = (34.1478, -118.1445)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic city and its images.

    kind: 'panorama' (equirectangular, class tree, Pasadena VOC layout) or 'dashcam'
    (forward pinhole frames, class sign, COCO layout).
    width, height: image size in pixels; 0 means the default of the kind.
    gps_noise_m: sigma in metres of the noise added to each of east and north of the
    camera position written to the metadata; heading_noise_deg likewise for the heading.
    tree_density: trees per 10 m of curb (each side of the street).
    sign_density: signs per 100 m of curb (each side), dashcam only.
    distractor_fraction: share of the annotated-class objects written without an
    instance label (no <ID>, detection_key 99).
    val_fraction, test_fraction: share of the scenes (4 consecutive cameras) per split.
    """

    kind: str = PANORAMA
    cameras: int = 40
    width: int = 0
    height: int = 0
    hfov_deg: float = 90.0
    seed: int = 0
    gps_noise_m: float = 2.0
    heading_noise_deg: float = 2.0
    tree_density: float = 1.0
    sign_density: float = 4.0
    distractor_fraction: float = 0.1
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    origin: tuple[float, float] = PASADENA
    jpeg_quality: int = 92
    camera_height_m: float = 3.0
    scene_size: int = 4
    min_box_px: float = 8.0
    min_visible_fraction: float = 0.3
    difficult_below_fraction: float = 0.7
    max_range_m: float = 70.0
    cameras_per_street: int = 24

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        w, h = DEFAULT_SIZES[self.kind]
        if self.width == 0:
            object.__setattr__(self, "width", w)
        if self.height == 0:
            object.__setattr__(self, "height", h)
        checks = {
            "cameras": self.cameras > 0,
            "width": self.width > 0,
            "height": self.height > 0,
            "hfov_deg": 0.0 < self.hfov_deg < 180.0,
            "gps_noise_m": self.gps_noise_m >= 0.0,
            "heading_noise_deg": self.heading_noise_deg >= 0.0,
            "tree_density": self.tree_density > 0.0,
            "sign_density": self.sign_density > 0.0,
            "distractor_fraction": 0.0 <= self.distractor_fraction <= 1.0,
            "val_fraction": 0.0 <= self.val_fraction <= 1.0,
            "test_fraction": 0.0 <= self.test_fraction <= 1.0,
            "val_fraction + test_fraction": self.val_fraction + self.test_fraction <= 1.0,
            "origin": (-90.0 <= self.origin[0] <= 90.0 and -180.0 <= self.origin[1] <= 180.0
                       and all(math.isfinite(v) for v in self.origin)),
            "jpeg_quality": 1 <= self.jpeg_quality <= 100,
            "camera_height_m": self.camera_height_m > 0.0,
            "scene_size": self.scene_size > 0,
            "cameras_per_street": self.cameras_per_street >= self.scene_size,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid synth parameter(s): {', '.join(bad)}")

    @property
    def annotated_class(self) -> str:
        """The one class the images are annotated with."""
        return "tree" if self.kind == PANORAMA else "sign"

    def to_dict(self) -> dict[str, Any]:
        """JSON-able parameters (for synth.json)."""
        d = asdict(self)
        d["origin"] = list(self.origin)
        return d
