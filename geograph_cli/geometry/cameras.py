"""Camera intrinsics: pixel <-> viewing direction relative to the camera heading.

Directions are (relative azimuth, tilt) in degrees: relative azimuth is clockwise from
the camera heading, tilt is up from the horizon. Pixels are float (x to the right, y
down) in the original image; the pixel centre convention is continuous (x in [0, W)).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

ArrayLike = float | np.ndarray


def wrap_degrees(angle: ArrayLike) -> ArrayLike:
    """Wrap angles in degrees to [-180, 180)."""
    return (np.asarray(angle) + 180.0) % 360.0 - 180.0


class CameraModel(Protocol):
    """What every camera model offers; width and height are pixels."""

    width: int
    height: int
    kind: str

    def pixel_to_direction(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Pixels -> (relative azimuth, tilt) in degrees."""
        ...

    def direction_to_pixel(
        self, rel_azimuth_deg: ArrayLike, tilt_deg: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """(relative azimuth, tilt) in degrees -> pixels (NaN where not in view)."""
        ...

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able description; camera_from_dict rebuilds the model."""
        ...


@dataclass(frozen=True)
class Equirectangular:
    """A 360 x 180 degree panorama of width x height pixels (usually 2:1)."""

    width: int
    height: int
    kind: str = "equirectangular"

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    def pixel_to_direction(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Column x -> azimuth (x / W - 0.5) * 360; row y -> tilt (H/2 - y) * 180 / H."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        rel_az = (x / self.width - 0.5) * 360.0
        tilt = (self.height / 2.0 - y) * 180.0 / self.height
        return rel_az, tilt

    def direction_to_pixel(
        self, rel_azimuth_deg: ArrayLike, tilt_deg: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of pixel_to_direction; the azimuth is wrapped so x lies in [0, W)."""
        rel = wrap_degrees(np.asarray(rel_azimuth_deg, dtype=float))
        x = (rel / 360.0 + 0.5) * self.width
        y = self.height / 2.0 - np.asarray(tilt_deg, dtype=float) * self.height / 180.0
        return x, y

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Pinhole:
    """A perspective camera with centred principal point and horizontal field of view."""

    width: int
    height: int
    hfov_deg: float
    kind: str = "pinhole"

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not 0.0 < self.hfov_deg < 180.0:
            raise ValueError(f"horizontal field of view must be in (0, 180), got {self.hfov_deg}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @classmethod
    def from_focal_35mm(cls, width: int, height: int, focal_35mm: float) -> Pinhole:
        """From EXIF FocalLengthIn35mmFilm: the 36 mm film width maps to the long image side."""
        long_side = max(width, height)
        f_px = focal_35mm / 36.0 * long_side
        hfov = 2.0 * math.degrees(math.atan((width / 2.0) / f_px))
        return cls(width, height, hfov)

    def pixel_to_direction(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Zero pitch and roll: azimuth atan((x - cx) / f), tilt atan((cy - y) / f).

        The tilt is that of the ray through the pixel, i.e. measured in the vertical plane
        containing the ray: atan((cy - y) / sqrt(f^2 + (x - cx)^2)).
        """
        f = self.focal_px
        dx = np.asarray(x, dtype=float) - self.width / 2.0
        dy = self.height / 2.0 - np.asarray(y, dtype=float)
        rel_az = np.degrees(np.arctan2(dx, f))
        tilt = np.degrees(np.arctan2(dy, np.hypot(f, dx)))
        return rel_az, tilt

    def direction_to_pixel(
        self, rel_azimuth_deg: ArrayLike, tilt_deg: ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of pixel_to_direction; NaN for directions behind the camera."""
        f = self.focal_px
        az = np.radians(wrap_degrees(np.asarray(rel_azimuth_deg, dtype=float)))
        tilt = np.radians(np.asarray(tilt_deg, dtype=float))
        with np.errstate(invalid="ignore", divide="ignore"):
            forward = np.cos(az)
            dx = f * np.tan(az)
            dy = np.tan(tilt) * np.hypot(f, dx)
            x = np.where(forward > 1e-9, self.width / 2.0 + dx, np.nan)
            y = np.where(forward > 1e-9, self.height / 2.0 - dy, np.nan)
        return x, y

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def camera_from_dict(d: dict[str, Any]) -> Equirectangular | Pinhole:
    """Rebuild a camera model from its to_dict() output."""
    kind = d.get("kind", "equirectangular")
    if kind == "equirectangular":
        return Equirectangular(int(d["width"]), int(d["height"]))
    if kind == "pinhole":
        return Pinhole(int(d["width"]), int(d["height"]), float(d["hfov_deg"]))
    raise ValueError(f"unknown camera kind {kind!r}")
