"""Geometry-only mapping: line-of-bearing observations -> objects, with no appearance.

Each observation is a ray from a camera position (east, north metres in a local frame)
along a bearing (degrees clockwise from north), optionally with a depth estimate (metres
along the ray). The method:

1. candidates: every pair of observations from *different* cameras whose rays cross in
   front of both cameras, within the maximum range, at an angle of at least
   ``min_angle_deg``, and (where depths are given) near both depths;
2. support: for each candidate point, the rays that pass within a gate of it (the larger
   of ``min_gate_m`` and ``gate_sigmas`` bearing sigmas at that range), in front of their
   camera, within range and consistent with their depth; at most one ray per camera
   counts (cannot-link: two observations from one camera are never one object);
3. greedy selection: the candidate supported by the most cameras (ties: the smallest
   summed normalised residual, then the lowest index) becomes an object, its rays are
   consumed, and the supports of the remaining candidates are updated lazily (they can
   only fall);
4. refinement: each object's rays are intersected by least squares
   (``geograph_cli.geometry.triangulate_rays``), rays that miss the refined point by more
   than the gate are dropped (the candidate is given up if fewer than ``min_views`` stay),
   and the uncertainty (metres) combines the bearing fit with the camera GPS error;
5. optionally, each ray left over that carries a depth becomes a single-view object at that
   depth (``n_views = 1``).

The same function maps detections (one observation per detection, camera = image,
bearing = the box's azimuth, depth = the flat-ground range) for the geometry-only
baseline of ``geograph eval``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.geometry import LocalFrame, triangulate_rays

NO_OBJECT = -1


@dataclass(frozen=True)
class BearingParams:
    """Tuning of the geometry-only mapper; distances in metres, angles in degrees.

    depth_scale converts the observations' depth values to metres; depth consistency
    allows |range - depth| <= depth_abs_tol_m + depth_rel_tol * depth. camera_sigma_m is the
    per-axis error of the camera positions (GPS), added to each object's uncertainty.
    """

    max_range_m: float = 50.0
    min_range_m: float = 1.0
    bearing_sigma_deg: float = 1.5
    gate_sigmas: float = 3.0
    min_gate_m: float = 1.0
    min_angle_deg: float = 5.0
    depth_scale: float = 1.0
    depth_rel_tol: float = 0.5
    depth_abs_tol_m: float = 2.0
    min_views: int = 2
    single_view: bool = False
    camera_sigma_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_range_m", "bearing_sigma_deg", "gate_sigmas", "depth_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive (got {getattr(self, name)})")
        for name in ("min_range_m", "min_gate_m", "min_angle_deg", "depth_rel_tol",
                     "depth_abs_tol_m", "camera_sigma_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must not be negative (got {getattr(self, name)})")
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        if self.min_views < 2:
            raise ValueError(f"min_views must be at least 2 (got {self.min_views})")


@dataclass(frozen=True)
class Observations:
    """N line-of-bearing observations in a local metric frame.

    east, north (N,): camera position in metres; bearing_deg (N,): clockwise from north;
    depth (N,): range estimate in the caller's depth units (NaN or <= 0 = none);
    camera (N,) int: observations sharing a camera id are never the same object.
    """

    east: np.ndarray
    north: np.ndarray
    bearing_deg: np.ndarray
    depth: np.ndarray
    camera: np.ndarray

    @classmethod
    def from_arrays(cls, east: np.ndarray, north: np.ndarray, bearing_deg: np.ndarray,
                    depth: np.ndarray | None = None, camera: np.ndarray | None = None
                    ) -> Observations:
        """Validated observations; camera ids default to one per distinct position."""
        east = np.asarray(east, dtype=float).reshape(-1)
        north = np.asarray(north, dtype=float).reshape(-1)
        bearing = np.asarray(bearing_deg, dtype=float).reshape(-1)
        n = len(east)
        depth_arr = (np.full(n, np.nan) if depth is None
                     else np.asarray(depth, dtype=float).reshape(-1).copy())
        camera_arr = None if camera is None else np.asarray(camera).reshape(-1)
        lengths = {len(a) for a in (east, north, bearing, depth_arr)}
        if len(lengths) != 1 or (camera_arr is not None and len(camera_arr) != n):
            raise ValueError("observation arrays differ in length")
        if not (np.all(np.isfinite(east)) and np.all(np.isfinite(north))
                and np.all(np.isfinite(bearing))):
            raise ValueError("camera positions and bearings must be finite")
        depth_arr[~(depth_arr > 0)] = np.nan  # zero / negative / NaN: no depth
        if camera_arr is None:
            _, camera_arr = np.unique(np.column_stack([east, north]), axis=0,
                                      return_inverse=True)
            camera_arr = camera_arr.reshape(-1)
        return cls(east, north, np.mod(bearing, 360.0), depth_arr, camera_arr)

    def __len__(self) -> int:
        return len(self.east)

    @property
    def origins(self) -> np.ndarray:
        """(N, 2) camera positions, metres."""
        return np.column_stack([self.east, self.north])

    @property
    def directions(self) -> np.ndarray:
        """(N, 2) unit ray directions (east, north)."""
        b = np.radians(self.bearing_deg)
        return np.column_stack([np.sin(b), np.cos(b)])


@dataclass(frozen=True)
class BearingMap:
    """K mapped objects and the assignment of the N observations to them.

    east, north, uncertainty_m, rms_residual_m (K,): metres; n_views (K,); score (K,) =
    n_views + 1 / (1 + uncertainty_m), so more views always rank first and a tighter fit
    breaks ties; assignment (N,): object index per observation, NO_OBJECT if unused.
    """

    east: np.ndarray
    north: np.ndarray
    uncertainty_m: np.ndarray
    rms_residual_m: np.ndarray
    n_views: np.ndarray
    score: np.ndarray
    assignment: np.ndarray

    def __len__(self) -> int:
        return len(self.east)


@dataclass(frozen=True)
class _Candidates:
    """Candidate points (K, 2) from ray pairs (K, 2) and their supporting rays.

    support_* are flat arrays sorted by (candidate, residual): the candidate, the
    observation and its normalised residual (perpendicular distance / gate).
    """

    points: np.ndarray
    pairs: np.ndarray
    support_start: np.ndarray
    support_obs: np.ndarray
    support_resid: np.ndarray


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _depth_ok(ranges: np.ndarray, depth: np.ndarray, params: BearingParams) -> np.ndarray:
    """True where a range (metres) agrees with a depth (caller units), or no depth is known."""
    d = depth * params.depth_scale
    ok = np.abs(ranges - d) <= params.depth_abs_tol_m + params.depth_rel_tol * d
    return ok | np.isnan(depth)


def _gate_m(ranges: np.ndarray, params: BearingParams) -> np.ndarray:
    """Largest perpendicular miss (metres) of a ray at a range still consistent with it."""
    angle = np.radians(params.gate_sigmas * params.bearing_sigma_deg)
    return np.maximum(params.min_gate_m, ranges * np.tan(angle))


def pair_intersections(obs: Observations, params: BearingParams
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate points (K, 2) metres and their observation pairs (K, 2) (step 1)."""
    origins, u = obs.origins, obs.directions
    if len(obs) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2), dtype=int)
    pairs = cKDTree(origins).query_pairs(2.0 * params.max_range_m, output_type="ndarray")
    pairs = pairs[obs.camera[pairs[:, 0]] != obs.camera[pairs[:, 1]]]
    i, j = pairs[:, 0], pairs[:, 1]
    denom = _cross(u[i], u[j])
    wide = np.abs(denom) >= np.sin(np.radians(max(params.min_angle_deg, 1e-6)))
    i, j, denom = i[wide], j[wide], denom[wide]
    offset = origins[j] - origins[i]
    t_i = _cross(offset, u[j]) / denom
    t_j = _cross(offset, u[i]) / denom
    lo, hi = params.min_range_m, params.max_range_m
    keep = ((t_i >= lo) & (t_i <= hi) & (t_j >= lo) & (t_j <= hi)
            & _depth_ok(t_i, obs.depth[i], params) & _depth_ok(t_j, obs.depth[j], params))
    i, j, t_i = i[keep], j[keep], t_i[keep]
    points = origins[i] + t_i[:, None] * u[i]
    return points, np.column_stack([i, j])


def _supporting_rays(points: np.ndarray, obs: Observations, params: BearingParams
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(candidate, observation, normalised residual) triples of consistent rays (step 2)."""
    origins, u = obs.origins, obs.directions
    near = cKDTree(points).sparse_distance_matrix(cKDTree(origins), params.max_range_m,
                                                  output_type="ndarray")
    k, o = near["i"].astype(int), near["j"].astype(int)
    offset = points[k] - origins[o]
    along = np.einsum("ni,ni->n", offset, u[o])
    perp = np.abs(_cross(u[o], offset))
    gate = _gate_m(along, params)
    keep = ((along >= params.min_range_m) & (along <= params.max_range_m) & (perp <= gate)
            & _depth_ok(along, obs.depth[o], params))
    return k[keep], o[keep], perp[keep] / gate[keep]


def find_candidates(obs: Observations, params: BearingParams) -> _Candidates:
    """Candidate points with their supporting rays, sorted for the greedy step."""
    points, pairs = pair_intersections(obs, params)
    if len(points) == 0:
        empty = np.zeros(0, dtype=int)
        return _Candidates(points, pairs, np.zeros(1, dtype=int), empty, np.zeros(0))
    k, o, resid = _supporting_rays(points, obs, params)
    order = np.lexsort((o, resid, k))
    k, o, resid = k[order], o[order], resid[order]
    start = np.searchsorted(k, np.arange(len(points) + 1))
    return _Candidates(points, pairs, start, o, resid)


def _current_support(c: int, cand: _Candidates, obs: Observations, used: np.ndarray
                     ) -> tuple[np.ndarray, float]:
    """The free rays supporting candidate c, best one per camera, and their summed residual.

    A candidate whose own pair of rays is no longer free has no support.
    """
    if used[cand.pairs[c]].any():
        return np.zeros(0, dtype=int), 0.0
    sl = slice(cand.support_start[c], cand.support_start[c + 1])
    members, resid = cand.support_obs[sl], cand.support_resid[sl]
    free = ~used[members]
    members, resid = members[free], resid[free]
    # Rows are sorted by residual, so the first row of each camera is its best ray.
    _, first = np.unique(obs.camera[members], return_index=True)
    return members[first], float(resid[first].sum())


def _refine(members: np.ndarray, obs: Observations, params: BearingParams):
    """Least-squares position of an object's rays, dropping rays that miss it badly."""
    origins, bearings = obs.origins, obs.bearing_deg
    for _ in range(3):
        tri = triangulate_rays(origins[members], bearings[members], params.bearing_sigma_deg,
                               min_angle_deg=min(params.min_angle_deg, 2.0),
                               min_range_m=params.min_range_m)
        if not tri.ok:
            return None, members
        offset = np.array([tri.east, tri.north])[None] - origins[members]
        along = np.einsum("ni,ni->n", offset, obs.directions[members])
        perp = np.abs(_cross(obs.directions[members], offset))
        fits = (perp <= _gate_m(along, params)) & (along <= params.max_range_m)
        if fits.all():
            return tri, members
        if fits.sum() < params.min_views:
            return None, members
        members = members[fits]
    return None, members


def map_bearings(obs: Observations, params: BearingParams | None = None) -> BearingMap:
    """Map line-of-bearing observations to objects (module docstring for the method)."""
    params = params or BearingParams()
    cand = find_candidates(obs, params)
    used = np.zeros(len(obs), dtype=bool)
    assignment = np.full(len(obs), NO_OBJECT, dtype=int)
    objects: list[tuple[float, float, float, float, int]] = []

    heap: list[tuple[int, float, int]] = []
    for c in range(len(cand.points)):
        members, resid = _current_support(c, cand, obs, used)
        if len(members) >= params.min_views:
            heap.append((-len(members), resid, c))
    heapq.heapify(heap)
    while heap:
        key = heapq.heappop(heap)
        c = key[2]
        members, resid = _current_support(c, cand, obs, used)
        if len(members) < params.min_views:
            continue
        if (-len(members), resid, c) != key:
            # Keys only worsen as rays are consumed: re-queue and look at the best again.
            heapq.heappush(heap, (-len(members), resid, c))
            continue
        tri, members = _refine(members, obs, params)
        if tri is None:
            continue
        used[members] = True
        assignment[members] = len(objects)
        objects.append((tri.east, tri.north,
                        _with_camera_error(tri.uncertainty_m, len(members), params),
                        tri.rms_residual_m, len(members)))

    if params.single_view:
        objects.extend(_single_view_objects(obs, params, used, assignment, len(objects)))
    return _as_map(objects, assignment)


@dataclass(frozen=True)
class GeoBearingMap:
    """A BearingMap with object positions in degrees and the local frame it was made in."""

    result: BearingMap
    lat: np.ndarray
    lon: np.ndarray
    frame: LocalFrame


def map_bearings_geo(lat: np.ndarray, lon: np.ndarray, bearing_deg: np.ndarray,
                     depth: np.ndarray | None = None, camera: np.ndarray | None = None,
                     params: BearingParams | None = None) -> GeoBearingMap:
    """map_bearings for camera positions in degrees (N,), in a frame around the cameras.

    For the geometry-only baseline pass one row per detection: its camera's lat/lon, the
    box azimuth and flat-ground range from ``pixel_to_local`` and the image index as camera.
    """
    frame = LocalFrame.around(lat, lon) if len(np.atleast_1d(lat)) else LocalFrame(0.0, 0.0)
    east, north = frame.to_local(lat, lon)
    result = map_bearings(Observations.from_arrays(east, north, bearing_deg, depth, camera),
                          params)
    obj_lat, obj_lon = frame.to_geo(result.east, result.north)
    return GeoBearingMap(result, np.atleast_1d(obj_lat), np.atleast_1d(obj_lon), frame)


def _with_camera_error(uncertainty_m: np.ndarray | float, n_views: int,
                       params: BearingParams) -> np.ndarray | float:
    """Add the camera-position error to a bearing-only uncertainty (radial RMS, metres).

    A camera off by (dx, dy) shifts its ray as a whole; averaged over n cameras with
    independent errors of per-axis sigma s that is a radial RMS of s * sqrt(2 / n).
    """
    return np.hypot(uncertainty_m, params.camera_sigma_m * np.sqrt(2.0 / n_views))


def _single_view_objects(obs: Observations, params: BearingParams, used: np.ndarray,
                         assignment: np.ndarray, first_index: int
                         ) -> list[tuple[float, float, float, float, int]]:
    """One object per free ray with a depth in range, placed at that depth (step 5)."""
    ranges = obs.depth * params.depth_scale
    lone = np.flatnonzero(~used & (ranges >= params.min_range_m)
                          & (ranges <= params.max_range_m))
    points = obs.origins[lone] + ranges[lone, None] * obs.directions[lone]
    # Uncertainty: the depth tolerance along the ray and the bearing sigma across it.
    along_sd = params.depth_abs_tol_m + params.depth_rel_tol * ranges[lone]
    across_sd = ranges[lone] * np.radians(params.bearing_sigma_deg)
    uncertainty = _with_camera_error(np.hypot(along_sd, across_sd), 1, params)
    assignment[lone] = first_index + np.arange(len(lone))
    return [(float(p[0]), float(p[1]), float(s), 0.0, 1) for p, s in zip(points, uncertainty,
                                                                          strict=True)]


def _as_map(objects: list[tuple[float, float, float, float, int]],
            assignment: np.ndarray) -> BearingMap:
    table = np.asarray(objects, dtype=float).reshape(-1, 5)
    n_views = table[:, 4].astype(int)
    uncertainty = table[:, 2]
    score = n_views + 1.0 / (1.0 + np.where(np.isfinite(uncertainty), uncertainty, np.inf))
    return BearingMap(table[:, 0], table[:, 1], uncertainty, table[:, 3], n_views, score,
                      assignment)
