"""Scene grouping at city scale: 1,000,000 synthetic camera poses on a street grid.

Cameras sit along the streets of a square grid (100 m blocks) with a few metres of GPS
noise; half are panoramas heading along their street, half are perspective cameras with
random headings. The script times ``group_poses`` (sphere coordinates, k-d tree build,
neighbour queries, heading rule, dedupe) and reports the peak resident memory of the
process (``resource.getrusage`` ru_maxrss).

Run: python benchmarks/group_scale.py [--poses 1000000] [--radius 30] [--views 4]
Target: under 60 s and under 4 GB peak on a 2-core machine.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import numpy as np

from geograph_cli.data.grouping import group_poses
from geograph_cli.geometry import LocalFrame

BLOCK_M = 100.0
GPS_NOISE_M = 3.0


def street_grid_poses(n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    """n poses along a square street grid sized for ~10 m between cameras on a street.

    Returns (lat, lon, heading_deg, pinhole) arrays of shape (n,).
    """
    rng = np.random.default_rng(seed)
    street_length_m = 10.0 * n  # total street length at one camera per 10 m
    streets_per_axis = max(2, int(np.sqrt(street_length_m / (2.0 * BLOCK_M))))
    side_m = streets_per_axis * BLOCK_M
    along = rng.uniform(0.0, side_m, n)
    street = rng.integers(0, streets_per_axis + 1, n) * BLOCK_M
    east_west = rng.random(n) < 0.5
    east = np.where(east_west, along, street) + rng.normal(0.0, GPS_NOISE_M, n)
    north = np.where(east_west, street, along) + rng.normal(0.0, GPS_NOISE_M, n)
    pinhole = rng.random(n) < 0.5
    street_heading = np.where(east_west, 90.0, 0.0) + 180.0 * (rng.random(n) < 0.5)
    heading = np.where(pinhole, rng.uniform(0.0, 360.0, n), street_heading)
    frame = LocalFrame(34.1478, -118.1445)
    lat, lon = frame.to_geo(east - side_m / 2.0, north - side_m / 2.0)
    return lat, lon, heading, pinhole


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1e6 if sys.platform == "darwin" else peak * 1024 / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=1_000_000)
    parser.add_argument("--radius", type=float, default=30.0)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    t0 = time.perf_counter()
    lat, lon, heading, pinhole = street_grid_poses(args.poses, args.seed)
    t1 = time.perf_counter()
    rows = group_poses(lat, lon, heading, pinhole, radius_m=args.radius, views=args.views)
    t2 = time.perf_counter()
    sizes = (rows >= 0).sum(axis=1)
    counts = np.bincount(sizes, minlength=args.views + 1)[1:]
    print(f"poses: {args.poses:,}  radius: {args.radius:g} m  views: {args.views}")
    print(f"generate poses: {t1 - t0:.1f} s")
    print(f"group_poses: {t2 - t1:.1f} s  -> {rows.shape[0]:,} scenes "
          f"({args.poses - rows.shape[0]:,} duplicates dropped)")
    print("scenes by size: " + ", ".join(f"{k + 1}: {c:,}" for k, c in enumerate(counts)))
    print(f"peak memory (ru_maxrss): {peak_rss_mb():,.0f} MB")


if __name__ == "__main__":
    main()
