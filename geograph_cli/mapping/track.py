"""Before association: the GPS of cameras taken along a drive, smoothed along the track.

Street-level images come in drives: one camera every few metres along a street, named in
the order they were taken. A GPS fix errs by metres, independently enough from one
camera to the next that a straight line through a few consecutive fixes lies closer to
the true path than each fix. Association needs above all the cameras' positions relative
to their neighbours, and those improve most (neighbours share their fit).

Each camera, in the natural order of the image names, gets the least-squares line
through a window of 2 * half_window + 1 consecutive cameras (centred on it, or ending or
starting at it: the one whose squared miss times the fit's noise at the camera is least,
so a straight street takes the centred window and a corner a one-sided one and keeps its
shape), and its position on that line replaces its GPS fix. A window is only used where
it looks like a piece of track: no GPS step in it longer than max_step_m (a gap, another
drive), and the line missing its cameras by at most max_residual_sigmas GPS sigmas RMS
per axis (images not in drive order give far larger misses); and no camera moves more
than max_shift_sigmas GPS sigmas. Cameras without such a window keep their fix.

Positions are (east, north) metres in the map frame.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import MapImages


@dataclass(frozen=True)
class TrackOptions:
    """half_window: cameras on each side of a centred window (every window holds
    2 * half_window + 1, fewer at a track's ends); min_points: the fewest cameras a line
    is fitted to; max_step_m: a longer GPS step between consecutive cameras ends a track;
    max_residual_sigmas: the largest RMS miss per axis of a window's line, in GPS sigmas;
    max_shift_sigmas: the longest move of a camera, in GPS sigmas."""

    half_window: int = 2
    min_points: int = 4
    max_step_m: float = 25.0
    max_residual_sigmas: float = 3.0
    max_shift_sigmas: float = 4.0


@dataclass
class TrackSmoothing:
    """shift_m (M, 2): smoothed minus GPS position per camera, metres (0 where kept);
    smoothed (M,) bool: the camera moved onto a track line."""

    shift_m: np.ndarray
    smoothed: np.ndarray


def natural_order(names: Sequence[str]) -> np.ndarray:
    """(M,) indices that sort names as people number files: img2 before img10."""
    def key(name: str) -> list[tuple[int, int | str]]:
        return [(0, int(part)) if part.isdigit() else (1, part)
                for part in re.split(r"(\d+)", name) if part]
    return np.array(sorted(range(len(names)), key=lambda i: key(names[i])), dtype=np.int64)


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
    enough = count >= min_points
    count = np.maximum(count, 1.0)
    pts = values[idx]  # (M, n, d)
    t = np.broadcast_to(offsets.astype(float), w.shape)
    t_mean = (w * t).sum(axis=1) / count
    dt = (t - t_mean[:, None]) * w
    p_mean = np.einsum("mn,mnd->md", w, pts) / count[:, None]
    stt = np.maximum((dt * dt).sum(axis=1), 1e-12)
    slope = np.einsum("mn,mnd->md", dt, pts) / stt[:, None]
    at_k = p_mean - slope * t_mean[:, None]  # the line at offset 0, the camera itself
    miss = (pts - (p_mean[:, None, :] + slope[:, None, :]
                   * (t - t_mean[:, None])[:, :, None])) * w[:, :, None]
    dof = np.maximum(d * (count - 2.0), 1.0)
    rms = np.sqrt(np.sum(miss ** 2, axis=(1, 2)) / dof)
    leverage = 1.0 / count + t_mean ** 2 / stt
    return at_k, rms, leverage, enough


def _smooth_series(values: np.ndarray, segment: np.ndarray, sigma: float,
                   options: TrackOptions) -> tuple[np.ndarray, np.ndarray]:
    """Positions (M, d) metres of a track in drive order, smoothed (module notes) within
    segments: the smoothed positions (M, d) and which cameras got them (M,)."""
    h = options.half_window
    best = np.full(len(values), np.inf)
    fit = values.copy()
    for offsets in (np.arange(-h, h + 1), np.arange(-2 * h, 1), np.arange(0, 2 * h + 1)):
        at_k, rms, leverage, usable = _window_fits(values, segment, offsets,
                                                   max(options.min_points, 3))
        moved = np.linalg.norm(at_k - values, axis=1)
        # The window whose estimate errs least: its misses (a corner inflates them) times
        # how much the fit's noise reaches the camera (least at the window's middle).
        score = rms ** 2 * leverage
        good = (usable & (rms <= options.max_residual_sigmas * sigma)
                & (moved <= options.max_shift_sigmas * sigma) & (score < best))
        best[good] = score[good]
        fit[good] = at_k[good]
    return fit, np.isfinite(best)


def smooth_tracks(pos_m: np.ndarray, names: Sequence[str], sigma_gps_m: float,
                  options: TrackOptions | None = None) -> TrackSmoothing:
    """Cameras' GPS positions (M, 2) metres, image names (M,) giving the drive order, and
    the GPS sigma per axis -> the shift of each camera onto its track (module notes)."""
    options = options or TrackOptions()
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 2)
    m = len(pos)
    shift = np.zeros((m, 2))
    smoothed = np.zeros(m, dtype=bool)
    if m < max(options.min_points, 3) or options.half_window < 1:
        return TrackSmoothing(shift, smoothed)
    order = natural_order(names)
    track = pos[order]
    steps = np.linalg.norm(np.diff(track, axis=0), axis=1)
    segment = np.concatenate([[0], np.cumsum(steps > options.max_step_m)])
    fit, done = _smooth_series(track, segment, sigma_gps_m, options)
    shift[order] = fit - track
    smoothed[order] = done
    return TrackSmoothing(shift, smoothed)


def smoothed_images(images: MapImages, sigma_gps_m: float,
                    options: TrackOptions | None = None) -> tuple[MapImages, TrackSmoothing]:
    """The images with their positions smoothed along their tracks (smooth_tracks in a
    local frame around them), the fixes as read kept in gps_lat / gps_lon; and the
    smoothing (shifts in metres)."""
    frame = LocalFrame.around(images.lat, images.lon)
    east, north = frame.to_local(images.lat, images.lon)
    pos = np.stack([np.atleast_1d(east), np.atleast_1d(north)], axis=1).reshape(-1, 2)
    track = smooth_tracks(pos, images.ids, sigma_gps_m, options)
    if not track.smoothed.any():
        return images, track
    lat, lon = frame.to_geo(pos[:, 0] + track.shift_m[:, 0], pos[:, 1] + track.shift_m[:, 1])
    gps_lat = images.lat if images.gps_lat is None else images.gps_lat
    gps_lon = images.lon if images.gps_lon is None else images.gps_lon
    return replace(images, lat=np.atleast_1d(np.asarray(lat, dtype=float)),
                   lon=np.atleast_1d(np.asarray(lon, dtype=float)),
                   gps_lat=gps_lat, gps_lon=gps_lon), track
