"""Association over the whole map: overlapping camera windows scored by the GNN, one
global clustering with cannot-link, tile by tile.

Positions are (east, north) metres in the map's metric frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from geograph_cli.clustering.sparse import cluster_sparse
from geograph_cli.mapping.tiles import Tile, make_tiles, owning_tile
from geograph_cli.mapping.windows import (
    EdgeRecords,
    WindowScorer,
    aggregate_edges,
    camera_pair_windows,
    camera_windows,
    cap_window,
    detections_by_camera,
    score_windows,
)


@dataclass(frozen=True)
class WindowOptions:
    """Window association settings.

    radius_m: a window is a camera and every camera within this distance; max_nodes: the
    most detections in one window (the GNN is quadratic in them); floor: window scores
    under it are not stored (they count as 0); aggregate: 'mean' or 'max' over the
    windows that hold a pair; tile_size_m: side of a tile (0: the map in one piece);
    tile_margin_m: the overlap around a tile (None: 2 * radius_m + 40 m); batch: windows
    per scorer call.
    """

    radius_m: float = 30.0
    max_nodes: int = 256
    floor: float = 0.05
    aggregate: str = "mean"
    tile_size_m: float = 0.0
    tile_margin_m: float | None = None
    batch: int = 32

    @property
    def margin_m(self) -> float:
        return 2.0 * self.radius_m + 40.0 if self.tile_margin_m is None else self.tile_margin_m


@dataclass
class CameraSet:
    """The cameras: (C, 2) positions in metres, headings in degrees, whether each is a
    pinhole (perspective) camera, and whether it takes part (None: all; an image that
    could not be read joins no window)."""

    pos: np.ndarray
    heading_deg: np.ndarray
    pinhole: np.ndarray
    usable: np.ndarray | None = None


def tile_edges(tile: Tile, cameras: CameraSet, det_image: np.ndarray, det_score: np.ndarray,
               scorer: WindowScorer, options: WindowOptions,
               dets_of_camera: Sequence[np.ndarray],
               on_capped: Callable[[int], None] | None = None) -> EdgeRecords:
    """The aggregated edge scores of one tile's windows (seeds: the tile's cameras, whose
    windows hold only the tile's cameras). on_capped(count): how many windows held more
    than options.max_nodes detections (their farthest cameras were left out)."""
    local = tile.cameras
    windows = camera_windows(cameras.pos[local], options.radius_m,
                             pinhole=cameras.pinhole[local],
                             heading_deg=cameras.heading_deg[local])
    windows = [local[w] for w in windows]
    counts = np.array([len(d) for d in dets_of_camera], dtype=np.int64)
    capped = [cap_window(w, counts, options.max_nodes) for w in windows]
    if on_capped is not None:
        on_capped(sum(len(c) < len(w) or counts[w[0]] > options.max_nodes
                      for c, w in zip(capped, windows, strict=True)))
    windows = capped
    records = score_windows(scorer, windows, dets_of_camera, det_image, det_score,
                            options.max_nodes, options.floor, options.batch)
    keys, per_pair = camera_pair_windows(windows, len(cameras.pos))
    return aggregate_edges(records, det_image, keys, per_pair, len(cameras.pos),
                           options.aggregate)


def associate_tile(tile: Tile, cameras: CameraSet, det_image: np.ndarray,
                   det_score: np.ndarray, scorer: WindowScorer,
                   method: str, threshold: float, options: WindowOptions,
                   dets_of_camera: Sequence[np.ndarray],
                   on_capped: Callable[[int], None] | None = None) -> list[np.ndarray]:
    """The objects (member detection arrays) one tile finds among its cameras' detections,
    all of them: the caller keeps those the tile owns."""
    dets = np.concatenate([dets_of_camera[c] for c in tile.cameras]) if len(tile.cameras) \
        else np.zeros(0, np.int64)
    if len(dets) == 0:
        return []
    dets = np.sort(dets)
    edges = tile_edges(tile, cameras, det_image, det_score, scorer, options, dets_of_camera,
                       on_capped)
    local = np.searchsorted(dets, edges.i), np.searchsorted(dets, edges.j)
    labels = cluster_sparse(len(dets), local[0], local[1], edges.p, det_image[dets], method,
                            threshold)
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(int(labels.max()) + 2))
    return [dets[order[starts[k]:starts[k + 1]]] for k in range(int(labels.max()) + 1)]


def active_tiles(cameras: CameraSet, options: WindowOptions) -> list[Tile]:
    """The tiles of the usable cameras (tile cameras are indices into all cameras), in
    the order association visits them; tile t of this list is "tile t" of the store."""
    active = np.arange(len(cameras.pos)) if cameras.usable is None \
        else np.flatnonzero(cameras.usable)
    return [replace(t, cameras=active[t.cameras])
            for t in make_tiles(cameras.pos[active], options.tile_size_m, options.margin_m)]


def owned_tile_objects(t: int, tiles: list[Tile], cameras: CameraSet, det_image: np.ndarray,
                       det_score: np.ndarray, det_pos: np.ndarray, scorer: WindowScorer,
                       method: str, threshold: float, options: WindowOptions,
                       dets_of_camera: Sequence[np.ndarray],
                       on_capped: Callable[[int], None] | None = None) -> list[np.ndarray]:
    """The objects tile t finds and owns (their mean per-view position lies nearest its
    core). Needs only the detections of the tile's cameras (core and margin)."""
    found = associate_tile(tiles[t], cameras, det_image, det_score, scorer, method,
                           threshold, options, dets_of_camera, on_capped)
    centres = np.array([det_pos[g].mean(axis=0) for g in found]).reshape(-1, 2)
    owner = owning_tile(tiles, centres)
    return [g for g, o in zip(found, owner, strict=True) if o == t]


def claim_detections(per_tile: Sequence[Sequence[np.ndarray]], n: int) -> list[np.ndarray]:
    """The map objects from every tile's owned objects, tiles in order: a detection kept by
    an earlier tile is not given to a later one (an object left empty disappears)."""
    taken = np.zeros(n, dtype=bool)
    objects: list[np.ndarray] = []
    for kept in per_tile:
        for g in kept:
            g = g[~taken[g]]
            if len(g):
                taken[g] = True
                objects.append(g)
    return objects


def associate_map(cameras: CameraSet, det_image: np.ndarray, det_score: np.ndarray,
                  det_pos: np.ndarray, scorer: WindowScorer, method: str = "cannot_link",
                  threshold: float = 0.5, options: WindowOptions | None = None,
                  done: dict[int, list[np.ndarray]] | None = None,
                  on_tile: Callable[[int, list[np.ndarray]], None] | None = None,
                  on_capped: Callable[[int], None] | None = None) -> list[np.ndarray]:
    """Map objects (each an array of detection indices) from window association, tile by
    tile.

    det_image (N,) camera index, det_score (N,), det_pos (N, 2) per-view positions in
    metres (they place an object in its tile: the mean of its views). done: objects of
    tiles already finished (tile index -> objects), for resume; on_tile(t, objects) is
    called as each tile finishes; on_capped(count) with each tile's windows over
    options.max_nodes. Each tile keeps the objects it owns; a detection kept
    by an earlier tile is not given to a later one.
    """
    options = options or WindowOptions()
    done = done or {}
    tiles = active_tiles(cameras, options)
    dets_of_camera = detections_by_camera(np.asarray(det_image), len(cameras.pos))
    per_tile = []
    for t in range(len(tiles)):
        if t in done:
            kept = done[t]
        else:
            kept = owned_tile_objects(t, tiles, cameras, det_image, det_score, det_pos,
                                      scorer, method, threshold, options, dets_of_camera,
                                      on_capped)
            if on_tile is not None:
                on_tile(t, kept)
        per_tile.append(kept)
    return claim_detections(per_tile, len(det_image))


def labels_from_objects(objects: Sequence[np.ndarray], n: int) -> np.ndarray:
    """(N,) object index per detection, -1 for detections in no object."""
    labels = np.full(n, -1, dtype=np.int64)
    for k, g in enumerate(objects):
        labels[g] = k
    return labels
