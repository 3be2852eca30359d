"""Flat-ground projection between pixels and the local metric frame.

A camera at (east, north) metres with heading h degrees sits height_m above flat ground.
A pixel below the horizon sees the ground at distance height / tan(-tilt) along its
azimuth; a point on (or above) the ground projects back into the image.
"""

from __future__ import annotations

import numpy as np

from geograph_cli.geometry.cameras import CameraModel

DEFAULT_CAMERA_HEIGHT_M = 3.0


def ground_distance_m(tilt_deg: np.ndarray | float, height_m: float = DEFAULT_CAMERA_HEIGHT_M
                      ) -> np.ndarray:
    """Horizontal distance in metres to where a ray of the given tilt meets the ground.

    NaN for rays at or above the horizon (tilt >= 0), which never reach the ground.
    """
    t = np.radians(np.asarray(tilt_deg, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = height_m / np.tan(-t)
    return np.where(t < 0, d, np.nan)


def pixel_to_local(camera: CameraModel, heading_deg: float, x: np.ndarray | float,
                   y: np.ndarray | float, height_m: float = DEFAULT_CAMERA_HEIGHT_M,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels -> ground point relative to the camera.

    Returns (east, north, azimuth_deg, range_m): offsets in metres from the camera's
    ground point, the absolute azimuth (degrees from north) and the horizontal range.
    East/north/range are NaN where the pixel is at or above the horizon.
    """
    rel_az, tilt = camera.pixel_to_direction(x, y)
    azimuth = (heading_deg + rel_az) % 360.0
    rng = ground_distance_m(tilt, height_m)
    a = np.radians(azimuth)
    return rng * np.sin(a), rng * np.cos(a), azimuth, rng


def local_to_pixel(camera: CameraModel, heading_deg: float, east: np.ndarray | float,
                   north: np.ndarray | float, up: np.ndarray | float = 0.0,
                   height_m: float = DEFAULT_CAMERA_HEIGHT_M,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A point (east, north, up) metres relative to the camera's ground point -> pixels.

    ``up`` is the height above the ground (0 for a ground point). NaN where the camera
    model cannot see the point (behind a pinhole camera).
    """
    east = np.asarray(east, dtype=float)
    north = np.asarray(north, dtype=float)
    azimuth = np.degrees(np.arctan2(east, north))
    rng = np.hypot(east, north)
    tilt = np.degrees(np.arctan2(np.asarray(up, dtype=float) - height_m, rng))
    return camera.direction_to_pixel(azimuth - heading_deg, tilt)


def box_ground_point(boxes: np.ndarray, pixel_px: float = 1.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Where xyxy boxes (N, 4) pixels meet the ground -> (x, y) pixels, each (N,).

    A box's y1 is the lower edge of its lowest pixel row (VOC, COCO and ``geograph
    synth`` alike), so the object meets the ground inside that row: at y1 - pixel_px / 2
    on average, pixel_px being one pixel of the image the box was drawn on, in the boxes'
    units. Read at y1 itself, every flat-ground range comes out short by half a pixel of
    tilt (2 % at 20 m, 6 % at 60 m on a 1024-wide panorama). x is the box's centre.
    """
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    return (boxes[:, 0] + boxes[:, 2]) / 2.0, boxes[:, 3] - 0.5 * pixel_px
