"""How far the Regent Street bearings can go: triangulation with the association known.

`geograph triangulate` must find which rays see the same light. This script gives it the
answer instead, taken from the truth: each ray belongs to the true light it points at best
(the smallest angle between the ray and the direction to the light, among lights in front
of the camera within --max-range; none where that angle exceeds --max-miss degrees). Each
light's rays are then placed as `triangulate` places them: least-squares triangulation
(geometry.triangulate_rays) where two or more cameras see it, else the ray's depth (times
--depth-scale) along its bearing, and the map is scored as `triangulate --truth` scores
(metrics.geo.map_metrics). The association is perfect by construction (it even uses the
lights' true positions to choose), so the figure is an upper bound of what any
association gets from these bearings and depths, not a method.

Run: python benchmarks/regent_oracle.py [--data "../shared/realdata/streetview_objectmapping/
         Sample dataset/Traffic lights 50"] [--max-miss 10] [--max-range 40]
         [--depth-scale 1.56]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from geograph_cli.bearings.readers import read_bearings_csv, read_points_csv
from geograph_cli.geometry import LocalFrame, triangulate_rays
from geograph_cli.metrics.geo import map_metrics

DATA = (Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
        / "streetview_objectmapping" / "Sample dataset" / "Traffic lights 50")


def oracle_assignment(cam: np.ndarray, bearing_deg: np.ndarray, lights: np.ndarray,
                      max_miss_deg: float, max_range_m: float) -> np.ndarray:
    """(N,) the true light each ray (camera (N, 2) m, bearing (N,) deg) points at best,
    -1 where no light in front within max_range_m lies within max_miss_deg of it."""
    d = lights[None, :, :] - cam[:, None, :]  # (N, L, 2)
    dist = np.linalg.norm(d, axis=2)
    toward = np.degrees(np.arctan2(d[..., 0], d[..., 1]))
    miss = np.abs((toward - bearing_deg[:, None] + 180.0) % 360.0 - 180.0)
    miss[dist > max_range_m] = np.inf
    best = np.argmin(miss, axis=1)
    return np.where(miss[np.arange(len(cam)), best] <= max_miss_deg, best, -1)


def oracle_map(cam: np.ndarray, bearing_deg: np.ndarray, depth_m: np.ndarray,
               owner: np.ndarray, bearing_sigma_deg: float = 1.5) -> np.ndarray:
    """(K, 2) m one position per light with rays: triangulated from two or more camera
    places, else the mean of its rays' depth points."""
    out = []
    for k in np.unique(owner[owner >= 0]):
        rows = np.flatnonzero(owner == k)
        places = np.unique(np.round(cam[rows], 2), axis=0)
        if len(places) >= 2:
            t = triangulate_rays(cam[rows], bearing_deg[rows], bearing_sigma_deg)
            if t.ok:
                out.append((t.east, t.north))
                continue
        a = np.radians(bearing_deg[rows])
        ends = cam[rows] + depth_m[rows, None] * np.stack([np.sin(a), np.cos(a)], axis=1)
        out.append(tuple(ends.mean(axis=0)))
    return np.array(out, dtype=float).reshape(-1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--max-miss", type=float, nargs="+", default=[5.0, 10.0, 15.0])
    ap.add_argument("--max-range", type=float, default=40.0)
    ap.add_argument("--depth-scale", type=float, default=1.56)
    args = ap.parse_args()
    obs = read_bearings_csv(args.data / "detection_input.csv")
    truth = read_points_csv(args.data / "ground_truth.csv")
    frame = LocalFrame.around(obs.lat, obs.lon)
    cam = np.stack(frame.to_local(obs.lat, obs.lon), axis=1)
    lights = np.stack(frame.to_local(truth.lat, truth.lon), axis=1)
    depth = obs.depth * args.depth_scale
    print(f"{len(obs.lat)} rays, {len(np.unique(np.round(cam, 2), axis=0))} camera places, "
          f"{len(lights)} true lights")
    print("| max miss (deg) | rays given a light | lights with rays | P/R/F1 @2 m | @4 m "
          "| @8 m | mean error m |")
    print("|---|---|---|---|---|---|---|")
    for miss in args.max_miss:
        owner = oracle_assignment(cam, obs.bearing_deg, lights, miss, args.max_range)
        pos = oracle_map(cam, obs.bearing_deg, depth, owner)
        lat, lon = frame.to_geo(pos[:, 0], pos[:, 1])
        m = map_metrics(np.atleast_1d(lat), np.atleast_1d(lon), np.ones(len(pos)),
                        truth.lat, truth.lon, truth.difficult)
        by = {t.max_dist_m: t for t in m.thresholds}
        prf = " | ".join(f"{by[d].precision:.2f}/{by[d].recall:.2f}/{by[d].f1:.2f}"
                         for d in (2.0, 4.0, 8.0))
        print(f"| {miss:g} | {int((owner >= 0).sum())} | {len(pos)} | {prf} "
              f"| {m.error.mean_m:.2f} |")


if __name__ == "__main__":
    main()
