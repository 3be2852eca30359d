"""Refinement tile by tile (as the torchrun ranks run it) against the map in one piece.

The street grid of refine_scale.py (cameras every 10 m along the streets of 100 m blocks,
trees on both kerbs, each seen by the cameras within 25 m; GPS noise 2 m, compass 2 deg,
bearings 1 deg, range priors with 20 % noise as the geo net gives them). The map's
refine stage inputs are built as `geograph map` has them (DetectionTable, DetectionPlaces,
MapImages, fused starting positions = the mean of each tree's per-view positions), then:

* whole: mapping.refine.refine_map over the whole city (what one tile / no --tile-size
  does, and what rank 0 did alone before tiles were refined on the ranks);
* tiled: a plan with one rank per tile (distributed.plan_tiles), and for each tile what a
  rank does: rank 0's labels package for the tile's images (distributed._rank_labels),
  the tile refined over its own rows (distributed._refine_rank_tiles), its results
  pickled back and assembled (tiled_refine.assemble_tiles).

Prints the wall time of each, ms per camera (the tiled run per camera of the tile's core,
i.e. of the map), the largest tile's time, the bytes of the labels package and of the
results per tile (pickled, as gloo carries them), and how far the tiled objects and
cameras are from the whole map's and from the truth.

Run: python benchmarks/refine_tiles.py [--cameras 10000] [--tile-size 500] [--margin 100]
     [--no-whole]
OPENBLAS_NUM_THREADS defaults to 1 (see refine_scale.py).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see refine_scale.py

import argparse
import pickle
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from refine_scale import REACH_M, street_grid
from scipy.spatial import cKDTree

from geograph_cli.geometry import LocalFrame
from geograph_cli.geometry.adjustment import bearing_deg
from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.distributed import (
    _decode_results,
    _rank_labels,
    _refine_rank_tiles,
    plan_tiles,
)
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.merge import fuse_objects
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.refine import refine_map
from geograph_cli.mapping.tiled_refine import assemble_tiles, map_tiles, refine_options


def city(n_cameras: int, seed: int) -> dict:
    """The refine stage's inputs for the street grid (see the module notes)."""
    rng = np.random.default_rng(seed)
    cams, objs = street_grid(n_cameras, seed=seed)
    cams, objs = cams + 25.0, objs + 25.0  # off the tile grid's lines
    pairs = cKDTree(cams).query_ball_tree(cKDTree(objs), REACH_M)
    cam = np.repeat(np.arange(len(cams)), [len(p) for p in pairs])
    obj = np.concatenate([np.asarray(p, dtype=np.int64) for p in pairs])
    gps = cams + rng.normal(0.0, 2.0, cams.shape)
    head = rng.normal(0.0, 2.0, len(cams))
    bear = bearing_deg(cams[cam], objs[obj]) - head[cam] + rng.normal(0.0, 1.0, len(cam))
    rng_m = np.linalg.norm(objs[obj] - cams[cam], axis=1) * np.exp(rng.normal(0, 0.2, len(cam)))
    t = np.radians(bear)
    pos = gps[cam] + rng_m[:, None] * np.stack([np.sin(t), np.cos(t)], 1)
    start = np.zeros((len(objs), 2))
    np.add.at(start, obj, pos)
    start /= np.maximum(np.bincount(obj, minlength=len(objs)), 1)[:, None]
    order = np.argsort(cam, kind="stable")  # the map's rows: by image
    cam, obj, pos, bear = cam[order], obj[order], pos[order], bear[order]
    n, m = len(cam), len(cams)
    boxes = np.zeros((n, 4), np.float32)
    boxes[:, 2] = 10.0  # 10 px of a 360 px panorama: 10 deg, bearing sigma 0.1 x 10 = 1 deg
    table = DetectionTable(cam.astype(np.int64), boxes, boxes.copy(), np.ones(n, np.float32),
                           np.zeros(n, np.int64), np.zeros((n, 0), np.float16))
    frame = LocalFrame(34.15, -118.14)
    lat, lon = frame.to_geo(gps[:, 0], gps[:, 1])
    images = MapImages([f"c{i}" for i in range(m)], [Path(f"c{i}.jpg") for i in range(m)],
                       np.asarray(lat), np.asarray(lon), np.zeros(m), np.full(m, 2.5),
                       [{"kind": "panorama", "width": 360}] * m)
    return {"labels": obj.astype(np.int64), "start": start, "table": table, "truth": objs,
            "places": DetectionPlaces(pos, gps[cam], bear), "images": images, "frame": frame}


def pstats(x: np.ndarray) -> str:
    return f"median {np.median(x):.3f}, p99 {np.percentile(x, 99):.3f}, max {x.max():.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=10_000)
    ap.add_argument("--tile-size", type=float, default=500.0)
    ap.add_argument("--margin", type=float, default=100.0)
    ap.add_argument("--no-whole", action="store_true", help="skip the one-piece refinement")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    c = city(args.cameras, args.seed)
    images, table, places = c["images"], c["table"], c["places"]
    options = MapOptions(tile_size_m=args.tile_size, tile_margin_m=args.margin,
                         gps_sigma_m=2.0, heading_sigma_deg=2.0)
    settings = refine_options(options)  # what one process and the ranks refine with
    ok = np.ones(len(images), dtype=bool)
    tiles, cam_pos, margin = map_tiles(images, ok, c["frame"], options)
    print(f"{len(images)} cameras, {len(c['start'])} objects, {len(table)} observations; "
          f"{len(tiles)} tiles of {args.tile_size:g} m, margin {margin:g} m", file=sys.stderr)

    whole = None
    if not args.no_whole:
        t0 = time.perf_counter()
        whole = refine_map(c["labels"], c["start"], table, places, images, settings)
        dt = time.perf_counter() - t0
        print(f"whole: {dt:.1f} s, {1000 * dt / len(images):.2f} ms per camera")

    plan = plan_tiles(cam_pos, args.tile_size, margin, len(tiles))  # one tile per rank
    fused = SimpleNamespace(east=c["start"][:, 0], north=c["start"][:, 1])
    results, seconds, cams_read, label_bytes, result_bytes = [], [], [], [], []
    for rank in range(plan.world_size):
        mine = plan.images_of(rank)
        package = _rank_labels(table, c["labels"], fused, mine)
        label_bytes.append(len(pickle.dumps(package, protocol=4)))
        rows = np.flatnonzero(np.isin(table.image, mine))
        held = {"local": table.take(rows),
                "places": places.take(rows)}
        t0 = time.perf_counter()
        out = _refine_rank_tiles(package, held, images, c["frame"], ok, options, plan, rank)
        seconds.append(time.perf_counter() - t0)
        cams_read.append(len(mine))
        blob = pickle.dumps(out, protocol=4)
        result_bytes.append(len(blob))
        results += _decode_results(pickle.loads(blob), table, len(images))
    t0 = time.perf_counter()
    tiled = assemble_tiles(results, c["start"], places, len(images), 2.0)
    t_assemble = time.perf_counter() - t0
    # What rank 0 still does per detection after the tiles: the refit of every object
    # (mapping.run.refine_stage fuses the refined per-view places again).
    t0 = time.perf_counter()
    fuse_objects(c["labels"], tiled.det_pos, tiled.det_cam, tiled.det_bearing_deg,
                 table.score, table.label, table.image)
    t_fuse = time.perf_counter() - t0
    print(f"rank 0: assembling the tiles {t_assemble:.2f} s, refitting the objects "
          f"{t_fuse:.1f} s ({1000 * t_fuse / len(images):.2f} ms per camera)")
    total = float(np.sum(seconds))
    sec = np.array(seconds)
    print(f"tiled: {total:.1f} s over {len(tiles)} tiles, {1000 * total / len(images):.2f} ms "
          f"per camera of the map; per tile {sec.mean():.2f} s mean, {sec.max():.2f} s max; "
          f"{np.mean(cams_read):.0f} cameras read per tile (core + margin, x"
          f"{np.sum(cams_read) / len(images):.2f} of the map), "
          f"{1000 * total / np.sum(cams_read):.2f} ms per camera read")
    n_det = len(table) / len(tiles)
    read_det = len(table) * np.sum(cams_read) / len(images) / len(tiles)
    print(f"bytes per tile: labels to the rank {np.mean(label_bytes) / 1024:.1f} KiB "
          f"(max {max(label_bytes) / 1024:.1f}), results to rank 0 "
          f"{np.mean(result_bytes) / 1024:.1f} KiB (max {max(result_bytes) / 1024:.1f}); "
          f"{np.mean(label_bytes) / read_det:.1f} B per detection read, "
          f"{np.mean(result_bytes) / n_det:.1f} B per detection owned")

    def error(pos: np.ndarray) -> float:
        return float(np.hypot(*(pos - c["truth"]).T).mean())

    print(f"object error vs truth (m): start {error(c['start']):.3f}, tiled "
          f"{error(tiled.obj_pos):.3f}"
          + ("" if whole is None else f", whole {error(whole.obj_pos):.3f}"))
    if whole is not None:
        gap = np.hypot(*(tiled.obj_pos - whole.obj_pos).T)
        print(f"tiled - whole, objects (m): {pstats(gap)}")
        print("tiled - whole, cameras (m): "
              f"{pstats(np.hypot(*(tiled.camera_shift_m - whole.camera_shift_m).T))}")
        print(f"outlier flags that differ: {int((tiled.outlier != whole.outlier).sum())} of "
              f"{len(table)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
