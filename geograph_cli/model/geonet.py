"""Geo-localisation refinement: flat-ground projection + a learnt metric correction.

Each view's box is projected to the ground (``metadata.ground_offsets``); a small MLP
reads that geometry and the box and regresses an (east, north) correction in metres in
the scene's local frame. Flat terrain, a wrong camera height or a box that does not reach
the trunk's foot bias the projection mostly along the ray, which the net learns to undo.
An object's position is the mean of its views' refined positions.
"""

from __future__ import annotations

import torch
from torch import nn

GEO_INPUT_DIM = 9


def geo_inputs(ground: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
               boxes_norm: torch.Tensor, scale_m: float) -> torch.Tensor:
    """(n, 9): projected offset / scale (2), bearing sin/cos (2), range / scale, box / size (4).

    ground: (east, north, azimuth_deg, range_m) of each box from ``ground_offsets``;
    boxes_norm: (n, 4) xyxy divided by image width/height.
    """
    east, north, azimuth, rng = ground
    a = torch.deg2rad(azimuth)
    return torch.cat([
        torch.stack([east, north], dim=1) / scale_m,
        torch.stack([torch.sin(a), torch.cos(a)], dim=1),
        (rng / scale_m)[:, None],
        boxes_norm,
    ], dim=1)


class GeoNet(nn.Module):
    """MLP: geo_inputs (n, 9) -> correction (n, 2) metres (east, north).

    The last layer starts at zero, so an untrained net returns the flat-ground projection.
    """

    def __init__(self, hidden_dim: int = 64, scale_m: float = 10.0) -> None:
        super().__init__()
        self.scale_m = scale_m
        self.mlp = nn.Sequential(
            nn.Linear(GEO_INPUT_DIM, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
            nn.Linear(hidden_dim, 2),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """inputs (n, 9) -> metric correction (n, 2) metres."""
        return self.mlp(inputs) * self.scale_m


def refine_positions(geonet: GeoNet, cam_local: torch.Tensor,
                     ground: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
                     boxes_norm: torch.Tensor, scale_m: float) -> torch.Tensor:
    """Refined (east, north) metres in the scene frame, (n, 2).

    cam_local: (n, 2) each node's camera position; ground, boxes_norm as in ``geo_inputs``.
    """
    projected = cam_local + torch.stack([ground[0], ground[1]], dim=1)
    return projected + geonet(geo_inputs(ground, boxes_norm, scale_m))


def geo_loss(refined: torch.Tensor, truth: torch.Tensor, scale_m: float) -> torch.Tensor:
    """MSE of refined vs true positions (n, 2) metres, in units of scale_m, scalar.

    Rows whose truth is NaN (position unknown) are left out; 0 (with a graph) if none.
    Dividing by the scale keeps a 10 m error at loss 1 rather than 100.
    """
    known = torch.isfinite(truth).all(dim=1)
    if not bool(known.any()):
        return refined.sum() * 0.0
    err = (refined[known] - truth[known]) / scale_m
    return err.square().sum(dim=1).mean()


def object_positions(positions: torch.Tensor, object_id: torch.Tensor, num_objects: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over views: positions (n, 2), object_id (n,) -> (k, 2) metres and (k,) counts."""
    sums = positions.new_zeros(num_objects, 2)
    sums.index_add_(0, object_id, positions)
    counts = torch.bincount(object_id, minlength=num_objects)
    return sums / counts.clamp(min=1)[:, None].to(positions.dtype), counts
