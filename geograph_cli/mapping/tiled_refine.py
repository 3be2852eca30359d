"""Stage D tile by tile: the adjustment of mapping.refine solved per geographic tile.

With ``--tile-size`` the map's tiles (mapping.tiles: a core plus a margin) each solve the
adjustment of the objects whose fused position lies in the tile's core + margin (and of
the objects the tile owns, wherever they lie), with those objects' observations from the
tile's cameras (core + margin). A tile keeps:

* the refined position and uncertainty of the objects it owns (owning_tile on the fused
  position, the rule association uses);
* the poses of the cameras whose GPS position lies in its core (every camera is in one
  core);
* the refined place of each detection whose object it owns (the place follows that
  tile's pose of the detection's camera) and, for a detection in no object, or whose
  object's tile does not see its camera, the place under the pose of its camera's core
  tile.

The margin gives each tile the context of its neighbours' cameras and objects, so a
tile's own objects and cameras come out close to the map solved in one piece; the whole
map and N torchrun ranks run the same ``refine_tile`` per tile and the same
``assemble_tiles``. A tile whose adjustment fails keeps GPS poses for its cameras (the
caller reports the failure, naming the tile).

Positions are (east, north) metres in the map frame; headings and bearings degrees
clockwise from north.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.associate import map_cameras, window_options
from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.global_association import active_tiles
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.refine import (
    RefinedMap,
    RefineError,
    RefineOptions,
    refine_map,
)
from geograph_cli.mapping.tiles import Tile, owning_tile


@dataclass
class TileRefinement:
    """What one tile gives the map. objects (k,) the object indices it owns, with their
    refined obj_pos (k, 2) m and uncertainty_m (k,) (inf: not solved); cameras (c,) the
    image indices in its core with camera_shift_m (c, 2) and heading_shift_deg (c,);
    rows (n,) the detections whose place it gives, with det_shift_m (n, 2), det_turn_deg
    (n,) (their camera's pose in this tile) and outlier (n,); failure: why the
    adjustment did not solve (None: it did), then every shift is zero."""

    tile: int
    objects: np.ndarray
    obj_pos: np.ndarray
    uncertainty_m: np.ndarray
    cameras: np.ndarray
    camera_shift_m: np.ndarray
    heading_shift_deg: np.ndarray
    rows: np.ndarray
    det_shift_m: np.ndarray
    det_turn_deg: np.ndarray
    outlier: np.ndarray
    failure: str | None = None


def camera_tiles(tiles: list[Tile], cam_pos: np.ndarray) -> np.ndarray:
    """(M,) the tile whose core holds each camera's GPS position (cam_pos (M, 2) m); -1
    for a camera in no tile (one that could not be read)."""
    out = np.full(len(cam_pos), -1, dtype=np.int64)
    for t, tile in enumerate(tiles):
        out[tile.core_cameras(cam_pos)] = t
    return out


def detection_tiles(labels: np.ndarray, obj_owner: np.ndarray, det_image: np.ndarray,
                    tiles: list[Tile], cam_tile: np.ndarray) -> np.ndarray:
    """(N,) the tile that gives each detection its refined place: its object's owner when
    that tile sees the detection's camera, else its camera's core tile (cam_tile (M,))."""
    out = cam_tile[det_image].copy()
    has = np.flatnonzero(labels >= 0)
    owner = obj_owner[labels[has]]
    for t in np.unique(owner):
        pick = has[owner == t]
        seen = np.isin(det_image[pick], tiles[t].cameras)
        out[pick[seen]] = t
    return out


def _take_images(images: MapImages, idx: np.ndarray) -> MapImages:
    """The images idx (c,) of a map, in that order."""
    return MapImages([images.ids[i] for i in idx], [images.paths[i] for i in idx],
                     images.lat[idx], images.lon[idx], images.heading_deg[idx],
                     images.height_m[idx], [images.cameras[i] for i in idx],
                     None if images.gps_lat is None else images.gps_lat[idx],
                     None if images.gps_lon is None else images.gps_lon[idx])


def _lookup(keys: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each of query (n,) sits in the sorted unique keys (k,): (found (n,) bool,
    position (n,), valid where found)."""
    at = np.searchsorted(keys, query)
    if not len(keys):
        return np.zeros(len(query), dtype=bool), at
    return keys[np.minimum(at, len(keys) - 1)] == query, at


def refine_tile(t: int, tiles: list[Tile], margin_m: float, labels: np.ndarray,
                obj_pos: np.ndarray, obj_owner: np.ndarray, det_tile: np.ndarray,
                table: DetectionTable, places: DetectionPlaces, images: MapImages,
                cam_pos: np.ndarray, options: RefineOptions) -> TileRefinement:
    """Tile t's adjustment (see the module notes) over the rows of table it holds.

    labels (N,) object per row (-1 none); obj_pos (K, 2) fused positions; obj_owner (K,)
    and det_tile (N,) from owning_tile / detection_tiles over the same tiles; cam_pos
    (M, 2) the cameras' GPS positions, image indices into images. Needs only the rows of
    the tile's cameras (core + margin): a rank holds those of its tiles.
    """
    tile = tiles[t]
    in_tile = np.zeros(len(images), dtype=bool)
    in_tile[tile.cameras] = True
    zone = np.r_[tile.holds(obj_pos, margin_m) | (obj_owner == t), False]
    sub_rows = np.flatnonzero(zone[labels] & in_tile[table.image])  # labels -1: the False
    cams, cam_local = np.unique(table.image[sub_rows], return_inverse=True)
    objs, obj_local = np.unique(labels[sub_rows], return_inverse=True)
    shift = np.zeros((len(cams), 2))
    turn = np.zeros(len(cams))
    solved_pos = obj_pos[objs].copy()
    solved_unc = np.full(len(objs), np.inf)
    sub_outlier = np.zeros(len(sub_rows), dtype=bool)
    failure = None
    if len(sub_rows):
        sub_table = replace(table.take(sub_rows), image=cam_local.astype(np.int64))
        try:
            sol = refine_map(obj_local.astype(np.int64), obj_pos[objs], sub_table,
                             places.take(sub_rows), _take_images(images, cams), options)
        except RefineError as exc:
            failure = str(exc)
        else:
            shift, turn = sol.camera_shift_m, sol.heading_shift_deg
            solved_pos, solved_unc, sub_outlier = sol.obj_pos, sol.uncertainty_m, sol.outlier

    def pose_of(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This tile's (shift (n, 2), turn (n,)) of cameras image (n,): zero if unsolved."""
        found, at = _lookup(cams, image)
        s, h = np.zeros((len(image), 2)), np.zeros(len(image))
        s[found], h[found] = shift[at[found]], turn[at[found]]
        return s, h

    owned = np.flatnonzero(obj_owner == t)
    found, at = _lookup(objs, owned)
    own_pos, own_unc = obj_pos[owned].copy(), np.full(len(owned), np.inf)
    own_pos[found], own_unc[found] = solved_pos[at[found]], solved_unc[at[found]]
    core = tile.core_cameras(cam_pos)
    core_shift, core_turn = pose_of(core)
    rows = np.flatnonzero(det_tile == t)
    det_shift, det_turn = pose_of(table.image[rows])
    outlier = np.zeros(len(rows), dtype=bool)
    # Only rows of objects this tile owns were judged by its solve; others stay in.
    hit, in_sub = _lookup(sub_rows, rows)
    mine = hit & (labels[rows] >= 0) & (obj_owner[np.maximum(labels[rows], 0)] == t)
    outlier[mine] = sub_outlier[in_sub[mine]]
    return TileRefinement(t, owned, own_pos, own_unc, core, core_shift, core_turn, rows,
                          det_shift, det_turn, outlier, failure)


def assemble_tiles(results: list[TileRefinement], obj_pos: np.ndarray,
                   places: DetectionPlaces, n_images: int, sigma_gps_m: float) -> RefinedMap:
    """The map's RefinedMap from every tile's TileRefinement (rows, objects and images
    index the map's detections (N,), objects (K,) and images (n_images,)); anything no
    tile gave keeps its unrefined value (GPS pose, fused position, inf uncertainty)."""
    cam_shift, cam_turn = np.zeros((n_images, 2)), np.zeros(n_images)
    det_shift, det_turn, outlier = detection_shifts(results, len(places.bearing_deg))
    obj, unc = obj_pos.copy(), np.full(len(obj_pos), np.inf)
    for r in results:
        cam_shift[r.cameras], cam_turn[r.cameras] = r.camera_shift_m, r.heading_shift_deg
        obj[r.objects], unc[r.objects] = r.obj_pos, r.uncertainty_m
    new = places.moved(det_shift, det_turn)
    moved = int(np.sum(np.hypot(cam_shift[:, 0], cam_shift[:, 1]) > 4.0 * sigma_gps_m))
    return RefinedMap(new.cam, new.bearing_deg, new.pos, outlier, obj, unc, cam_shift,
                      cam_turn, moved, None)


def detection_shifts(results: list[TileRefinement], n: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per detection of the map (n rows): the shift (n, 2) m and turn (n,) deg of its
    camera's pose in the tile that gives its place, and its outlier flag (n,); zero and
    False where no tile gives it."""
    det_shift, det_turn = np.zeros((n, 2)), np.zeros(n)
    outlier = np.zeros(n, dtype=bool)
    for r in results:
        det_shift[r.rows], det_turn[r.rows] = r.det_shift_m, r.det_turn_deg
        outlier[r.rows] = r.outlier
    return det_shift, det_turn, outlier


def refine_tiles(tiles: list[Tile], margin_m: float, labels: np.ndarray, obj_pos: np.ndarray,
                 table: DetectionTable, places: DetectionPlaces, images: MapImages,
                 cam_pos: np.ndarray, options: RefineOptions,
                 which: np.ndarray | None = None) -> list[TileRefinement]:
    """refine_tile for the tiles `which` (None: all), over the rows of table given."""
    obj_owner = owning_tile(tiles, obj_pos)
    det_tile = detection_tiles(labels, obj_owner, table.image, tiles,
                               camera_tiles(tiles, cam_pos))
    chosen = range(len(tiles)) if which is None else [int(t) for t in which]
    return [refine_tile(t, tiles, margin_m, labels, obj_pos, obj_owner, det_tile, table,
                        places, images, cam_pos, options) for t in chosen]


def refine_options(options: MapOptions) -> RefineOptions:
    """The adjustment's settings from the map's (--gps-sigma, --heading-sigma)."""
    return RefineOptions(sigma_gps_m=options.gps_sigma_m,
                         sigma_heading_deg=options.heading_sigma_deg)


def map_tiles(images: MapImages, ok: np.ndarray, frame: LocalFrame, options: MapOptions
              ) -> tuple[list[Tile], np.ndarray, float]:
    """The tiles of a map's usable cameras as association makes them (--tile-size,
    --tile-margin), the cameras' GPS positions (M, 2) m and the margin, m."""
    window = window_options(options)
    cameras = map_cameras(images, frame)
    cameras.usable = ok
    return active_tiles(cameras, window), cameras.pos, window.margin_m
