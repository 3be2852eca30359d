"""Joint camera/object refinement at city scale, on synthetic bearing observations.

Cameras sit every 10 m along the streets of a square grid (100 m blocks); objects along
both kerbs (7 m either side of the centre line, ~5 per camera). Each object is seen by
every camera within 25 m. GPS positions carry Gaussian noise (sigma per axis), headings
too (a camera's heading error adds to all its bearings), bearings 1 degree of noise on top;
optionally a fraction of observations get a gross error (+-30 degrees). The initial objects
are least-squares ray intersections from the GPS poses (what the map has without
refinement). The script times ``refine_cameras`` and prints the peak RSS of the process
(ru_maxrss), camera position and heading errors before/after (mean, p90) and object errors
before/after (mean, p90).

Run: python benchmarks/refine_scale.py [--cameras 10000] [--gps-noise 2] [--heading-noise 2]
     [--bearing-noise 1] [--outliers 0] [--ranges] [--no-second-solve]
Target: under 60 s on a 2-core machine for 10,000 cameras / ~50,000 objects. The wall time
depends on what else runs on the machine; the CPU time of the process is printed beside it.
OPENBLAS_NUM_THREADS defaults to 1 here: on a loaded 2-core machine OpenBLAS threads
spinning in the level-1 calls of LSMR made a 1,000-camera run 6x slower.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see the docstring

import argparse
import resource
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.geometry.adjustment import RefineSettings, bearing_deg, refine_cameras

BLOCK_M = 100.0
CAMERA_SPACING_M = 10.0
KERB_M = 7.0
REACH_M = 25.0


def street_grid(n_cameras: int, objects_per_camera: float = 5.0,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """True cameras (C, 2) and objects (K, 2) m on a square grid sized for ~n_cameras."""
    rng = np.random.default_rng(seed)
    per_street_block = BLOCK_M / CAMERA_SPACING_M
    m = max(1, int(round((-1 + np.sqrt(1 + 4 * n_cameras / (2 * per_street_block))) / 2)))
    side = m * BLOCK_M
    along = np.arange(CAMERA_SPACING_M / 2, side, CAMERA_SPACING_M)
    lines = np.arange(m + 1) * BLOCK_M
    ew = np.stack(np.meshgrid(along, lines), -1).reshape(-1, 2)
    cams = np.concatenate([ew, ew[:, ::-1]])
    obj_spacing = 2 * CAMERA_SPACING_M / objects_per_camera
    o_along = np.arange(obj_spacing / 2, side, obj_spacing)
    kerb = np.concatenate([lines - KERB_M, lines + KERB_M])
    o_ew = np.stack(np.meshgrid(o_along, kerb), -1).reshape(-1, 2)
    objs = np.concatenate([o_ew, o_ew[:, ::-1]])
    objs = objs + rng.uniform(-1.0, 1.0, objs.shape)
    return cams, objs


def ls_intersection(origins: np.ndarray, az_deg: np.ndarray, index: np.ndarray,
                    n: int) -> np.ndarray:
    """Unweighted least-squares intersection of rays grouped by index, (n, 2) m."""
    t = np.radians(az_deg)
    u = np.stack([np.sin(t), np.cos(t)], 1)
    p = np.eye(2)[None] - u[:, :, None] * u[:, None, :]
    a = np.zeros((n, 2, 2))
    b = np.zeros((n, 2))
    np.add.at(a, index, p)
    np.add.at(b, index, np.einsum("nij,nj->ni", p, origins))
    a += 1e-9 * np.eye(2)[None]
    return np.linalg.solve(a, b[:, :, None])[:, :, 0]


def stats(err: np.ndarray) -> str:
    return f"mean {np.mean(err):.2f}, p90 {np.percentile(err, 90):.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=10_000)
    ap.add_argument("--gps-noise", type=float, default=2.0)
    ap.add_argument("--heading-noise", type=float, default=2.0)
    ap.add_argument("--bearing-noise", type=float, default=1.0)
    ap.add_argument("--outliers", type=float, default=0.0, help="fraction with a 30 deg error")
    ap.add_argument("--ranges", action="store_true", help="add range priors (20%% noise)")
    ap.add_argument("--no-second-solve", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)

    cams, objs = street_grid(args.cameras, seed=args.seed)
    pairs = cKDTree(cams).query_ball_tree(cKDTree(objs), REACH_M)
    cam_i = np.repeat(np.arange(len(cams)), [len(p) for p in pairs])
    obj_i = np.concatenate([np.asarray(p, dtype=np.int64) for p in pairs])
    n_obs = len(cam_i)
    gps = cams + rng.normal(0.0, args.gps_noise, cams.shape)
    head = rng.normal(0.0, args.heading_noise, len(cams))
    bear = bearing_deg(cams[cam_i], objs[obj_i]) - head[cam_i]
    bear = bear + rng.normal(0.0, args.bearing_noise, n_obs)
    bad = rng.random(n_obs) < args.outliers
    bear[bad] += rng.choice([-30.0, 30.0], int(bad.sum()))
    rng_m = None
    if args.ranges:
        true_r = np.linalg.norm(objs[obj_i] - cams[cam_i], axis=1)
        rng_m = true_r * np.exp(rng.normal(0.0, 0.2, n_obs))
    init = ls_intersection(gps[cam_i], bear, obj_i, len(objs))
    sigma = np.full(n_obs, max(args.bearing_noise, 0.5))
    settings = RefineSettings(sigma_gps_m=args.gps_noise, sigma_heading_deg=args.heading_noise,
                              second_solve=not args.no_second_solve)
    print(f"{len(cams)} cameras, {len(objs)} objects, {n_obs} observations "
          f"({int(bad.sum())} outliers); GPS sigma {args.gps_noise} m, heading "
          f"{args.heading_noise} deg, bearing {args.bearing_noise} deg"
          f"{', range priors' if args.ranges else ''}", file=sys.stderr)

    t0, c0 = time.perf_counter(), time.process_time()
    res = refine_cameras(gps, cam_i, obj_i, bear, sigma, init, rng_m, settings)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    cam_before = np.linalg.norm(gps - cams, axis=1)
    cam_after = np.linalg.norm(res.camera_positions - cams, axis=1)
    h_after = np.abs(res.heading_shift_deg - head)
    obj_before = np.linalg.norm(init - objs, axis=1)
    obj_after = np.linalg.norm(res.object_positions - objs, axis=1)
    # Common translation: fixed by the priors only (the mean GPS error stays in).
    common = np.mean(res.camera_positions - cams, axis=0)
    flagged = res.outlier
    print(f"refine: {dt:.1f} s wall ({cpu:.1f} s CPU), peak RSS {rss:.0f} MB, "
          f"{res.n_blocks} block(s), {res.n_evaluations} evaluations, "
          f"{int(res.camera_constrained.sum())} cameras constrained, "
          f"{res.n_moved_beyond_4sigma} moved > 4 sigma")
    print(f"camera position error (m): before {stats(cam_before)}; after {stats(cam_after)}")
    print(f"heading error (deg):       before {stats(np.abs(head))}; after {stats(h_after)}")
    print(f"object error (m):          before {stats(obj_before)}; after {stats(obj_after)}")
    print(f"common camera shift left (m): {np.hypot(*common):.3f}; outliers flagged "
          f"{int(flagged.sum())} (true {int(bad.sum())}, caught {int((flagged & bad).sum())})")
    unc = res.uncertainty_m[np.isfinite(res.uncertainty_m)]
    print(f"object uncertainty_m: median {np.median(unc):.2f}; median error/uncertainty "
          f"{np.median(obj_after[np.isfinite(res.uncertainty_m)] / unc):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
