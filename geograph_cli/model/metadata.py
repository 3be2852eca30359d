"""Camera metadata for graph nodes, and a differentiable torch flat-ground projection.

Two node encodings (``GeoGraphConfig.metadata``):

- ``'paper'``: the paper's coarse pose M = (camera lat, lng, heading), one vector per view.
  Raw degrees vary by ~1e-4 inside a scene, so the camera position is given as its
  offset (east, north) in metres from the scene's mean camera position, divided by a
  scale (default 20 m, about the spread of a scene's cameras), and the heading as
  (sin, cos) so 359 deg and 1 deg are neighbours. 4 values.
- ``'relative'``: where the node's box lands on flat ground: the bottom centre of the box
  projected with the camera model, as a position in the scene frame (camera offset plus
  the projected offset, relative to the scene's mean camera, / scale), the absolute
  bearing as (sin, cos) and the range / scale. Two views of one tree give nearby
  positions, which the paper's encoding leaves the GNN to work out. 5 values.
- ``'none'``: no metadata (Table 2's first row). 0 values.

The projection follows ``geometry.pixel_to_local`` (the geometry package's conventions) but
clamps the depression angle below at ``min_depression_deg``, so rays at or above the
horizon give a finite, far range instead of NaN and gradients stay bounded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

METADATA_KINDS = ("paper", "relative", "none")
DEFAULT_MIN_DEPRESSION_DEG = 1.5


def metadata_dim(kind: str) -> int:
    """Number of metadata values per node for an encoding kind."""
    dims = {"paper": 4, "relative": 5, "none": 0}
    if kind not in dims:
        raise ValueError(f"metadata encoding must be one of {METADATA_KINDS}, got {kind!r}")
    return dims[kind]


@dataclass
class CameraParams:
    """Per-view camera intrinsics as tensors, (V,) each: flag, pixels, pixels."""

    is_panorama: torch.Tensor
    width: torch.Tensor
    height: torch.Tensor
    focal_px: torch.Tensor

    def index(self, view: torch.Tensor) -> CameraParams:
        """The parameters of each node's view; view: (n,) long."""
        return CameraParams(self.is_panorama[view], self.width[view], self.height[view],
                            self.focal_px[view])


def camera_params(cameras: list[dict[str, Any]], device: torch.device | str = "cpu"
                  ) -> CameraParams:
    """Camera-model dicts (geometry ``to_dict``) -> tensors; focal is 1 for panoramas."""
    is_pano, width, height, focal = [], [], [], []
    for cam in cameras:
        kind = cam.get("kind", "equirectangular")
        w, h = float(cam["width"]), float(cam["height"])
        if kind == "equirectangular":
            f = 1.0
        elif kind == "pinhole":
            f = (w / 2.0) / math.tan(math.radians(float(cam["hfov_deg"])) / 2.0)
        else:
            raise ValueError(f"unknown camera kind {kind!r}")
        is_pano.append(kind == "equirectangular")
        width.append(w)
        height.append(h)
        focal.append(f)
    return CameraParams(
        torch.tensor(is_pano, dtype=torch.bool, device=device),
        torch.tensor(width, dtype=torch.float32, device=device),
        torch.tensor(height, dtype=torch.float32, device=device),
        torch.tensor(focal, dtype=torch.float32, device=device),
    )


def pixel_direction(cam: CameraParams, x: torch.Tensor, y: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels (n,) -> (relative azimuth, tilt) in degrees, (n,) each; cam indexed per node."""
    pano_az = (x / cam.width - 0.5) * 360.0
    pano_tilt = (cam.height / 2.0 - y) * 180.0 / cam.height
    dx = x - cam.width / 2.0
    dy = cam.height / 2.0 - y
    pin_az = torch.rad2deg(torch.atan2(dx, cam.focal_px))
    pin_tilt = torch.rad2deg(torch.atan2(dy, torch.hypot(cam.focal_px, dx)))
    return (torch.where(cam.is_panorama, pano_az, pin_az),
            torch.where(cam.is_panorama, pano_tilt, pin_tilt))


def ground_offsets(cam: CameraParams, heading_deg: torch.Tensor, x: torch.Tensor,
                   y: torch.Tensor, height_m: torch.Tensor,
                   min_depression_deg: float = DEFAULT_MIN_DEPRESSION_DEG,
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat-ground projection of pixels, differentiable in x and y; all inputs (n,).

    Returns (east, north, azimuth_deg, range_m): metres from the camera's ground point,
    absolute azimuth in [0, 360) degrees, horizontal range in metres. Equal to
    ``geometry.pixel_to_local`` wherever the depression exceeds ``min_depression_deg``.
    """
    rel_az, tilt = pixel_direction(cam, x, y)
    azimuth = torch.remainder(heading_deg + rel_az, 360.0)
    depression = torch.clamp(-tilt, min=min_depression_deg)
    rng = height_m / torch.tan(torch.deg2rad(depression))
    a = torch.deg2rad(azimuth)
    return rng * torch.sin(a), rng * torch.cos(a), azimuth, rng


def box_bottom_centre(boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """xyxy boxes (n, 4) pixels -> bottom centre (x, y), (n,) each.

    The raw lower edge (not geometry.box_ground_point's half pixel up): the geo net
    learned its range correction on this reading, so changing it means retraining."""
    return (boxes[:, 0] + boxes[:, 2]) / 2.0, boxes[:, 3]


def scene_centres(cam_local: torch.Tensor, view_scene: torch.Tensor, num_scenes: int
                  ) -> torch.Tensor:
    """Mean camera position (east, north) metres of each scene, (S, 2)."""
    sums = torch.zeros(num_scenes, 2, dtype=cam_local.dtype, device=cam_local.device)
    sums.index_add_(0, view_scene, cam_local)
    counts = torch.bincount(view_scene, minlength=num_scenes).clamp(min=1)
    return sums / counts[:, None].to(cam_local.dtype)


def paper_encoding(cam_offset: torch.Tensor, heading_deg: torch.Tensor, scale_m: float
                   ) -> torch.Tensor:
    """(n, 4): camera offset from the scene centre / scale, sin and cos of the heading."""
    h = torch.deg2rad(heading_deg)
    return torch.cat([cam_offset / scale_m, torch.sin(h)[:, None], torch.cos(h)[:, None]],
                     dim=1)


def relative_encoding(cam_offset: torch.Tensor, ground_east: torch.Tensor,
                      ground_north: torch.Tensor, azimuth_deg: torch.Tensor,
                      range_m: torch.Tensor, scale_m: float) -> torch.Tensor:
    """(n, 5): projected ground point in the scene frame / scale, bearing sin/cos, range / scale."""
    position = cam_offset + torch.stack([ground_east, ground_north], dim=1)
    a = torch.deg2rad(azimuth_deg)
    return torch.cat([position / scale_m, torch.sin(a)[:, None], torch.cos(a)[:, None],
                      (range_m / scale_m)[:, None]], dim=1)


def node_metadata(kind: str, cam_offset: torch.Tensor, heading_deg: torch.Tensor,
                  ground: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                  scale_m: float) -> torch.Tensor:
    """The chosen encoding for n nodes, (n, metadata_dim(kind)).

    cam_offset: (n, 2) metres of each node's camera from its scene centre; heading_deg (n,);
    ground: ``ground_offsets`` of each node's box bottom centre.
    """
    if kind == "paper":
        return paper_encoding(cam_offset, heading_deg, scale_m)
    if kind == "relative":
        return relative_encoding(cam_offset, *ground, scale_m=scale_m)
    if kind == "none":
        return cam_offset.new_zeros(cam_offset.shape[0], 0)
    raise ValueError(f"metadata encoding must be one of {METADATA_KINDS}, got {kind!r}")
