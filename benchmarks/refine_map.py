"""Refinement's own floor on a map: exact detections, exact association, noisy poses.

A synthetic city from ``geograph synth`` with GPS and compass noise; every annotated box
is a detection (no detector), the annotations' instance ids are the association (no GNN),
each box is placed on flat ground from its camera's noisy pose (geometry.box_ground_point:
half a pixel above the box's lower edge). The script then runs the map's fusion, and the
refinement stage (mapping.refine) on top, and prints the error of the objects (mean,
median, p90 against the true positions), of the cameras (position before / after against
truth/cameras.csv) and of the headings, for each noise level and range prior sigma.

"gauge" is what no refinement on bearings can remove: each connected block of cameras
(a street whose cameras share objects) is held in place by its GPS alone, so the mean GPS
error of its cameras stays in all of it; the column is that error's length, averaged over
the objects seen twice.

"bound" is the Bayesian Cramer-Rao bound on the RMS radial error of the objects seen
twice: the refinement's model (geometry.adjustment.object_variance_bound) evaluated at the
true cameras and objects, priors included. With sigmas no larger than the observations'
true noise (``--bearing-sigma`` a constant in degrees, ``--range-sigma``,
``--true-priors`` for the city's GPS and compass sigma) no estimate from these
observations and priors can have a smaller RMS error (the model is nearly linear at
street scale); the RMS error the refinement reaches sits beside it, and the bound's mean
is the mean error of an estimate whose error were that Gaussian. Without
``--true-priors`` the refinement takes the map's 2 m / 2 degrees whatever the city's noise,
and so does the bound.

Run: python benchmarks/refine_map.py [--cameras 96] [--noise 2,2 5,5] [--seed 21]
         [--range-sigma 0.3 0.1] [--street-cameras 24 48 96] [--bearing-sigma 0.3]
         [--true-priors]
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def synth(root: Path, cameras: int, gps: float, heading: float, seed: int,
          street_cameras: int = 24) -> Path:
    """A prepared synthetic city (no distractors, one split) under root/data."""
    for args in (["synth", str(root / "world"), "--cameras", str(cameras), "--width", "1024",
                  "--height", "512", "--seed", str(seed), "--gps-noise", str(gps),
                  "--heading-noise", str(heading), "--distractors", "0", "--val-fraction",
                  "0", "--test-fraction", "0", "--street-cameras", str(street_cameras)],
                 ["prepare", str(root / "world"), "--out", str(root / "data")]):
        subprocess.run([sys.executable, "-m", "geograph_cli", *args], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return root / "data"


def block_gauge_m(image: np.ndarray, labels: np.ndarray, gps_error: np.ndarray,
                  objects: np.ndarray) -> tuple[np.ndarray, int]:
    """The length (len(objects),) m of the mean GPS error (M, 2) m of the cameras in the
    block (connected over shared objects) that sees each of ``objects`` (object indices),
    and the number of blocks."""
    n_img, n_obj = len(gps_error), int(labels.max()) + 1
    graph = coo_matrix((np.ones(len(image)), (image, n_img + labels)),
                       shape=(n_img + n_obj, n_img + n_obj))
    _, block = connected_components(graph, directed=False)
    cams = np.unique(image)
    mean = {b: gps_error[cams[block[cams] == b]].mean(axis=0) for b in np.unique(block[cams])}
    return np.array([np.linalg.norm(mean[block[n_img + k]]) for k in objects]), len(mean)


def gaussian_mean_radial_m(variance: np.ndarray, draws: int = 4000) -> float:
    """Mean over objects of E|e| (m) for e ~ N(0, diag(variance[k])), variance (K, 2) m^2:
    the mean error of an estimate whose error is the bound's Gaussian (seeded draws)."""
    z = np.random.default_rng(0).standard_normal((draws, 2))
    sd = np.sqrt(variance)
    return float(np.mean([np.hypot(z[:, 0] * a, z[:, 1] * b).mean() for a, b in sd]))


def refine_options(range_sigma: float, bearing_sigma: float | None,
                   priors: tuple[float, float] | None):  # noqa: ANN201
    """The map's RefineOptions with the range prior sigma; bearing_sigma (degrees) a constant
    bearing sigma instead of the box-width rule; priors (GPS m, compass degrees) for 2 / 2."""
    from geograph_cli.mapping.refine import RefineOptions

    options = RefineOptions(range_sigma_frac=range_sigma)
    if bearing_sigma is not None:
        options = replace(options, bearing_floor_deg=bearing_sigma, bearing_box_frac=0.0,
                          bearing_range_m=float("inf"))
    if priors is not None:
        options = replace(options, sigma_gps_m=priors[0], sigma_heading_deg=priors[1])
    return options


def run(data: Path, range_sigma: float, bearing_sigma: float | None = None,
        priors: tuple[float, float] | None = None) -> dict[str, float]:
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.geometry import LocalFrame, camera_from_dict
    from geograph_cli.geometry.adjustment import RefineSettings, object_variance_bound
    from geograph_cli.geometry.projection import box_ground_point, pixel_to_local
    from geograph_cli.mapping.detect import DetectionTable, MapImages
    from geograph_cli.mapping.localize import DetectionPlaces
    from geograph_cli.mapping.merge import fuse_objects
    from geograph_cli.mapping.refine import bearing_sigmas_deg, refine_map

    ds = PreparedDataset.open(data)
    cams = sorted(ds.cameras.values(), key=lambda c: c.image_id)
    images = MapImages.from_records(cams, [ds.image_path(c.image_id) for c in cams],
                                    (cams[0].height, cams[0].width))
    frame = LocalFrame.around(images.lat, images.lon)
    rows = [(k, a) for k, c in enumerate(cams) for a in ds.annotations[c.image_id]
            if a.instance_id >= 0 and np.isfinite(a.obj_lat)]
    boxes = np.array([a.box for _, a in rows], np.float32)
    image = np.array([k for k, _ in rows])
    ids, labels = np.unique([a.instance_id for _, a in rows], return_inverse=True)
    table = DetectionTable(image, boxes, boxes.copy(), np.ones(len(rows), np.float32),
                           np.zeros(len(rows), np.int64), np.zeros((len(rows), 1), np.float16))
    ce, cn = frame.to_local(images.lat, images.lon)
    pos, bearing = np.zeros((len(rows), 2)), np.zeros(len(rows))
    x, y = box_ground_point(boxes)
    for n, (k, _) in enumerate(rows):
        e, no, az, _ = pixel_to_local(camera_from_dict(cams[k].camera), cams[k].heading_deg,
                                      x[n], y[n], cams[k].height_m)
        pos[n] = (ce[k] + e, cn[k] + no) if np.isfinite(e) else (ce[k], cn[k])
        bearing[n] = az
    places = DetectionPlaces(pos, np.stack([ce[image], cn[image]], 1), bearing)
    truth = {a.instance_id: frame.to_local(a.obj_lat, a.obj_lon) for _, a in rows}
    true_pos = np.array([truth[i] for i in ids])
    fused = fuse_objects(labels, places.pos, places.cam, places.bearing_deg, table.score,
                         table.label, table.image)
    before = np.hypot(fused.east - true_pos[:, 0], fused.north - true_pos[:, 1])
    t0 = time.perf_counter()
    refined = refine_map(labels, np.stack([fused.east, fused.north], 1), table, places, images,
                         refine_options(range_sigma, bearing_sigma, priors))
    seconds = time.perf_counter() - t0
    after = np.linalg.norm(refined.obj_pos - true_pos, axis=1)
    with (data.parent / "world" / "truth" / "cameras.csv").open() as fh:
        true_cam = {r["image_id"]: r for r in csv.DictReader(fh)}
    te, tn = frame.to_local(np.array([float(true_cam[c.image_id]["lat"]) for c in cams]),
                            np.array([float(true_cam[c.image_id]["lon"]) for c in cams]))
    th = np.array([float(true_cam[c.image_id]["heading_deg"]) for c in cams])
    options = refine_options(range_sigma, bearing_sigma, priors)
    view_range = np.linalg.norm(pos - places.cam, axis=1)
    variance = object_variance_bound(
        np.stack([ce, cn], 1), image, labels, bearing,
        bearing_sigmas_deg(table, images, view_range, options), np.stack([te - ce, tn - cn], 1),
        (th - images.heading_deg + 180.0) % 360.0 - 180.0, true_pos, view_range,
        RefineSettings(sigma_gps_m=options.sigma_gps_m,
                       sigma_heading_deg=options.sigma_heading_deg,
                       range_sigma_frac=options.range_sigma_frac))
    seen = np.unique(image)
    cam_before = np.hypot(ce - te, cn - tn)[seen]
    cam_after = np.hypot(ce + refined.camera_shift_m[:, 0] - te,
                         cn + refined.camera_shift_m[:, 1] - tn)[seen]
    head_before = np.abs((images.heading_deg - th + 180) % 360 - 180)[seen]
    head_after = np.abs((images.heading_deg + refined.heading_shift_deg - th + 180) % 360
                        - 180)[seen]
    multi = np.bincount(labels, minlength=len(ids))
    views = np.array([len(np.unique(image[labels == k])) for k in range(len(ids))])
    two = (views >= 2) & (multi > 0)
    # Objects seen twice only: a block is cameras linked by objects two of them see.
    shared = two[labels]
    gauge, blocks = block_gauge_m(image[shared], labels[shared],
                                  np.stack([ce - te, cn - tn], 1), np.flatnonzero(two))
    return {"objects": len(ids), "seen_twice": int(two.sum()), "gauge": gauge,
            "blocks": blocks,
            "obj_before": before[two], "obj_after": after[two],
            "bound_rms": float(np.sqrt(np.mean(variance[two].sum(axis=1)))),
            "bound_mean": gaussian_mean_radial_m(variance[two]),
            "after_rms": float(np.sqrt(np.mean(after[two] ** 2))),
            "cam_before": cam_before, "cam_after": cam_after,
            "head_before": head_before, "head_after": head_after, "seconds": seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=96)
    ap.add_argument("--noise", nargs="+", default=["2,2", "5,5"],
                    help="GPS sigma (m), heading sigma (deg) pairs")
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--street-cameras", type=int, nargs="+", default=[24],
                    help="cameras per street (geograph synth --street-cameras): a street is "
                         "one block, held by its own GPS")
    ap.add_argument("--range-sigma", type=float, nargs="+", default=[0.3],
                    help="range prior sigmas, fractions of the range (0.3: the map's)")
    ap.add_argument("--bearing-sigma", type=float,
                    help="a constant bearing sigma (degrees) instead of the map's box-width rule")
    ap.add_argument("--true-priors", action="store_true",
                    help="GPS and compass priors at the city's noise (default: the map's 2 / 2)")
    args = ap.parse_args()
    print("| GPS / heading σ | cameras per street | range σ | objects (≥2 views) "
          "| object error before → after: mean / median / p90 (m) "
          "| RMS after / bound, bound's mean (m) "
          "| blocks | gauge (m) "
          "| camera error before → after: mean / p90 (m) "
          "| heading error before → after: mean / p90 (°) | refine s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")

    def f(a: np.ndarray) -> str:
        return f"{a.mean():.2f} / {np.median(a):.2f} / {np.quantile(a, 0.9):.2f}"

    def g(a: np.ndarray) -> str:
        return f"{a.mean():.2f} / {np.quantile(a, 0.9):.2f}"

    for pair in args.noise:
        gps, heading = (float(v) for v in pair.split(","))
        for street in args.street_cameras:
            with tempfile.TemporaryDirectory() as tmp:
                data = synth(Path(tmp), args.cameras, gps, heading, args.seed, street)
                for range_sigma in args.range_sigma:
                    r = run(data, range_sigma, args.bearing_sigma,
                            (gps, heading) if args.true_priors else None)
                    print(f"| {gps:g} m / {heading:g}° | {street} | {range_sigma:g} "
                          f"| {r['objects']} "
                          f"({r['seen_twice']}) | {f(r['obj_before'])} → {f(r['obj_after'])} "
                          f"| {r['after_rms']:.2f} / {r['bound_rms']:.2f}, "
                          f"{r['bound_mean']:.2f} | {r['blocks']} "
                          f"| {r['gauge'].mean():.2f} | {g(r['cam_before'])} → "
                          f"{g(r['cam_after'])} | {g(r['head_before'])} → "
                          f"{g(r['head_after'])} | {r['seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
