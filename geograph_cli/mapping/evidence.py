"""Objects scored by their evidence: how many cameras saw them, how many should have, and
how well their rays agree.

Positions are (east, north) metres in the map's metric frame; bearings are degrees
clockwise from north.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_MAX_RANGE_M = 30.0
# By default a map drops the objects scoring under this share of the median score of its
# objects of their class: duplicates of a tree made from a few far views and lone false
# objects score low against the trees most cameras agree on. A share of the map's own
# median, not a fixed score, so the cut follows a detector whose scores run lower on
# unfamiliar images. 0.55 was best of 0.45-0.65 for F1 at 4 m on the eleven fresh
# synthetic cities; `check` would take a little more (docs/results-synthetic.md, "Score cut and far
# views").
MIN_SCORE_SHARE = 0.55


@dataclass(frozen=True)
class EvidenceConfig:
    """How an object's score is made.

    max_range_m: cameras farther than this are not expected to see the object (None:
    estimated from the map, see visible_range_m); edge_margin_deg: a pinhole camera is
    expected to see an object only this far inside its field of view; position_sigma_m:
    the ray-residual scale (the camera position noise, metres).
    """

    max_range_m: float | None = None
    range_quantile: float = 0.9
    edge_margin_deg: float = 3.0
    position_sigma_m: float = 2.0


def views_per_object(labels: np.ndarray, det_image: np.ndarray) -> np.ndarray:
    """(K,) distinct images among each object's detections (labels (N,), -1 for none)."""
    has = labels >= 0
    if not has.any():
        return np.zeros(0, dtype=np.int64)
    k = int(labels.max()) + 1
    pairs = np.unique(labels[has] * (int(det_image.max()) + 1) + det_image[has])
    return np.bincount(pairs // (int(det_image.max()) + 1), minlength=k).astype(np.int64)


def visible_range_m(labels: np.ndarray, det_image: np.ndarray, det_cam: np.ndarray,
                    obj_pos: np.ndarray, quantile: float = 0.9) -> float:
    """The camera-to-object distance within which detections happen, metres.

    The `quantile` of the distances from each camera to the objects it saw, over objects
    seen from at least two images (whose positions are triangulated, so reliable);
    DEFAULT_MAX_RANGE_M when there are none.
    """
    has = labels >= 0
    if not has.any():
        return DEFAULT_MAX_RANGE_M
    obj = labels[has]
    multi = views_per_object(labels, det_image)[obj] >= 2
    if not multi.any():
        return DEFAULT_MAX_RANGE_M
    dist = np.linalg.norm(obj_pos[obj[multi]] - det_cam[has][multi], axis=1)
    return float(np.quantile(dist, quantile))


def expected_views(obj_pos: np.ndarray, cam_pos: np.ndarray, cam_heading_deg: np.ndarray,
                   cam_hfov_deg: np.ndarray, max_range_m: float, edge_margin_deg: float = 3.0
                   ) -> np.ndarray:
    """(K,) how many cameras should see each object: within max_range_m, and for a pinhole
    camera (hfov < 360) inside its field of view by edge_margin_deg. Occlusion is not
    modelled, so this is an upper bound.

    obj_pos (K, 2), cam_pos (C, 2) metres; cam_heading_deg (C,); cam_hfov_deg (C,)
    degrees, 360 for panoramas.
    """
    obj_pos = np.asarray(obj_pos, float).reshape(-1, 2)
    if len(obj_pos) == 0 or len(cam_pos) == 0:
        return np.zeros(len(obj_pos), dtype=np.int64)
    cam_pos = np.asarray(cam_pos, float).reshape(-1, 2)
    pairs = cKDTree(obj_pos).sparse_distance_matrix(cKDTree(cam_pos), max_range_m,
                                                    output_type="ndarray")
    obj, cam = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    d = obj_pos[obj] - cam_pos[cam]
    bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    off = np.abs((bearing - cam_heading_deg[cam] + 180.0) % 360.0 - 180.0)
    hfov = np.asarray(cam_hfov_deg, float)[cam]
    seen = (hfov >= 360.0) | (off <= hfov / 2.0 - edge_margin_deg)
    return np.bincount(obj[seen], minlength=len(obj_pos)).astype(np.int64)


def ray_residuals_m(labels: np.ndarray, det_cam: np.ndarray, det_bearing_deg: np.ndarray,
                    obj_pos: np.ndarray) -> np.ndarray:
    """(K,) root-mean-square distance (metres) from each object to its detections' rays.

    A ray is the half-line from the camera along the bearing; a point behind the camera
    is as far from the ray as from the camera.
    """
    n_obj = len(obj_pos)
    out = np.zeros(n_obj)
    has = labels >= 0
    if n_obj == 0 or not has.any():
        return out
    obj = labels[has]
    b = np.radians(det_bearing_deg[has])
    u = np.stack([np.sin(b), np.cos(b)], axis=1)
    d = obj_pos[obj] - det_cam[has]
    along = np.einsum("ij,ij->i", d, u)
    across = d[:, 0] * u[:, 1] - d[:, 1] * u[:, 0]
    dist2 = np.where(along >= 0, across ** 2, (d ** 2).sum(axis=1))
    sums = np.bincount(obj, weights=dist2, minlength=n_obj)
    counts = np.bincount(obj, minlength=n_obj)
    return np.sqrt(sums / np.maximum(counts, 1))


def evidence_score(det_score_mean: np.ndarray, n_views: np.ndarray,
                   expected: np.ndarray, residual_m: np.ndarray,
                   position_sigma_m: float = 2.0) -> np.ndarray:
    """(K,) object score in [0, 1]: mean detection score x sqrt(views seen / views
    expected) x ray consistency exp(-max(0, (residual / sigma)^2 - 1) / 2).

    An object seen by 1 of 6 cameras that should have seen it keeps 0.41 of its detection
    score; 5 of 6, 0.91. A residual within position_sigma_m costs nothing.
    """
    n_views = np.asarray(n_views, float)
    ratio = np.minimum(1.0, n_views / np.maximum(np.asarray(expected, float), n_views))
    ratio = np.where(n_views > 0, ratio, 0.0)
    excess = np.maximum(0.0, (np.asarray(residual_m) / position_sigma_m) ** 2 - 1.0)
    return np.asarray(det_score_mean) * np.sqrt(ratio) * np.exp(-0.5 * excess)


def score_cut(score: np.ndarray, min_score: float | None,
              share: float = MIN_SCORE_SHARE) -> float:
    """The score under which objects are dropped: min_score, or where it is None share x
    the median of score (K,) (0 when there is no object)."""
    if min_score is not None:
        return float(min_score)
    return share * float(np.median(score)) if len(score) else 0.0


def class_score_cuts(score: np.ndarray, class_index: np.ndarray, min_score: float | None,
                     share: float = MIN_SCORE_SHARE) -> dict[int, float]:
    """score_cut per class index present in class_index (K,): each class against its own
    median, since a detector's scores run at a level of their own for each class."""
    return {int(c): score_cut(score[class_index == c], min_score, share)
            for c in np.unique(class_index)}


def drop_objects(labels: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Labels (N,) with the objects not in the mask keep (K,) removed (their detections
    -1) and the others renumbered 0..k-1 in order. With no object left (K = 0, every
    detection an outlier) every label is -1: an empty map, not an error."""
    labels = np.asarray(labels, dtype=np.int64)
    keep = np.asarray(keep, dtype=bool)
    out = np.full(labels.shape, -1, dtype=np.int64)
    has = (labels >= 0) & (labels < len(keep))
    if not has.any():
        return out
    new_id = np.cumsum(keep) - 1
    obj = labels[has]
    out[has] = np.where(keep[obj], new_id[obj], -1)
    return out


def score_by_evidence(labels: np.ndarray, obj_pos: np.ndarray, det_score_mean: np.ndarray,
                      n_views: np.ndarray, det_image: np.ndarray, det_cam: np.ndarray,
                      det_bearing_deg: np.ndarray, cam_pos: np.ndarray,
                      cam_heading_deg: np.ndarray, cam_hfov_deg: np.ndarray,
                      config: EvidenceConfig | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(score, expected_views, residual_m), (K,) each, for K objects.

    labels (N,) object per detection; obj_pos (K, 2) metres; det_cam (N, 2) camera
    positions; cam_* the mapped cameras (C,) that could have seen the objects.
    """
    config = config or EvidenceConfig()
    max_range = config.max_range_m or visible_range_m(labels, det_image, det_cam, obj_pos,
                                                      config.range_quantile)
    expected = np.maximum(expected_views(obj_pos, cam_pos, cam_heading_deg, cam_hfov_deg,
                                         max_range, config.edge_margin_deg), n_views)
    residual = ray_residuals_m(labels, det_cam, det_bearing_deg, obj_pos)
    score = evidence_score(det_score_mean, n_views, expected, residual,
                           config.position_sigma_m)
    return score, expected, residual
