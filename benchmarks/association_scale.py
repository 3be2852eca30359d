"""Window association + global clustering + fusion at city scale, without a detector.

A street grid (100 m blocks) with a camera every 10 m and trees along both kerbs every
8 m. Each camera "detects" the trees within 25 m with probability 0.85 and adds a false
detection now and then; a detection's per-view position is its tree's true position seen
from the camera's noisy GPS (σ 2 m per axis, shared by the camera's detections) with a
10 % range error. The GNN is replaced by a fixed scorer (p = exp(-d² / 2·(3 m)²) of the
two per-view positions), so the figures are the association's own cost: windows, edge
aggregation, sparse cannot-link clustering, fusion, the join of split objects
(``geograph map --join-radius``, mapping.merge.join_and_refit) and evidence scores, tile by tile.

Each size runs in a fresh process (its own peak RSS), after a 1,000-camera city in that
process: the ratio of the two times per camera is measured at one moment, where the
machine's speed drifts between runs.

Run: python benchmarks/association_scale.py [--cameras 1000 10000 100000] [--tile 500]
Target: 100,000 cameras in < 10 min and < 4 GB, time per camera flat (±30 %).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import time

import numpy as np

BLOCK_M = 100.0
CAMERA_SPACING_M = 10.0
TREE_SPACING_M = 8.0
KERB_M = 8.0
SEE_M = 25.0


def street_city(cameras: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Cameras, trees and detections of a street grid with about `cameras` cameras."""
    rng = np.random.default_rng(seed)
    streets = max(2, int(np.sqrt(cameras * CAMERA_SPACING_M / (2.0 * BLOCK_M))))
    side = streets * BLOCK_M
    per_street = int(side / CAMERA_SPACING_M)
    cams, trees = [], []
    for s in range(streets + 1):
        along = np.arange(per_street) * CAMERA_SPACING_M + 5.0
        y = np.full(per_street, s * BLOCK_M)
        cams += [np.stack([along, y], 1), np.stack([y, along], 1)]
        t_along = np.arange(0.0, side, TREE_SPACING_M) + 2.0
        for kerb in (-KERB_M, KERB_M):
            ty = np.full(len(t_along), s * BLOCK_M + kerb)
            trees += [np.stack([t_along, ty], 1), np.stack([ty, t_along], 1)]
    cam = np.concatenate(cams)[:cameras]
    tree = np.concatenate(trees)
    gps = cam + rng.normal(0.0, 2.0, cam.shape)
    from scipy.spatial import cKDTree

    seen = cKDTree(tree).query_ball_point(cam, SEE_M)
    det_image, det_pos, det_tree = [], [], []
    for c, near in enumerate(seen):
        near = np.asarray(near, dtype=np.int64)
        near = near[rng.random(len(near)) < 0.85]
        d = tree[near] - cam[c]
        pos = gps[c] + d * (1.0 + rng.normal(0.0, 0.1, (len(near), 1)))
        if rng.random() < 0.3:  # a false detection
            pos = np.vstack([pos, gps[c] + rng.uniform(-SEE_M, SEE_M, (1, 2))])
            near = np.append(near, -1)
        det_image.append(np.full(len(near), c))
        det_pos.append(pos)
        det_tree.append(near)
    det_image = np.concatenate(det_image)
    return {"cam_gps": gps, "det_image": det_image, "det_pos": np.concatenate(det_pos),
            "det_tree": np.concatenate(det_tree),
            "det_score": np.where(np.concatenate(det_tree) >= 0, 0.8, 0.4)}


def distance_scorer(det_pos: np.ndarray, sigma_m: float = 3.0):  # type: ignore[no-untyped-def]
    """Fixed stand-in for the GNN: same-object probability from per-view positions."""
    def score(windows: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for w in windows:
            p = det_pos[w]
            d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
            out.append(np.exp(-d2 / (2.0 * sigma_m ** 2)))
        return out
    return score


def timed_pipeline(city: dict[str, np.ndarray], tile_m: float) -> dict[str, float]:
    """Association, fusion, join and evidence scores of one city: seconds per step and
    the map's counts."""
    from geograph_cli.mapping.evidence import (
        evidence_score,
        expected_views,
        ray_residuals_m,
        visible_range_m,
    )
    from geograph_cli.mapping.global_association import (
        CameraSet,
        WindowOptions,
        associate_map,
        labels_from_objects,
    )
    from geograph_cli.mapping.merge import JOIN_RADIUS_M, fuse_objects, join_and_refit

    t0 = time.perf_counter()
    n_cam = len(city["cam_gps"])
    cams = CameraSet(city["cam_gps"], np.zeros(n_cam), np.zeros(n_cam, bool))
    objects = associate_map(cams, city["det_image"], city["det_score"], city["det_pos"],
                            distance_scorer(city["det_pos"]),
                            options=WindowOptions(tile_size_m=tile_m))
    t1 = time.perf_counter()
    labels = labels_from_objects(objects, len(city["det_image"]))
    cam = city["cam_gps"][city["det_image"]]
    d = city["det_pos"] - cam
    bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    fused = fuse_objects(labels, city["det_pos"], cam, bearing, city["det_score"],
                         np.zeros(len(labels), np.int64), city["det_image"])
    t2 = time.perf_counter()
    n_before = len(fused.east)
    joined = join_and_refit(labels, fused, city["det_pos"], cam, bearing, city["det_score"],
                            np.zeros(len(labels), np.int64), city["det_image"],
                            JOIN_RADIUS_M)
    labels, fused = joined.labels, joined.fused
    t_join = time.perf_counter()
    pos = np.stack([fused.east, fused.north], 1)
    rng_m = visible_range_m(labels, city["det_image"], cam, pos)
    expected = expected_views(pos, cams.pos, cams.heading_deg, np.full(n_cam, 360.0), rng_m)
    score = evidence_score(fused.score, fused.n_views, expected,
                           ray_residuals_m(labels, cam, bearing, pos))
    t3 = time.perf_counter()
    true = city["det_tree"]
    return {"cameras": n_cam, "detections": len(labels), "objects": len(fused.east),
            "objects_2views": int((fused.n_views >= 2).sum()),
            "trees_seen": len(np.unique(true[true >= 0])),
            "associate_s": t1 - t0, "fuse_s": t2 - t1, "join_s": t_join - t2,
            "joined": n_before - len(fused.east), "score_s": t3 - t_join,
            "mean_score": float(score.mean()) if len(score) else 0.0}


def run(cameras: int, tile_m: float, queue: mp.Queue) -> None:
    # A 1,000-camera city first, in the same process just before: the machine's speed
    # drifts by tens of per cent over minutes, and the ratio of the two per-camera times
    # is what "flat" means, measured at one moment.
    timed_pipeline(street_city(200), tile_m)  # warm-up: first calls, lazy imports
    reference = timed_pipeline(street_city(1000), tile_m)
    result = timed_pipeline(street_city(cameras), tile_m)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result["reference_ms"] = 1000 * _total_s(reference) / reference["cameras"]
    result["peak_mb"] = peak / 1e6 if sys.platform == "darwin" else peak * 1024 / 1e6
    queue.put(result)


def _total_s(r: dict[str, float]) -> float:
    return r["associate_s"] + r["fuse_s"] + r["join_s"] + r["score_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--tile", type=float, default=500.0, help="tile side, metres")
    args = parser.parse_args()
    print("| cameras | detections | objects (≥2 views) | joined | trees seen | associate s "
          "| fuse s | join s | score s | total s | ms per camera | 1,000 just before, ms "
          "per camera | ratio | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.cameras:
        queue: mp.Queue = mp.Queue()
        proc = mp.Process(target=run, args=(n, args.tile, queue))  # fresh process: own RSS
        proc.start()
        r = queue.get()
        proc.join()
        total = _total_s(r)
        per_camera = 1000 * total / r["cameras"]
        print(f"| {r['cameras']:,} | {r['detections']:,} | {r['objects']:,} "
              f"({r['objects_2views']:,}) | {r['joined']:,} | {r['trees_seen']:,} "
              f"| {r['associate_s']:.1f} | {r['fuse_s']:.1f} | {r['join_s']:.1f} "
              f"| {r['score_s']:.1f} | {total:.1f} | {per_camera:.2f} "
              f"| {r['reference_ms']:.2f} | {per_camera / r['reference_ms']:.2f} "
              f"| {r['peak_mb']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
