"""The detector's per-view noise against the truth, and the floor it and the GPS set.

For each city of ``fresh_cities.py`` (cached detections, packaged model), every detection
whose box matches an annotated box of a labelled tree (IoU >= 0.5) is one view of that
tree. Against the city's truth (``truth/cameras.csv``, ``truth/objects.csv`` via the
prepared annotations):

- *bearing error*: the detection's bearing put on its camera's true heading and position,
  minus the true bearing to the tree (degrees; median |error|, robust sd = 1.4826 x MAD,
  and the sigma the refinement gives the view, by true range);
- *range ratio*: the per-view range (flat ground + geo net, as the map has it) over the true
  range;
- *bound*: the Bayesian Cramer-Rao bound of the refinement's model at the true cameras and
  trees (``geometry.adjustment.object_variance_bound``) for the trees seen in two or more
  images, with every view of the true association, a bearing sd and range sd given
  (``--bearing-sd``, ``--range-sd``; at or under the noise measured, it bounds every
  estimate from these views) and the city's own GPS and compass sigma (its ``geograph
  synth`` settings). "mean" is the mean error of an estimate whose error were that Gaussian.

Not a test; run:

    python benchmarks/pose_floor.py --work /tmp/fresh [--bearing-sd 1.0] [--range-sd 0.08]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from fresh_cities import CITIES
from map_oracles import detected_city, detection_trees, true_poses
from map_sweep import map_result
from refine_map import gaussian_mean_radial_m

from geograph_cli.geometry.adjustment import RefineSettings, object_variance_bound
from geograph_cli.mapping.refine import RefineOptions, bearing_sigmas_deg
from geograph_cli.model.reference import REFERENCE_MODEL

RANGE_BINS_M = (0.0, 10.0, 20.0, 30.0, 50.0)
# A box-width bearing sigma rule: a tenth of the box's angular width, at least
# 0.5 degrees, times 1 + range / 15 m.
BOX_RULE = RefineOptions(bearing_floor_deg=0.5, bearing_box_frac=0.1, bearing_range_m=15.0)


def synth_sigma(args: list[str], flag: str) -> float:
    """A city's GPS or compass noise from its geograph synth arguments (default 2)."""
    return float(args[args.index(flag) + 1]) if flag in args else 2.0


def robust_sd(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def city_views(work: Path, name: str, synth_args: list[str], model: Path) -> dict:
    """One city's views of labelled trees: bearing error (deg), the refinement's sigma
    (deg), range ratio, true range (m), and the bound's variances (K, 2) inputs."""
    slug = name.split()[0]
    loaded, inputs, images, chunks, dataset, truth = detected_city(work, name, synth_args,
                                                                   model)
    # The GPS fixes as read (no smoothing): the bound's priors are about them.
    result = map_result(loaded, inputs, images, chunks, {"smooth_track": False})
    trees = detection_trees(dataset, result.images, result.table)
    index = {int(i): k for k, i in enumerate(truth.instance_id)}
    rows = np.array([d for d in np.flatnonzero(trees >= 0) if int(trees[d]) in index], int)
    tree = np.array([index[int(trees[d])] for d in rows], int)
    image = result.table.image[rows]
    # One view per image and tree (a nested second box would count twice).
    _, first = np.unique(np.stack([image, tree], 1), axis=0, return_index=True)
    rows, tree, image = rows[first], tree[first], image[first]
    cam_true, heading_true = true_poses(work / slug, result.images, result.frame)
    east, north = result.frame.to_local(truth.lat, truth.lon)
    tree_pos = np.stack([east, north], 1)
    gps_e, gps_n = result.frame.to_local(result.images.lat, result.images.lon)
    gps = np.stack([gps_e, gps_n], 1)
    turn = (result.heading_shift_deg if result.heading_shift_deg is not None
            else np.zeros(len(gps)))
    compass_bearing = result.places.bearing_deg[rows] - turn[image]  # as measured
    heading_error = (heading_true - result.images.heading_deg + 180.0) % 360.0 - 180.0
    to_tree = tree_pos[tree] - cam_true[image]
    true_bearing = np.degrees(np.arctan2(to_tree[:, 0], to_tree[:, 1]))
    bearing_error = (compass_bearing + heading_error[image] - true_bearing + 180.0) % 360.0 \
        - 180.0
    every_range = np.linalg.norm(result.places.pos - result.places.cam, axis=1)
    view_range = every_range[rows]
    true_range = np.linalg.norm(to_tree, axis=1)
    sigma = bearing_sigmas_deg(result.table, result.images, every_range, RefineOptions())
    box_sigma = bearing_sigmas_deg(result.table, result.images, every_range, BOX_RULE)
    views = np.bincount(tree, minlength=len(truth))  # pairs are unique: images
    return {"bearing_error": bearing_error, "sigma": sigma[rows], "box_sigma": box_sigma[rows],
            "range_ratio":
            view_range / true_range, "true_range": true_range, "gps": gps, "image": image,
            "tree": tree, "bearing": compass_bearing, "view_range": view_range,
            "shift": cam_true - gps, "turn": heading_error, "tree_pos": tree_pos,
            "views": views, "difficult": truth.difficult,
            "gps_sigma": synth_sigma(synth_args, "--gps-noise"),
            "heading_sigma": synth_sigma(synth_args, "--heading-noise")}


def bound_of(v: dict, bearing_sd: float, range_sd: float) -> tuple[float, float, int]:
    """(RMS bound m, the bound's mean error m, trees) over the trees seen twice or more."""
    settings = RefineSettings(sigma_gps_m=v["gps_sigma"], sigma_heading_deg=v["heading_sigma"],
                              range_sigma_frac=range_sd)
    var = object_variance_bound(v["gps"], v["image"], v["tree"], v["bearing"],
                                np.full(len(v["image"]), bearing_sd), v["shift"], v["turn"],
                                v["tree_pos"], v["view_range"], settings)
    seen = (v["views"] >= 2) & ~v["difficult"] & np.isfinite(var).all(axis=1)
    return (float(np.sqrt(var[seen].sum(axis=1).mean())), gaussian_mean_radial_m(var[seen]),
            int(seen.sum()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for cities and caches")
    ap.add_argument("--model", type=Path, default=REFERENCE_MODEL)
    ap.add_argument("--bearing-sd", type=float, default=1.0,
                    help="the bound's bearing sd, degrees (at or under the measured)")
    ap.add_argument("--range-sd", type=float, default=0.08,
                    help="the bound's range sd, a fraction of the range")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("| city | views | bearing error: median abs / robust sd (°) | refinement's σ, "
          "median: default / box rule (°) | range ratio: median / robust sd "
          "| bound: RMS / mean (m), trees |")
    print("|---|---|---|---|---|---|")
    every: list[dict] = []
    bounds = []
    for name, synth_args in CITIES.items():
        v = city_views(args.work, name, synth_args, args.model)
        every.append(v)
        rms, mean, n = bound_of(v, args.bearing_sd, args.range_sd)
        bounds.append((v["gps_sigma"], rms, mean))
        e = v["bearing_error"]
        print(f"| {name} | {len(e)} | {np.median(np.abs(e)):.2f} / {robust_sd(e):.2f} | "
              f"{np.median(v['sigma']):.2f} / {np.median(v['box_sigma']):.2f} | "
              f"{np.median(v['range_ratio']):.3f} / "
              f"{robust_sd(v['range_ratio']):.3f} | {rms:.2f} / {mean:.2f}, {n} |", flush=True)
    b = np.array(bounds)
    at2 = b[:, 0] == 2.0
    print(f"\nbound (bearing sd {args.bearing_sd:g}°, range sd {args.range_sd:g}): mean error "
          f"{b[at2, 2].mean():.2f} m on the {int(at2.sum())} cities at GPS 2 m, "
          f"{b[:, 2].mean():.2f} m on all {len(b)}")
    print("\n| true range | views | bearing error: median abs / robust sd / median (°) | "
          "refinement's σ, median: default / box rule (°) | range ratio: median / robust sd |")
    print("|---|---|---|---|---|")
    e = np.concatenate([v["bearing_error"] for v in every])
    s = np.concatenate([v["sigma"] for v in every])
    s_box = np.concatenate([v["box_sigma"] for v in every])
    r = np.concatenate([v["range_ratio"] for v in every])
    t = np.concatenate([v["true_range"] for v in every])
    for lo, hi in zip(RANGE_BINS_M, (*RANGE_BINS_M[1:], np.inf), strict=True):
        sel = (t >= lo) & (t < hi)
        if sel.any():
            print(f"| {lo:g}–{hi:g} m | {int(sel.sum())} | {np.median(np.abs(e[sel])):.2f} / "
                  f"{robust_sd(e[sel]):.2f} / {np.median(e[sel]):+.2f} | "
                  f"{np.median(s[sel]):.2f} / {np.median(s_box[sel]):.2f} | "
                  f"{np.median(r[sel]):.3f} / "
                  f"{robust_sd(r[sel]):.3f} |")


if __name__ == "__main__":
    main()
