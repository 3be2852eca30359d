"""Geographic tiles with an overlap margin, so association can run tile by tile.

A tile is a square core of ``size_m`` metres on a grid in the map's metric frame
(half-open: [x0, x0 + size) x [y0, y0 + size)) plus a margin on every side. A tile sees
the cameras of its core and margin, and keeps the objects whose position falls in its
core, so every object is resolved by exactly one tile. With a margin wider than the
distance over which association decisions interact (windows, object ranges), a tiled
map equals the map made in one piece.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tile:
    """One tile: grid cell (col, row), its core bounds in metres and the cameras it sees."""

    col: int
    row: int
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the core
    cameras: np.ndarray  # (c,) camera indices inside core + margin

    def holds(self, pos: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """(K,) bool: positions (K, 2) inside the core (grown by margin_m on every side:
        the core + margin)."""
        return _in_bounds(np.asarray(pos).reshape(-1, 2), self.bounds, margin_m)

    def core_cameras(self, cam_pos: np.ndarray) -> np.ndarray:
        """(c,) the tile's cameras whose positions (cam_pos (M, 2) m, all cameras) lie in
        its core: every camera is in one tile's core."""
        return self.cameras[self.holds(np.asarray(cam_pos)[self.cameras])]


def _in_bounds(pos: np.ndarray, bounds: tuple[float, float, float, float],
               margin_m: float) -> np.ndarray:
    """(K,) bool: positions (K, 2) in the half-open box bounds grown by margin_m."""
    xmin, ymin, xmax, ymax = bounds
    return ((pos[:, 0] >= xmin - margin_m) & (pos[:, 0] < xmax + margin_m)
            & (pos[:, 1] >= ymin - margin_m) & (pos[:, 1] < ymax + margin_m))


def make_tiles(cam_pos: np.ndarray, size_m: float | None, margin_m: float) -> list[Tile]:
    """Tiles covering the cameras (C, 2) metres; size_m None or 0: one tile for all.

    The grid is anchored at multiples of size_m, so it does not depend on which cameras
    are present. Tiles whose core holds no camera are left out; an object there belongs to
    the nearest tile (owning_tile).
    """
    cam_pos = np.asarray(cam_pos, float).reshape(-1, 2)
    if len(cam_pos) == 0:
        return []
    if not size_m:
        inf = float("inf")
        return [Tile(0, 0, (-inf, -inf, inf, inf), np.arange(len(cam_pos)))]
    if margin_m < 0:
        raise ValueError(f"tile margin must not be negative, got {margin_m}")
    cell = np.floor(cam_pos / size_m).astype(np.int64)
    tiles = []
    for col, row in sorted({(int(c), int(r)) for c, r in cell}):
        xmin, ymin = col * size_m, row * size_m
        xmax, ymax = xmin + size_m, ymin + size_m
        bounds = (xmin, ymin, xmax, ymax)
        tiles.append(Tile(col, row, bounds,
                          np.flatnonzero(_in_bounds(cam_pos, bounds, margin_m))))
    return tiles


def owning_tile(tiles: list[Tile], pos: np.ndarray) -> np.ndarray:
    """(K,) index of the tile whose core is nearest each position (0 m inside it); ties
    go to the lower index. Every position has exactly one owner."""
    pos = np.asarray(pos, float).reshape(-1, 2)
    if not tiles:
        return np.full(len(pos), -1, dtype=np.int64)
    bounds = np.array([t.bounds for t in tiles])  # (T, 4)
    dx = np.maximum(np.maximum(bounds[None, :, 0] - pos[:, None, 0], 0.0),
                    pos[:, None, 0] - bounds[None, :, 2])
    dy = np.maximum(np.maximum(bounds[None, :, 1] - pos[:, None, 1], 0.0),
                    pos[:, None, 1] - bounds[None, :, 3])
    inside = np.array([t.holds(pos) for t in tiles]).T.reshape(len(pos), len(tiles))
    dist = np.where(inside, -1.0, np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0)))
    return np.argmin(dist, axis=1).astype(np.int64)
