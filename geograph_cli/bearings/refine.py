"""Camera refinement after bearing triangulation (``geograph triangulate --refine``).

The triangulation (bearings.triangulate) groups rays into objects with the cameras where
the CSV puts them. Cameras that see the same objects fix where they stood relative to
each other, so cameras and objects are then adjusted jointly
(``geograph_cli.geometry.adjustment.refine_cameras``): per camera an (east, north) offset
from its CSV position (prior sigma ``gps_sigma_m`` per axis) and a bearing offset (prior
sigma ``heading_sigma_deg``: the error of the heading the bearings were computed with,
common to all of one camera's bearings); per object its position. Each used observation
contributes its bearing (sigma: the triangulation's bearing sigma) and, where it has a
depth, a weak range prior (sigma ``range_sigma_frac`` of the range). Observations that
end beyond the outlier gate leave their object; an object left with fewer cameras than
the triangulation asked for is dropped. Objects get the refined uncertainty (1-sigma
radial, metres) and are re-scored as the triangulation scores them.

Cameras are the CSV's camera column, or one per distinct position without one; a camera
with one observation, or whose objects no other camera sees, stays where it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geograph_cli.bearings.triangulate import (
    NO_OBJECT,
    BearingMap,
    BearingParams,
    Observations,
)
from geograph_cli.geometry.adjustment import Refinement, RefineSettings, refine_cameras


@dataclass(frozen=True)
class BearingRefineParams:
    """gps_sigma_m: prior sigma of each camera offset component (m); heading_sigma_deg:
    prior sigma of a camera's bearing offset (deg); range_sigma_frac: depth prior sigma as
    a fraction of the depth; loss: 'huber', 'cauchy' or 'linear'; outlier_gate: sigmas."""

    gps_sigma_m: float = 2.0
    heading_sigma_deg: float = 2.0
    range_sigma_frac: float = 0.3
    loss: str = "huber"
    outlier_gate: float = 3.0

    def settings(self) -> RefineSettings:
        return RefineSettings(sigma_gps_m=self.gps_sigma_m,
                              sigma_heading_deg=self.heading_sigma_deg,
                              range_sigma_frac=self.range_sigma_frac, loss=self.loss,
                              outlier_gate=self.outlier_gate)


@dataclass
class RefinedBearings:
    """A refined bearing map and where each observation's camera ended up.

    result: the objects after refinement (positions, uncertainty_m, n_views, score,
    assignment with outliers set to NO_OBJECT); east, north (N,): each observation's
    refined camera position (m, local frame); shift_m (N,): how far its camera moved;
    heading_shift_deg (N,): its camera's bearing offset; residual_sigma (N,): the bearing
    residual in sigmas (NaN for observations not in the refinement); outlier (N,): left
    its object; n_dropped: objects dropped for too few cameras; refinement: the solver's
    per-camera output (cameras indexed by the observations' camera codes).
    """

    result: BearingMap
    east: np.ndarray
    north: np.ndarray
    shift_m: np.ndarray
    heading_shift_deg: np.ndarray
    residual_sigma: np.ndarray
    outlier: np.ndarray
    n_dropped: int
    refinement: Refinement

    def summary(self) -> dict:
        """Counts and camera moves for the log and the JSON report."""
        ref = self.refinement
        moved = np.hypot(ref.camera_shift_m[:, 0], ref.camera_shift_m[:, 1])
        c = ref.camera_constrained
        return {"n_cameras": len(moved), "n_cameras_refined": int(c.sum()),
                "mean_shift_m": float(moved[c].mean()) if c.any() else 0.0,
                "max_shift_m": float(moved.max()) if len(moved) else 0.0,
                "mean_abs_heading_shift_deg": (float(np.abs(ref.heading_shift_deg[c]).mean())
                                               if c.any() else 0.0),
                "n_moved_beyond_4sigma": ref.n_moved_beyond_4sigma,
                "n_outlier_observations": int(self.outlier.sum()),
                "n_objects_dropped": self.n_dropped}


def refine_bearing_map(obs: Observations, result: BearingMap, params: BearingParams,
                       refine: BearingRefineParams | None = None) -> RefinedBearings:
    """Refine cameras and objects of a triangulated bearing map (module notes)."""
    refine = refine or BearingRefineParams()
    n = len(obs)
    _, cam_code = np.unique(obs.camera, return_inverse=True)
    cam_code = cam_code.reshape(-1)
    n_cam = int(cam_code.max()) + 1 if n else 0
    counts = np.maximum(np.bincount(cam_code, minlength=n_cam), 1)
    gps = np.column_stack([np.bincount(cam_code, obs.east, n_cam),
                           np.bincount(cam_code, obs.north, n_cam)]) / counts[:, None]
    used = np.flatnonzero(result.assignment != NO_OBJECT)
    ranges = obs.depth[used] * params.depth_scale
    ref = refine_cameras(gps, cam_code[used], result.assignment[used], obs.bearing_deg[used],
                         np.full(len(used), params.bearing_sigma_deg),
                         np.column_stack([result.east, result.north]), ranges,
                         refine.settings())

    outlier = np.zeros(n, dtype=bool)
    outlier[used[ref.outlier]] = True
    residual = np.full(n, np.nan)
    residual[used] = ref.residual_sigma
    assignment = result.assignment.copy()
    assignment[outlier] = NO_OBJECT
    result_new, n_dropped = _rebuild(result, ref, assignment, cam_code, params)
    cam_pos = gps + ref.camera_shift_m
    shift = np.hypot(ref.camera_shift_m[:, 0], ref.camera_shift_m[:, 1])
    return RefinedBearings(result_new, cam_pos[cam_code, 0], cam_pos[cam_code, 1],
                           shift[cam_code], ref.heading_shift_deg[cam_code], residual, outlier,
                           n_dropped, ref)


def _rebuild(result: BearingMap, ref: Refinement, assignment: np.ndarray,
             cam_code: np.ndarray, params: BearingParams) -> tuple[BearingMap, int]:
    """Objects at their refined positions, without outliers; too-thin objects dropped."""
    n_obj = len(result.east)
    has = assignment != NO_OBJECT
    pairs = np.unique(np.column_stack([assignment[has], cam_code[has]]), axis=0)
    n_views = np.bincount(pairs[:, 0], minlength=n_obj) if len(pairs) else np.zeros(n_obj, int)
    keep = (n_views >= np.minimum(result.n_views, params.min_views)) & (n_views > 0)
    new_id = np.full(n_obj, NO_OBJECT, dtype=int)
    new_id[keep] = np.arange(int(keep.sum()))
    assignment = np.where(has, new_id[np.where(has, assignment, 0)], NO_OBJECT)
    pos = ref.object_positions[keep]
    unc = ref.uncertainty_m[keep]
    unc = np.where(np.isfinite(unc), unc, np.nan)
    score = n_views[keep] + 1.0 / (1.0 + np.where(np.isfinite(unc), unc, np.inf))
    # RMS distance of each object to its (refined) rays, in metres.
    used = np.flatnonzero(result.assignment != NO_OBJECT)
    rms = _ray_rms(ref, assignment, cam_code, keep, used, params.bearing_sigma_deg)
    return BearingMap(pos[:, 0], pos[:, 1], unc, rms, n_views[keep], score,
                      assignment), int(n_obj - keep.sum())


def _ray_rms(ref: Refinement, assignment: np.ndarray, cam_code: np.ndarray,
             keep: np.ndarray, used: np.ndarray, sigma_deg: float) -> np.ndarray:
    """Per kept object, the RMS perpendicular miss of its rays after refinement (m).

    used (M,): the observations given to the refinement, in its order.
    """
    n_keep = int(keep.sum())
    has = np.flatnonzero(assignment != NO_OBJECT)
    if not len(has):
        return np.zeros(n_keep)
    d = ref.object_positions[keep][assignment[has]] - ref.camera_positions[cam_code[has]]
    angle = np.radians(ref.residual_sigma[np.searchsorted(used, has)] * sigma_deg)
    miss = np.abs(np.sin(angle)) * np.hypot(d[:, 0], d[:, 1])
    sq = np.bincount(assignment[has], miss**2, minlength=n_keep)
    cnt = np.maximum(np.bincount(assignment[has], minlength=n_keep), 1)
    return np.sqrt(sq / cnt)
