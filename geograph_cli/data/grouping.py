"""Scenes from camera positions: each image with its nearest neighbours within a radius.

Metric frame. Neighbour search runs on Earth-centred Cartesian coordinates of a sphere of
radius 6,371,000 m (the radius of the project's haversine distance). The straight-line
(chord) distance between two points is a monotonic function of their great-circle distance,
so "chord <= 2 R sin(r / 2R)" is exactly "haversine <= r", at any extent: a street, a city
or a continent, with no projection distortion and no choice of origin. A local aeqd frame
(LocalFrame) would be as good within ~100 km but its scale error grows with the distance
from its origin, and a UTM zone breaks at zone edges; the sphere has neither problem.

Scenes. A seed image takes up to ``views - 1`` nearest others within the radius. When both
the seed and a candidate are perspective (pinhole) cameras, the candidate must face within
``max_heading_diff_deg`` of the seed's heading (two dashcams back to back see different
streets); a panorama sees every direction, so it pairs with any camera. A pinhole whose
heading is unknown (NaN) pairs with panoramas only: nothing says it faces the same way.
Candidates come from the same split as the seed only, so grouping never mixes train and
test images. Scenes may overlap; scenes with the same set of images are kept once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.data.records import CameraRecord, SceneRecord
from geograph_cli.geometry import EARTH_RADIUS_M

SCENE_PREFIX = "g-"


def sphere_xyz(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """(N,) degrees -> (N, 3) Earth-centred coordinates in metres on the haversine sphere."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    cos_lat = np.cos(lat)
    return EARTH_RADIUS_M * np.stack([cos_lat * np.cos(lon), cos_lat * np.sin(lon), np.sin(lat)],
                                     axis=1)


def chord_for_arc(radius_m: float) -> float:
    """The chord length (m) of a great-circle arc of radius_m metres."""
    return 2.0 * EARTH_RADIUS_M * np.sin(radius_m / (2.0 * EARTH_RADIUS_M))


def _heading_ok(seed_heading: np.ndarray, seed_pinhole: np.ndarray, cand_heading: np.ndarray,
                cand_pinhole: np.ndarray, max_diff_deg: float) -> np.ndarray:
    """(S, K) bool: the pair may share a scene (any panorama, or pinholes facing alike)."""
    diff = np.abs((cand_heading - seed_heading[:, None] + 180.0) % 360.0 - 180.0)
    both_pinhole = seed_pinhole[:, None] & cand_pinhole
    return ~both_pinhole | (diff <= max_diff_deg)


def _select_rows(tree: cKDTree, xyz: np.ndarray, seeds: np.ndarray, k: int, chord: float,
                 heading: np.ndarray, pinhole: np.ndarray, group: np.ndarray,
                 max_diff_deg: float, want: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest admissible neighbours of seeds among the k nearest points.

    Returns (chosen (S, want) int64 point indices, -1 padded, nearest first; exhausted (S,)
    bool: True where the k-list already held every point inside the radius, so no better
    choice can exist beyond it).
    """
    n = xyz.shape[0]
    _, idx = tree.query(xyz[seeds], k=k, distance_upper_bound=chord, workers=-1)
    idx = idx.reshape(len(seeds), k)
    inside = idx < n
    safe = np.where(inside, idx, 0)
    valid = inside & (safe != seeds[:, None]) & (group[safe] == group[seeds][:, None])
    valid &= _heading_ok(heading[seeds], pinhole[seeds], heading[safe], pinhole[safe],
                         max_diff_deg)
    # A stable argsort of "not valid" moves valid candidates first, keeping distance order.
    order = np.argsort(~valid, axis=1, kind="stable")[:, :want]
    picked = np.take_along_axis(safe, order, axis=1)
    picked_valid = np.take_along_axis(valid, order, axis=1)
    chosen = np.where(picked_valid, picked, -1).astype(np.int64)
    if chosen.shape[1] < want:
        chosen = np.pad(chosen, ((0, 0), (0, want - chosen.shape[1])), constant_values=-1)
    exhausted = ~inside[:, -1] | (k >= n)
    return chosen, exhausted


def group_poses(lat_deg: np.ndarray, lon_deg: np.ndarray, heading_deg: np.ndarray,
                pinhole: np.ndarray, radius_m: float = 30.0, views: int = 4,
                max_heading_diff_deg: float = 60.0, seeds: np.ndarray | None = None,
                group: np.ndarray | None = None) -> np.ndarray:
    """Vectorised grouping of N poses into scenes.

    lat_deg, lon_deg, heading_deg: (N,) degrees; pinhole: (N,) bool, True for perspective
    cameras; seeds: indices of the images that seed a scene (default all); group: (N,) int
    labels (e.g. split codes); neighbours come from the seed's group only.
    Returns (S, views) int64 point indices, -1 padded: column 0 is the seed, then its
    admissible neighbours nearest first. Rows with the same set of images appear once
    (the first, in seed order).
    """
    if views < 1:
        raise ValueError(f"views must be at least 1, got {views}")
    if not radius_m > 0:
        raise ValueError(f"radius must be positive, got {radius_m}")
    lat = np.asarray(lat_deg, dtype=np.float64)
    n = lat.shape[0]
    seeds = np.arange(n, dtype=np.int64) if seeds is None else np.asarray(seeds, dtype=np.int64)
    if n == 0 or seeds.size == 0:
        return np.empty((0, views), dtype=np.int64)
    heading = np.asarray(heading_deg, dtype=np.float64)
    pinhole = np.asarray(pinhole, dtype=bool)
    group = np.zeros(n, dtype=np.int64) if group is None else np.asarray(group, dtype=np.int64)
    xyz = sphere_xyz(lat, lon_deg)
    tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)
    chord = chord_for_arc(radius_m)
    want = views - 1
    out = np.full((seeds.size, views), -1, dtype=np.int64)
    out[:, 0] = seeds
    if want > 0:
        # Rejected candidates (other split, pinhole facing away, self) are why k > views;
        # rows that run out of candidates before the radius is exhausted ask again with 2k.
        k = min(n, 2 * views)
        todo = np.arange(seeds.size)
        while todo.size:
            chosen, exhausted = _select_rows(tree, xyz, seeds[todo], k, chord, heading,
                                             pinhole, group, max_heading_diff_deg, want)
            done = exhausted | (chosen[:, -1] >= 0)
            out[todo[done], 1:] = chosen[done]
            todo = todo[~done]
            k = min(n, 2 * k)
    return _dedupe_rows(out)


def _dedupe_rows(rows: np.ndarray) -> np.ndarray:
    """Keep the first row of each distinct set of members (-1 padding ignored)."""
    if rows.shape[0] < 2:
        return rows
    key = np.sort(rows, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    return rows[np.sort(first)]


def group_cameras(cameras: Sequence[CameraRecord], radius_m: float = 30.0, views: int = 4,
                  max_heading_diff_deg: float = 60.0,
                  seeds: Sequence[str] | None = None) -> list[SceneRecord]:
    """Scenes of up to ``views`` images within ``radius_m`` metres of each seed camera.

    seeds: the image ids that seed a scene (default every camera); neighbours may be any
    camera of the seed's split. Scenes are tagged source 'group', id 'g-<seed image id>',
    split of the seed; images are listed seed first, then nearest first.
    """
    cams = list(cameras)
    if not cams:
        return []
    splits = sorted({c.split for c in cams})
    split_code = {s: i for i, s in enumerate(splits)}
    position = {c.image_id: i for i, c in enumerate(cams)}
    seed_idx = None if seeds is None else np.array([position[s] for s in seeds], dtype=np.int64)
    rows = group_poses(
        np.array([c.lat for c in cams]), np.array([c.lon for c in cams]),
        np.array([c.heading_deg for c in cams]),
        np.array([c.camera.get("kind") == "pinhole" for c in cams]),
        radius_m=radius_m, views=views, max_heading_diff_deg=max_heading_diff_deg,
        seeds=seed_idx, group=np.array([split_code[c.split] for c in cams]),
    )
    scenes = []
    for row in rows:
        members = [cams[i].image_id for i in row if i >= 0]
        seed = cams[row[0]]
        scenes.append(SceneRecord(f"{SCENE_PREFIX}{seed.image_id}", members, seed.split, "group"))
    return scenes
