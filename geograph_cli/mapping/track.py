"""Before association: the GPS of cameras taken along a drive, smoothed along the track.

Street-level images come in drives: one camera every few metres along a street, named in
the order they were taken. A GPS fix errs by metres, independently enough from one
camera to the next that a straight line through a few consecutive fixes lies closer to
the true path than each fix. Association needs above all the cameras' positions relative
to their neighbours, and those improve most (neighbours share their fit).

The drive order is the natural order of the image names when they are one (most steps
between consecutive names under max_step_m), else it is rebuilt from the GPS alone:
each camera is linked to its nearest camera and to the nearest one on its other side
(more than 120 degrees away), links both cameras make are kept, and the resulting paths,
joined end to end where their ends are near (a corner breaks a path), are the drives
(gps_drives). Each camera, in drive order, gets the least-squares line
through a window of 2 * half_window + 1 consecutive cameras (centred on it, or ending or
starting at it: the one whose squared miss times the fit's noise at the camera is least,
so a straight street takes the centred window and a corner a one-sided one and keeps its
shape), and its position on that line replaces its GPS fix. A window is only used where
it looks like a piece of track: no GPS step in it longer than max_step_m (a gap, another
drive), and the line missing its cameras by at most max_residual_sigmas GPS sigmas RMS
per axis (fixes that are not a drive miss by far more); and no camera moves more
than max_shift_sigmas GPS sigmas. Cameras without such a window keep their fix; cameras
that share one fix (a rig on one GPS) are smoothed as one.

The GPS sigma itself can be read from the drives (estimate_gps_sigma): how far the fixes
miss straight lines through 5 consecutive cameras, which is what `geograph map
--gps-sigma auto` gives every step that needs it.

Positions are (east, north) metres in the map frame.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import MapImages


@dataclass(frozen=True)
class TrackOptions:
    """half_window: cameras on each side of a centred window (every window holds
    2 * half_window + 1, fewer at a track's ends; None: half_window_for the GPS sigma);
    min_points: the fewest cameras a line
    is fitted to; max_step_m: a longer GPS step between consecutive cameras ends a track
    (or step_spacings times the cameras' median spacing, where that is longer: drives
    photographed every 20-30 m);
    max_residual_sigmas: the largest RMS miss per axis of a window's line, in GPS sigmas;
    max_shift_sigmas: the longest move of a camera, in GPS sigmas."""

    half_window: int | None = None
    min_points: int = 4
    max_step_m: float = 25.0
    step_spacings: float = 2.5
    max_residual_sigmas: float = 3.0
    max_shift_sigmas: float = 4.0


# The window of 5 cameras was chosen at GPS sigma 2 m (docs/results-synthetic.md).
REFERENCE_SIGMA_M = 2.0
REFERENCE_WINDOW = 5


def half_window_for(sigma_gps_m: float) -> int:
    """Cameras on each side of the centred window at a GPS sigma (m per axis).

    A line through n fixes errs by sigma^2 / n (noise) plus a bias that grows as n^4 where
    the drive bends or its speed changes; their sum is least at n proportional to
    sigma^(2/5). Scaled from 5 cameras at 2 m: 5 up to 3.1 m, 7 up to 6.5 m, then 9.
    """
    n = REFERENCE_WINDOW * (max(sigma_gps_m, 1e-3) / REFERENCE_SIGMA_M) ** 0.4
    return max(1, int(round((n - 1.0) / 2.0)))


@dataclass
class TrackSmoothing:
    """shift_m (M, 2): smoothed minus GPS position per camera, metres (0 where kept);
    smoothed (M,) bool: the camera moved onto a track line; by_names: the drive order
    came from the image names (else from the GPS, gps_drives)."""

    shift_m: np.ndarray
    smoothed: np.ndarray
    by_names: bool = True


def natural_order(names: Sequence[str]) -> np.ndarray:
    """(M,) indices that sort names as people number files: img2 before img10."""
    def key(name: str) -> list[tuple[int, int | str]]:
        return [(0, int(part)) if part.isdigit() else (1, part)
                for part in re.split(r"(\d+)", name) if part]
    return np.array(sorted(range(len(names)), key=lambda i: key(names[i])), dtype=np.int64)


def gps_drives(pos_m: np.ndarray, max_step_m: float, neighbours: int = 8
               ) -> list[np.ndarray]:
    """Drives rebuilt from camera positions (M, 2) metres alone: each camera linked to its
    nearest camera within max_step_m and to the nearest one on its other side (more than
    120 degrees from the first), only links both ends make kept; the paths of that graph
    (every camera has at most two links), each an index array in drive order. A closed
    loop is cut where its walk started; a camera with no link is a path of one."""
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    m = len(pos)
    if m == 0:
        return []
    dist, idx = cKDTree(pos).query(pos, k=min(neighbours + 1, m),
                                   distance_upper_bound=max_step_m)
    dist, idx = np.atleast_2d(dist)[:, 1:], np.atleast_2d(idx)[:, 1:]
    found = np.isfinite(dist) & (idx < m)
    first = np.where(found[:, 0], idx[:, 0], -1)
    second = np.full(m, -1)
    for i in np.flatnonzero(first >= 0):
        toward = pos[first[i]] - pos[i]
        for d, j in zip(dist[i, 1:], idx[i, 1:], strict=True):
            if not np.isfinite(d) or j >= m:
                break
            if (pos[j] - pos[i]) @ toward <= -0.5 * d * np.linalg.norm(toward):
                second[i] = j
                break
    links = [{int(j) for j in (first[i], second[i]) if j >= 0} for i in range(m)]
    adjacent = [[j for j in links[i] if i in links[j]] for i in range(m)]
    seen = np.zeros(m, dtype=bool)
    drives = []
    ends = [i for i in range(m) if len(adjacent[i]) <= 1]
    for start in ends + list(range(m)):  # paths from their ends, then what is left: loops
        if seen[start]:
            continue
        path, prev, cur = [start], -1, start
        seen[start] = True
        while True:
            nxt = [j for j in adjacent[cur] if j != prev and not seen[j]]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            seen[cur] = True
            path.append(cur)
        drives.append(np.array(path, dtype=np.int64))
    return _joined_at_ends(drives, pos, max_step_m)


def _joined_at_ends(drives: list[np.ndarray], pos: np.ndarray, max_step_m: float
                    ) -> list[np.ndarray]:
    """Drives whose ends lie within max_step_m joined end to end, nearest pairs first
    (a corner, where a camera's two neighbours are not on opposite sides, ends a path:
    this puts the two legs back together); no drive is joined into a loop."""
    if len(drives) < 2:
        return drives
    ends = np.array([[k, side] for k in range(len(drives)) for side in (0, 1)])
    end_pos = np.array([pos[drives[k][0 if side == 0 else -1]] for k, side in ends])
    pairs = cKDTree(end_pos).query_pairs(max_step_m, output_type="ndarray")
    pairs = pairs[ends[pairs[:, 0], 0] != ends[pairs[:, 1], 0]]
    gap = np.linalg.norm(end_pos[pairs[:, 0]] - end_pos[pairs[:, 1]], axis=1)
    root = np.arange(len(drives))

    def find(k: int) -> int:
        while root[k] != k:
            root[k] = root[root[k]]
            k = root[k]
        return int(k)

    partner = np.full(len(ends), -1)
    for a, b in pairs[np.argsort(gap, kind="stable")]:
        ka, kb = ends[a, 0], ends[b, 0]
        if partner[a] >= 0 or partner[b] >= 0 or find(ka) == find(kb):
            continue
        partner[a], partner[b] = b, a
        root[find(ka)] = find(kb)
    joined, used = [], np.zeros(len(drives), dtype=bool)
    for k in range(len(drives)):
        if used[k] or (partner[2 * k] >= 0 and partner[2 * k + 1] >= 0):
            continue  # start every chain of drives at a drive with a free end
        start_side = 0 if partner[2 * k] < 0 else 1
        parts, cur, entry = [], k, start_side
        while True:
            used[cur] = True
            parts.append(drives[cur] if entry == 0 else drives[cur][::-1])
            out_end = 2 * cur + (1 - entry)
            nxt = partner[out_end]
            if nxt < 0:
                break
            cur, entry = int(ends[nxt, 0]), int(ends[nxt, 1])
        joined.append(np.concatenate(parts))
    return joined


def longest_step_m(pos_m: np.ndarray, options: TrackOptions) -> float:
    """The longest step between consecutive cameras of one drive, metres: max_step_m, or
    step_spacings times the median distance from a camera to its nearest one if longer."""
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    if len(pos) < 2:
        return options.max_step_m
    nearest = cKDTree(pos).query(pos, k=2)[0][:, 1]
    return max(options.max_step_m, options.step_spacings * float(np.median(nearest)))


def drive_order(pos_m: np.ndarray, name_order: np.ndarray, max_step_m: float
                ) -> tuple[np.ndarray, np.ndarray, bool]:
    """The cameras (M, 2) metres in drive order: indices (M,), a drive number per place
    in that order (M,), and whether the image names gave it; name_order (M,) the cameras
    in the natural order of their names (module notes)."""
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    order = np.asarray(name_order, dtype=np.int64)
    steps = np.linalg.norm(np.diff(pos[order], axis=0), axis=1)
    if len(steps) and np.mean(steps <= max_step_m) >= 0.5:
        return order, np.concatenate([[0], np.cumsum(steps > max_step_m)]), True
    drives = gps_drives(pos, max_step_m)
    order = np.concatenate(drives) if drives else np.zeros(0, dtype=np.int64)
    segment = np.concatenate([np.full(len(d), k) for k, d in enumerate(drives)]) \
        if drives else np.zeros(0, dtype=np.int64)
    return order, segment, False


def _window_fits(values: np.ndarray, segment: np.ndarray, offsets: np.ndarray,
                 min_points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For every camera k of a track's positions (M, d) metres: the position at k of the
    least-squares line (in the camera index) through the cameras k + offsets that lie in
    k's segment (M, d), its RMS miss per axis (M,) metres, the variance of that position
    per unit variance of one fix (M,; 1/n at the middle of a window, more towards its
    ends) and whether at least min_points (>= 3) cameras made it (M,)."""
    m, d = values.shape
    idx = np.arange(m)[:, None] + offsets[None, :]
    inside = (idx >= 0) & (idx < m)
    idx = np.clip(idx, 0, m - 1)
    w = (inside & (segment[idx] == segment[:, None])).astype(float)  # (M, n)
    count = w.sum(axis=1)
    enough = count >= max(min_points, 3)
    pts = values[idx]  # (M, n, d)
    design = np.stack([np.ones(len(offsets)), offsets.astype(float)], axis=1)  # (n, 2)
    normal = np.einsum("mn,ni,nj->mij", w, design, design)
    normal[~enough] = np.eye(2)  # never used; keeps the inverse regular
    inverse = np.linalg.inv(normal)
    moments = np.einsum("mn,nj,mnd->mjd", w, design, pts)  # design' W values, (M, 2, d)
    coef = inverse @ moments  # (M, 2, d)
    at_k = coef[:, 0, :]  # the line at offset 0, the camera itself
    miss = (pts - np.einsum("nj,mjd->mnd", design, coef)) * w[:, :, None]
    dof = np.maximum(d * (count - 2.0), 1.0)
    rms = np.sqrt(np.sum(miss ** 2, axis=(1, 2)) / dof)
    return at_k, rms, inverse[:, 0, 0], enough


def _smooth_series(values: np.ndarray, segment: np.ndarray, sigma: float,
                   options: TrackOptions) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M, d) metres of a track in drive order, smoothed (module notes) within
    segments: the smoothed positions (M, d) and which cameras got them (M,)."""
    h = options.half_window
    best = np.full(len(values), np.inf)
    fit = values.copy()
    for offsets in (np.arange(-h, h + 1), np.arange(-2 * h, 1), np.arange(0, 2 * h + 1)):
        at_k, rms, leverage, usable = _window_fits(values, segment, offsets,
                                                   options.min_points)
        moved = np.linalg.norm(at_k - values, axis=1)
        # The window whose estimate errs least: its misses (a corner inflates them) times
        # how much the fit's noise reaches the camera (least at the window's middle).
        score = rms ** 2 * leverage
        good = (usable & (rms <= options.max_residual_sigmas * sigma)
                & (moved <= options.max_shift_sigmas * sigma) & (score < best))
        best[good] = score[good]
        fit[good] = at_k[good]
    return fit, np.isfinite(best)


def _stations(pos: np.ndarray, names: Sequence[str]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras that share one fix (a rig's cameras, one GPS) are one place on the drive, a
    station named by the first of its images: for positions (M, 2) metres and names (M,),
    each station's first camera (S,), each camera's station (M,) and the stations in the
    natural order of their names (S,)."""
    m = len(pos)
    _, first, station = np.unique(np.round(pos / 0.01), axis=0, return_index=True,
                                  return_inverse=True)
    station = station.reshape(-1)
    rank = np.empty(m, dtype=np.int64)
    rank[natural_order(list(names))] = np.arange(m)
    lead = np.full(len(first), m)
    np.minimum.at(lead, station, rank)  # each station's first image in name order
    return first, station, np.argsort(lead)


def smooth_tracks(pos_m: np.ndarray, names: Sequence[str], sigma_gps_m: float,
                  options: TrackOptions | None = None) -> TrackSmoothing:
    """Cameras' GPS positions (M, 2) metres, image names (M,) (their order, if it is a
    drive's), and the GPS sigma per axis -> the shift of each camera onto its track
    (module notes)."""
    options = options or TrackOptions()
    if options.half_window is None:
        options = replace(options, half_window=half_window_for(sigma_gps_m))
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    if len(pos) == 0:
        return TrackSmoothing(np.zeros((0, 2)), np.zeros(0, dtype=bool))
    first, station, name_order = _stations(pos, names)
    st_pos = pos[first]
    n = len(st_pos)
    shift = np.zeros((n, 2))
    smoothed = np.zeros(n, dtype=bool)
    by_names = True
    if n >= max(options.min_points, 3) and options.half_window >= 1:
        order, segment, by_names = drive_order(st_pos, name_order,
                                               longest_step_m(st_pos, options))
        track = st_pos[order]
        fit, done = _smooth_series(track, segment, sigma_gps_m, options)
        shift[order] = fit - track
        smoothed[order] = done
    return TrackSmoothing(shift[station], smoothed[station], by_names)


@dataclass(frozen=True)
class GpsSigmaEstimate:
    """sigma_m: the GPS error per axis (m) the drives show; windows: how many lines of
    ESTIMATE_CAMERAS cameras it was read from."""

    sigma_m: float
    windows: int


# Lines through 5 consecutive cameras: short enough that a street is straight along them,
# long enough that each miss has 6 degrees of freedom.
ESTIMATE_CAMERAS = 5
MIN_ESTIMATE_WINDOWS = 8
# A step longer than this between consecutive cameras is not a drive to read the GPS from
# (drives are photographed every 2-30 m; photos hundreds of metres apart fit any line).
ESTIMATE_MAX_STEP_M = 40.0
# Fixes surveyed to centimetres read as a sigma of almost 0, which no prior can use.
MIN_ESTIMATE_SIGMA_M = 0.1


def estimate_gps_sigma(pos_m: np.ndarray, names: Sequence[str]) -> GpsSigmaEstimate | None:
    """The GPS error per axis of cameras (M, 2) metres along drives (names (M,) as in
    smooth_tracks), from how far their fixes miss straight lines through ESTIMATE_CAMERAS
    consecutive cameras no more than ESTIMATE_MAX_STEP_M apart; None where fewer than
    MIN_ESTIMATE_WINDOWS such lines fit (no drives: scattered photos).

    With independent fixes of sigma per axis, a line's RMS miss squared is
    sigma^2 chi2_k / k with k = 2 (n - 2) degrees of freedom, so sigma^2 is the median of
    the squared misses over the chi2_k median / k. The median keeps corners, whose lines
    miss by far more, from counting. An error shared by consecutive fixes (a slow drift)
    does not show: this is the error of a camera relative to its neighbours, which is
    what smoothing and refinement can correct.
    """
    from scipy.stats import chi2

    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    if len(pos) < ESTIMATE_CAMERAS:
        return None
    first, _, name_order = _stations(pos, names)
    st_pos = pos[first]
    if len(st_pos) < ESTIMATE_CAMERAS:
        return None
    order, segment, _ = drive_order(st_pos, name_order, ESTIMATE_MAX_STEP_M)
    h = ESTIMATE_CAMERAS // 2
    _, rms, _, full = _window_fits(st_pos[order], segment, np.arange(-h, h + 1),
                                   ESTIMATE_CAMERAS)
    if int(full.sum()) < MIN_ESTIMATE_WINDOWS:
        return None
    dof = 2 * (ESTIMATE_CAMERAS - 2)
    sigma = float(np.sqrt(np.median(rms[full] ** 2) / (chi2.median(dof) / dof)))
    return GpsSigmaEstimate(max(sigma, MIN_ESTIMATE_SIGMA_M), int(full.sum()))


def _local_positions(images: MapImages) -> tuple[LocalFrame, np.ndarray]:
    """A local frame around the images and their positions in it, (M, 2) metres."""
    frame = LocalFrame.around(images.lat, images.lon)
    east, north = frame.to_local(images.lat, images.lon)
    return frame, np.stack([np.atleast_1d(east), np.atleast_1d(north)], axis=1).reshape(-1, 2)


def images_gps_sigma(images: MapImages) -> GpsSigmaEstimate | None:
    """estimate_gps_sigma of the images' positions as they are (read before smoothing)."""
    return estimate_gps_sigma(_local_positions(images)[1], images.ids)


def smoothed_images(images: MapImages, sigma_gps_m: float,
                    options: TrackOptions | None = None) -> tuple[MapImages, TrackSmoothing]:
    """The images with their positions smoothed along their tracks (smooth_tracks in a
    local frame around them), the fixes as read kept in gps_lat / gps_lon; and the
    smoothing (shifts in metres)."""
    frame, pos = _local_positions(images)
    track = smooth_tracks(pos, images.ids, sigma_gps_m, options)
    if not track.smoothed.any():
        return images, track
    lat, lon = frame.to_geo(pos[:, 0] + track.shift_m[:, 0], pos[:, 1] + track.shift_m[:, 1])
    gps_lat, gps_lon = images.fixes()
    return replace(images, lat=np.atleast_1d(np.asarray(lat, dtype=float)),
                   lon=np.atleast_1d(np.asarray(lon, dtype=float)),
                   gps_lat=gps_lat, gps_lon=gps_lon), track
