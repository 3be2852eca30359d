"""Association windows over the whole map: every camera with its neighbours.

A window is one camera (its seed) and every mapped camera within ``radius_m`` of it, so
every pair of cameras closer than the radius shares at least one window (the seed's), and
the GNN scores every pair of their detections at least once. Windows overlap; a pair of
detections scored in several windows gets the mean of its scores (see aggregate_edges).

Positions are (east, north) metres in the map's metric frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

EDGE_AGGREGATIONS = ("mean", "max")


def camera_windows(cam_pos: np.ndarray, radius_m: float, seeds: np.ndarray | None = None,
                   pinhole: np.ndarray | None = None, heading_deg: np.ndarray | None = None,
                   max_heading_diff_deg: float = 60.0) -> list[np.ndarray]:
    """One window per seed camera (default: every camera), duplicates removed.

    cam_pos: (C, 2) metres. A window holds the seed first, then the cameras within
    radius_m nearest first (ties by index). Two pinhole cameras share a window only if
    their headings differ by at most max_heading_diff_deg (back-to-back dashcams see
    different streets); panoramas pair with any camera. Windows with the same set of
    cameras are kept once (the first in seed order).
    """
    cam_pos = np.asarray(cam_pos, dtype=np.float64).reshape(-1, 2)
    n = len(cam_pos)
    seeds = np.arange(n) if seeds is None else np.asarray(seeds, dtype=np.int64)
    if n == 0 or len(seeds) == 0:
        return []
    pinhole = np.zeros(n, bool) if pinhole is None else np.asarray(pinhole, bool)
    heading = np.zeros(n) if heading_deg is None else np.asarray(heading_deg, float)
    tree = cKDTree(cam_pos)
    seen: set[bytes] = set()
    windows = []
    for seed, members in zip(seeds.tolist(),
                             tree.query_ball_point(cam_pos[seeds], radius_m), strict=True):
        members = np.asarray(members, dtype=np.int64)
        if pinhole[seed]:
            diff = np.abs((heading[members] - heading[seed] + 180.0) % 360.0 - 180.0)
            members = members[~pinhole[members] | (diff <= max_heading_diff_deg)]
        dist = np.linalg.norm(cam_pos[members] - cam_pos[seed], axis=1)
        order = np.lexsort((members, dist))
        members = members[order]
        members = np.concatenate([[seed], members[members != seed]])
        key = np.sort(members).tobytes()
        if key in seen:
            continue
        seen.add(key)
        windows.append(members)
    return windows


def cap_window(window: np.ndarray, dets_per_camera: np.ndarray, max_nodes: int) -> np.ndarray:
    """The window's first cameras (seed, then nearest) whose detections fit max_nodes.

    The seed always stays, even alone over the cap (its detections are then truncated by
    the caller); the GNN's memory grows with the square of a window's detections.
    """
    counts = np.asarray(dets_per_camera)[window]
    total = np.cumsum(counts)
    keep = max(1, int(np.searchsorted(total, max_nodes, side="right")))
    return window[:keep]


def window_detections(window: np.ndarray, dets_of_camera: Sequence[np.ndarray],
                      det_score: np.ndarray, max_nodes: int) -> np.ndarray:
    """Detection indices of a window's cameras (camera order), at most max_nodes: where the
    seed alone has more, its highest-scoring ones."""
    dets = np.concatenate([dets_of_camera[c] for c in window]) if len(window) else \
        np.zeros(0, np.int64)
    if len(dets) > max_nodes:
        dets = dets[np.argsort(-det_score[dets], kind="stable")[:max_nodes]]
        dets = np.sort(dets)
    return dets.astype(np.int64)


def detections_by_camera(det_image: np.ndarray, num_cameras: int) -> list[np.ndarray]:
    """(C,) list: each camera's detection indices, ascending."""
    order = np.argsort(det_image, kind="stable")
    starts = np.searchsorted(det_image[order], np.arange(num_cameras + 1))
    return [order[starts[c]:starts[c + 1]] for c in range(num_cameras)]


@dataclass
class EdgeRecords:
    """Scores of detection pairs from windows: (R,) each; i < j detection indices, p the
    window's same-object probability. A pair scored in several windows appears once per
    window. ``windows_per_pair_key`` counts, per camera pair, the windows holding both."""

    i: np.ndarray
    j: np.ndarray
    p: np.ndarray

    @classmethod
    def empty(cls) -> EdgeRecords:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))

    @classmethod
    def concat(cls, parts: Iterable[EdgeRecords]) -> EdgeRecords:
        parts = list(parts)
        if not parts:
            return cls.empty()
        return cls(np.concatenate([r.i for r in parts]), np.concatenate([r.j for r in parts]),
                   np.concatenate([r.p for r in parts]))


def window_edge_records(dets: np.ndarray, probs: np.ndarray, det_image: np.ndarray,
                        floor: float) -> EdgeRecords:
    """A window's pairs of detections in different images whose probability >= floor.

    dets: (n,) detection indices; probs: (n, n) the GNN's probabilities (symmetrised here).
    Pairs under the floor are not kept: they count as 0 in the mean over windows.
    """
    n = len(dets)
    if n < 2:
        return EdgeRecords.empty()
    sym = (probs + probs.T) / 2.0
    img = det_image[dets]
    keep = (sym >= floor) & (img[:, None] != img[None, :])
    a, b = np.nonzero(np.triu(keep, k=1))
    da, db = dets[a], dets[b]
    return EdgeRecords(np.minimum(da, db), np.maximum(da, db), sym[a, b].astype(np.float64))


def camera_pair_windows(windows: Sequence[np.ndarray], num_cameras: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Sorted camera-pair keys (lo * C + hi) and how many windows hold each pair."""
    keys = []
    for w in windows:
        if len(w) < 2:
            continue
        a, b = np.triu_indices(len(w), k=1)
        lo, hi = np.minimum(w[a], w[b]), np.maximum(w[a], w[b])
        keys.append(lo * num_cameras + hi)
    if not keys:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    uniq, counts = np.unique(np.concatenate(keys), return_counts=True)
    return uniq, counts


def aggregate_edges(records: EdgeRecords, det_image: np.ndarray,
                    pair_keys: np.ndarray, pair_counts: np.ndarray, num_cameras: int,
                    how: str = "mean") -> EdgeRecords:
    """One score per detection pair from its windows' scores.

    mean: the sum of the kept scores over the number of windows that hold both cameras
    (a window that scored the pair under the floor adds 0); max: the highest score.
    """
    if how not in EDGE_AGGREGATIONS:
        raise ValueError(f"edge aggregation must be one of {EDGE_AGGREGATIONS}, got {how!r}")
    if len(records.i) == 0:
        return EdgeRecords.empty()
    n = int(max(records.i.max(), records.j.max())) + 1
    key = records.i * n + records.j
    uniq, inverse = np.unique(key, return_inverse=True)
    i, j = uniq // n, uniq % n
    if how == "max":
        p = np.full(len(uniq), -np.inf)
        np.maximum.at(p, inverse, records.p)
        return EdgeRecords(i, j, p)
    sums = np.bincount(inverse, weights=records.p, minlength=len(uniq))
    ci, cj = det_image[i], det_image[j]
    cam_key = np.minimum(ci, cj) * num_cameras + np.maximum(ci, cj)
    pos = np.searchsorted(pair_keys, cam_key)
    found = (pos < len(pair_keys)) & (pair_keys[np.minimum(pos, len(pair_keys) - 1)] == cam_key)
    windows = np.where(found, pair_counts[np.minimum(pos, len(pair_keys) - 1)], 1)
    seen = np.bincount(inverse, minlength=len(uniq))
    return EdgeRecords(i, j, np.minimum(1.0, sums / np.maximum(windows, seen)))


WindowScorer = Callable[[list[np.ndarray]], list[np.ndarray]]
"""Windows' detection indices (n_w,) -> (n_w, n_w) same-object probabilities."""


def score_windows(scorer: WindowScorer, windows: Sequence[np.ndarray],
                  dets_of_camera: Sequence[np.ndarray], det_image: np.ndarray,
                  det_score: np.ndarray, max_nodes: int, floor: float, batch: int = 32,
                  on_batch: Callable[[int, EdgeRecords], None] | None = None
                  ) -> EdgeRecords:
    """Every window's edge records, scoring `batch` windows per scorer call.

    windows: already capped (cap_window), so the camera-pair counts of aggregate_edges see
    the same windows. on_batch(first window index, records) is called after each batch
    (for a partial store).
    """
    parts = []
    for start in range(0, len(windows), batch):
        chunk = windows[start:start + batch]
        dets = [window_detections(w, dets_of_camera, det_score, max_nodes) for w in chunk]
        scored = [d for d in dets if len(np.unique(det_image[d])) >= 2]
        probs = scorer(scored) if scored else []
        records = EdgeRecords.concat(window_edge_records(d, pr, det_image, floor)
                                     for d, pr in zip(scored, probs, strict=True))
        parts.append(records)
        if on_batch is not None:
            on_batch(start, records)
    return EdgeRecords.concat(parts)
