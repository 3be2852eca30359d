"""Stage C's input: every detection's place in the map's metric frame.

``localise_detections`` projects each box's bottom centre to flat ground at the camera
height and refines it with the geo net -> DetectionPlaces: per detection (N,) the refined
(east, north) metres, the camera's (east, north) and the absolute bearing in degrees. A
detector-only run (mapping.detect.DetectorOnlyModel) has no geo net: its places are the
flat-ground projections, which triangulation and refinement then correct.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import (
    DetectionTable,
    DetectorOnlyModel,
    MapImages,
    cached_scene_batch,
    is_detector_only,
)
from geograph_cli.model.geograph import GeoGraphModel, node_geometry
from geograph_cli.model.geonet import refine_positions


@dataclass
class DetectionPlaces:
    """Per detection (N,): refined (east, north) metres in the map frame, the camera's
    (east, north), and the absolute bearing of the box's ground point in degrees."""

    pos: np.ndarray
    cam: np.ndarray
    bearing_deg: np.ndarray

    def moved(self, det_shift_m: np.ndarray, det_turn_deg: np.ndarray) -> DetectionPlaces:
        """These places under moved cameras: each detection's camera shifted by
        det_shift_m (N, 2) metres, its per-view position carried with it and turned
        clockwise by det_turn_deg (N,) degrees about it (a bearing b becomes b + turn),
        the bearing turned as well. Refinement, registration and the torchrun ranks all
        rebuild places with this."""
        cam = self.cam + det_shift_m
        return DetectionPlaces(cam + turned(self.pos - self.cam, det_turn_deg), cam,
                               self.bearing_deg + det_turn_deg)

    def take(self, rows: np.ndarray) -> DetectionPlaces:
        """The places of rows (an index or mask over the N detections)."""
        return DetectionPlaces(self.pos[rows], self.cam[rows], self.bearing_deg[rows])


def turned(vectors: np.ndarray, turn_deg: np.ndarray | float) -> np.ndarray:
    """(N, 2) east/north vectors turned clockwise by turn_deg degrees (one angle, or one
    per vector (N,)): a vector at bearing b comes out at bearing b + turn."""
    vectors = np.asarray(vectors, dtype=float).reshape(-1, 2)
    a = np.radians(turn_deg)
    return np.stack([vectors[:, 0] * np.cos(a) + vectors[:, 1] * np.sin(a),
                     -vectors[:, 0] * np.sin(a) + vectors[:, 1] * np.cos(a)], axis=1)


@torch.inference_mode()
def localise_detections(model: GeoGraphModel | DetectorOnlyModel, images: MapImages,
                        table: DetectionTable, frame: LocalFrame, chunk: int = 65536
                        ) -> DetectionPlaces:
    """Flat-ground projection + geo-net refinement of every detection, in chunks (the
    projection alone for a detector-only model)."""
    device = next(model.parameters()).device
    flat_only = is_detector_only(model)
    pos, cam, bearing = [], [], []
    for start in range(0, len(table), chunk):
        rows = slice(start, start + chunk)
        imgs, local = np.unique(table.image[rows], return_inverse=True)
        batch = cached_scene_batch(images, imgs, np.zeros(len(imgs), np.int64), 1, frame, device)
        view = torch.as_tensor(local.reshape(-1), device=device)
        geometry = node_geometry(model, batch, view,
                                 torch.as_tensor(table.boxes_model[rows], device=device))
        if flat_only:
            refined = geometry.cam_local + torch.stack(geometry.ground[:2], dim=1)
        else:
            refined = refine_positions(model.geonet, geometry.cam_local, geometry.ground,
                                       geometry.boxes_norm, model.config.metric_scale_m)
        pos.append(refined.double().cpu().numpy())
        cam.append(geometry.cam_local.double().cpu().numpy())
        bearing.append(geometry.ground[2].double().cpu().numpy())
    if not pos:
        return DetectionPlaces(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    return DetectionPlaces(np.concatenate(pos), np.concatenate(cam), np.concatenate(bearing))
