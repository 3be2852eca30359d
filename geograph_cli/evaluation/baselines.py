"""Baselines for ``geograph eval``: re-identification from geometry alone.

The geometry-only baseline takes the model's detections of one scene and forgets their
appearance: each detection becomes a line of bearing from its camera (the azimuth of the
box's bottom centre) with a flat-ground range as depth (``geometry.pixel_to_local``, camera
height from the metadata), the camera id being the image, so two detections of one image
are never one object. ``bearings.triangulate.map_bearings_geo`` clusters them by the
consistency of their triangulated positions; a detection no multi-view object takes
becomes a one-view object at its flat-ground point (as the model also outputs one-view
objects).

Edge scores, so that re-ID mAP and edge P/R/F1 are defined for it:
``s_ij = 0.5 + 0.5 q_ij`` for two detections in the same object and ``s_ij = 0.49 q_ij``
otherwise, with ``q_ij = exp(-d_ij^2 / (2 sigma^2))`` where d_ij is the distance (metres)
between the two detections' flat-ground points and sigma = ``score_sigma_m``. Thresholding at
0.5 gives back the clustering exactly; within each side the ranking follows how close
the two detections land on the ground (q = 0 where a box reaches above the horizon).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geograph_cli.bearings.triangulate import NO_OBJECT, BearingParams, map_bearings_geo
from geograph_cli.geometry import box_ground_point, camera_from_dict, pixel_to_local
from geograph_cli.model.batch import SceneBatch

# Synthetic and Street View poses are off by about 2 m and 2 degrees: a wider bearing
# sigma than the mapper's default, and the GPS error in the uncertainty. The depth
# tolerance (20 % + 2 m of the flat-ground range) was chosen on the synthetic train split
# with ground-truth boxes: re-ID mAP 0.08 at the mapper's 50 %, 0.56 at 20 %, 0.69 at 15 %;
# 20 % leaves room for real, not quite flat, streets.
GEOMETRY_PARAMS = BearingParams(bearing_sigma_deg=3.0, camera_sigma_m=2.0, depth_rel_tol=0.2,
                                single_view=True)
SAME_OBJECT_FLOOR = 0.5
OTHER_OBJECT_CEILING = 0.49


@dataclass(frozen=True)
class SceneAssociation:
    """One scene's association of d detections into k objects.

    edge_scores (d, d) in [0, 1]; object_id (d,) 0..k-1, -1 for a detection in no object;
    object_lat, object_lon (k,) degrees; object_score (k,); object_views (k,).
    """

    edge_scores: np.ndarray
    object_id: np.ndarray
    object_lat: np.ndarray
    object_lon: np.ndarray
    object_score: np.ndarray
    object_views: np.ndarray


@dataclass(frozen=True)
class DetectionRays:
    """Per detection (d,): camera lat/lon (degrees), azimuth (degrees from north), flat-
    ground range (metres, NaN above the horizon), camera id, and the ground point
    (east, north) metres from the first camera's position in a common frame (NaN if none)."""

    cam_lat: np.ndarray
    cam_lon: np.ndarray
    azimuth_deg: np.ndarray
    range_m: np.ndarray
    camera: np.ndarray
    ground: np.ndarray


def detection_rays(batch: SceneBatch, view: np.ndarray, boxes: np.ndarray) -> DetectionRays:
    """Bearing, range and ground point of detections (d,) with boxes (d, 4) model-input
    pixels in the batch's global views ``view``."""
    view = np.asarray(view, dtype=int).reshape(-1)
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    # Model-input boxes: the pixel they were drawn on is not known here, and half of
    # one (a few % of range) is far below the proximity's sigma: read the raw edge.
    x, y = box_ground_point(boxes, pixel_px=0.0)
    az, rng = np.zeros(len(view)), np.full(len(view), np.nan)
    ground = np.full((len(view), 2), np.nan)
    latlon = batch.cam_latlon.detach().cpu().double().numpy()
    cam_local = batch.cam_local.detach().cpu().double().numpy()
    headings = batch.cam_heading_deg.detach().cpu().double().numpy()
    heights = batch.cam_height_m.detach().cpu().double().numpy()
    for v in np.unique(view):
        at = view == v
        camera = camera_from_dict(batch.cameras[v])
        east, north, az[at], rng[at] = pixel_to_local(camera, float(headings[v]), x[at], y[at],
                                                      float(heights[v]))
        ground[at] = np.column_stack([east, north]) + cam_local[v]
    return DetectionRays(latlon[view, 0], latlon[view, 1], az, rng, view, ground)


def ground_proximity(ground: np.ndarray, sigma_m: float) -> np.ndarray:
    """(d, d) exp(-d_ij^2 / (2 sigma^2)) of ground points (d, 2) metres; 0 where unknown."""
    diff = ground[:, None, :] - ground[None, :, :]
    dist2 = np.sum(diff * diff, axis=-1)
    q = np.exp(-dist2 / (2.0 * sigma_m ** 2))
    return np.where(np.isfinite(q), q, 0.0)


def geometry_association(batch: SceneBatch, view: np.ndarray, boxes: np.ndarray,
                         params: BearingParams = GEOMETRY_PARAMS, score_sigma_m: float = 5.0
                         ) -> SceneAssociation:
    """The geometry-only baseline on one scene's detections (module docstring)."""
    rays = detection_rays(batch, view, boxes)
    d = len(rays.azimuth_deg)
    if d == 0:
        empty = np.zeros(0)
        return SceneAssociation(np.zeros((0, 0)), np.zeros(0, dtype=int), empty, empty, empty,
                                np.zeros(0, dtype=int))
    mapped = map_bearings_geo(rays.cam_lat, rays.cam_lon, rays.azimuth_deg, rays.range_m,
                              rays.camera, params)
    object_id = mapped.result.assignment.astype(int)
    same = (object_id[:, None] == object_id[None, :]) & (object_id[:, None] != NO_OBJECT)
    q = ground_proximity(rays.ground, score_sigma_m)
    scores = np.where(same, SAME_OBJECT_FLOOR + (1.0 - SAME_OBJECT_FLOOR) * q,
                      OTHER_OBJECT_CEILING * q)
    np.fill_diagonal(scores, 1.0)
    return SceneAssociation(scores, object_id, mapped.lat, mapped.lon, mapped.result.score,
                            mapped.result.n_views)
