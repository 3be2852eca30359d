"""Camera models, flat-ground projection, geodesy and ray triangulation.

Conventions (shared by every module; docs/design.md, "Conventions"):
- heading and azimuth: degrees clockwise from true north;
- equirectangular W x H: column W/2 looks along the heading, column x has azimuth
  heading + (x / W - 0.5) * 360; row y has tilt (H/2 - y) * 180 / H degrees (up positive);
- pinhole: principal point at the centre, azimuth = heading + atan((x - cx) / f),
  tilt = atan((cy - y) / sqrt(f^2 + (x - cx)^2)), the tilt of the ray through the pixel
  (atan((cy - y) / f) on the centre column);
- an object's ground point is the bottom centre of its box; flat ground at camera height
  below the camera; metric work in a local east/north frame in metres.
"""

from geograph_cli.geometry.cameras import (
    CameraModel,
    Equirectangular,
    Pinhole,
    camera_from_dict,
)
from geograph_cli.geometry.geodesy import EARTH_RADIUS_M, LocalFrame, haversine_m
from geograph_cli.geometry.projection import (
    box_ground_point,
    ground_distance_m,
    local_to_pixel,
    pixel_to_local,
)
from geograph_cli.geometry.triangulation import Triangulation, triangulate_rays

__all__ = [
    "EARTH_RADIUS_M",
    "CameraModel",
    "Equirectangular",
    "LocalFrame",
    "Pinhole",
    "Triangulation",
    "box_ground_point",
    "camera_from_dict",
    "ground_distance_m",
    "haversine_m",
    "local_to_pixel",
    "pixel_to_local",
    "triangulate_rays",
]
