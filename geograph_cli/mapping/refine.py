"""Stage D: refine camera poses jointly with the objects they see (geometry.adjustment).

After association every object's views are known, so each detection is a bearing from
its camera to its object. A small bundle adjustment on those bearings (with the geo net's
ranges as weak priors and the GPS / compass as priors on each camera) moves the cameras
and objects to where the bearings of all cameras agree, which is how the map gets below
the GPS noise. Detections whose bearing still misses its object by more than the gate
leave the object.

Positions are (east, north) metres in the map frame; bearings and headings are degrees
clockwise from north.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geograph_cli.geometry.adjustment import Refinement, RefineSettings, refine_cameras
from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.evidence import views_per_object
from geograph_cli.mapping.localize import DetectionPlaces

# Refined cameras that moved this share of --gps-sigma (RMS per axis) or more: the GPS is
# likely worse than the prior lets them move. Measured at --gps-sigma 2 on track-smoothed
# cameras: 0.41-0.72 on sixteen cities with GPS errors of 1-2.5 m, 0.73-1.02 on ten at
# 3-6 m (docs/results-synthetic.md).
GPS_HINT_SHARE = 0.8


def gps_sigma_hint(camera_shift_m: np.ndarray, sigma_gps_m: float) -> str | None:
    """A line for the user when the refined cameras (C, 2) metres of shift moved about as
    far as the GPS prior sigma_gps_m lets them, else None. Cameras that did not move
    (nothing shared to refine on) do not count."""
    moved = camera_shift_m[np.any(camera_shift_m != 0.0, axis=1)]
    if len(moved) < 2:
        return None
    rms = float(np.sqrt(np.mean(moved ** 2)))
    if rms < GPS_HINT_SHARE * sigma_gps_m:
        return None
    return (f"refine: cameras moved {rms:.1f} m RMS per axis, as far as --gps-sigma "
            f"{sigma_gps_m:g} lets them: the GPS is likely worse than that; if so, give its "
            "error as --gps-sigma")


class RefineError(RuntimeError):
    """The adjustment could not be solved (a degenerate block); the map keeps GPS poses."""


@dataclass(frozen=True)
class RefineOptions:
    """sigma_gps_m: GPS sigma per axis (m); sigma_heading_deg: compass sigma (deg);
    bearing_floor_deg and bearing_box_frac: a detection's bearing sigma is the larger of
    the floor and this fraction of its box's angular width, times 1 + its range /
    bearing_range_m (far views count less). The detector's bearings err by about 1.7
    degrees (robust sd against the truth on the fresh cities) at every range, so the
    default is 2 degrees, no box term, and a mild rise with range (30 m); a box rule
    (0.1 of the width, floor 0.5, 15 m) gives near views 3x the sigma
    they have (docs/results-synthetic.md);
    outlier_gate in sigmas;
    range_sigma_frac: the range prior's sigma as a fraction of the range (0.3 suits the
    geo net's ranges, std about 17 % with a pull to the mean)."""

    sigma_gps_m: float = 2.0
    sigma_heading_deg: float = 2.0
    bearing_floor_deg: float = 2.0
    bearing_box_frac: float = 0.0
    bearing_range_m: float = 30.0
    outlier_gate: float = 3.0
    range_sigma_frac: float = 0.3


def box_angular_width_deg(table: DetectionTable, images: MapImages) -> np.ndarray:
    """(N,) each box's horizontal angular width, degrees (model-input pixels x the image's
    degrees per pixel: 360 / W for panoramas, hfov / W for pinholes, near the centre)."""
    per_px = np.array([(float(c["hfov_deg"]) if c.get("kind") == "pinhole" else 360.0)
                       / float(c["width"]) for c in images.cameras])
    width = table.boxes_model[:, 2] - table.boxes_model[:, 0]
    return np.abs(width) * per_px[table.image] if len(table) else np.zeros(0)


def bearing_sigmas_deg(table: DetectionTable, images: MapImages, range_m: np.ndarray,
                       options: RefineOptions) -> np.ndarray:
    """(N,) each detection's bearing sigma, degrees: the larger of the floor and
    bearing_box_frac of its box's angular width, times 1 + its range (N,) metres, NaN
    unknown) / bearing_range_m."""
    sigma = np.maximum(options.bearing_floor_deg,
                       options.bearing_box_frac * box_angular_width_deg(table, images))
    # Far views are the least sure: their boxes are small, often cut by nearer objects
    # in line with them, and the ones association gets wrong.
    return sigma * (1.0 + np.where(np.isfinite(range_m), range_m, 0.0) /
                    options.bearing_range_m)


@dataclass
class RefinedMap:
    """What refinement changes: per detection (N,) its camera's refined position (N, 2),
    its bearing with the camera's heading shift, its per-view position moved with its
    camera, and whether it left its object (outlier); per object (K,) position (K, 2) and
    uncertainty_m; per image (M,) the camera shift (M, 2) m and heading shift, degrees."""

    det_cam: np.ndarray
    det_bearing_deg: np.ndarray
    det_pos: np.ndarray
    outlier: np.ndarray
    obj_pos: np.ndarray
    uncertainty_m: np.ndarray
    camera_shift_m: np.ndarray
    heading_shift_deg: np.ndarray
    moved_beyond_4sigma: int
    solution: Refinement | None  # None: no shared object, nothing was solved


def refine_map(labels: np.ndarray, obj_pos: np.ndarray, table: DetectionTable,
               places: DetectionPlaces, images: MapImages, options: RefineOptions
               ) -> RefinedMap:
    """Refine the cameras (one per image) and objects of a map.

    labels (N,) object per detection (-1 none); obj_pos (K, 2) the fused positions, the
    starting point. Cameras are indexed by image; their GPS positions are the detections'
    camera positions (places.cam).
    """
    n_img = len(images)
    gps = np.zeros((n_img, 2))
    gps[table.image] = places.cam
    has = labels >= 0
    rows = np.flatnonzero(has)
    rng = np.linalg.norm(places.pos - places.cam, axis=1)
    sigma = bearing_sigmas_deg(table, images, rng, options)
    shared = views_per_object(labels, table.image) >= 2
    if not shared.any():  # no camera sees an object another camera sees: nothing to adjust
        zeros = np.zeros(len(labels), dtype=bool)
        return RefinedMap(places.cam.copy(), places.bearing_deg.copy(), places.pos.copy(),
                          zeros, obj_pos.copy(), np.full(len(obj_pos), np.inf),
                          np.zeros((n_img, 2)), np.zeros(n_img), 0, None)
    settings = RefineSettings(sigma_gps_m=options.sigma_gps_m,
                              sigma_heading_deg=options.sigma_heading_deg,
                              range_sigma_frac=options.range_sigma_frac,
                              outlier_gate=options.outlier_gate)
    try:
        sol = refine_cameras(gps, table.image[rows], labels[rows], places.bearing_deg[rows],
                             sigma[rows], obj_pos, rng[rows], settings)
    except (np.linalg.LinAlgError, ValueError) as exc:
        # A degenerate block (or inputs the solver refuses) must not cost the whole map.
        raise RefineError(f"the adjustment did not solve ({exc})") from None
    shift = sol.camera_shift_m
    turn = sol.heading_shift_deg
    moved = places.moved(shift[table.image], turn[table.image])
    outlier = np.zeros(len(labels), dtype=bool)
    outlier[rows] = sol.outlier
    return RefinedMap(moved.cam, moved.bearing_deg, moved.pos, outlier,
                      sol.object_positions, sol.uncertainty_m, shift, turn,
                      sol.n_moved_beyond_4sigma, sol)
