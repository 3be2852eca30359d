"""Map accuracy on fresh synthetic cities: the same model, several option sets, a row each.

The product is judged on cities it has never seen, so defaults are compared here on a
set of cities made by ``geograph synth`` with other seeds and settings than the training
city (the reference model learnt on seed 13's). Each city is made and prepared once under
--work (with the CLI, as a user would), detected once (cached), then mapped per variant
from the same detections (map_sweep.py) and scored like ``geograph eval --haversine`` over
all its images. Means are printed over the first six cities (the original set) and over
all eleven. Not a test; run:

    python benchmarks/fresh_cities.py --work /tmp/fresh \\
        --variants '{"defaults": {}, "one round, 0.5": {"association_rounds": 1, "edge_thr": 0.5}}'

A variant is a JSON object of MapOptions fields. `--set noisy` maps four cities at GPS
4-5 m / 4-5 degrees instead (for `--register`), `--set noisy2` four more at 4-6 m and
`--set check` eight at 1.5-3 m (made to check registration following --gps-sigma and the
refinement's GPS warning on cities none of it was chosen on).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from map_sweep import detect_once, map_variant, score_objects
from provenance import commit, machine

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import read_ignore_positions, truth_objects, with_ignored
from geograph_cli.mapping.detect import MapImages
from geograph_cli.model.reference import REFERENCE_MODEL

# name -> `geograph synth` arguments. The first four tuned the defaults of this session;
# the last two were held out (made after the defaults were chosen).
CITIES = {
    "s7": ["--cameras", "48", "--width", "1024", "--height", "512", "--seed", "7",
           "--max-range", "40"],
    "s21": ["--cameras", "48", "--width", "1024", "--height", "512", "--seed", "21",
            "--max-range", "40"],
    "s33 (gps 3, density 0.7)": ["--cameras", "48", "--width", "1024", "--height", "512",
                                 "--seed", "33", "--density", "0.7", "--gps-noise", "3",
                                 "--heading-noise", "3", "--max-range", "40"],
    "s45 (1664x832)": ["--cameras", "64", "--seed", "45"],
    "s51 (density 1.3, held out)": ["--cameras", "48", "--width", "1024", "--height", "512",
                                    "--seed", "51", "--density", "1.3"],
    "s63 (gps 5, heading 5, held out)": ["--cameras", "64", "--seed", "63", "--gps-noise",
                                         "5", "--heading-noise", "5"],
    # Made after every default was set: other image sizes, densities, noise.
    "c101 (2048x1024, held out)": ["--cameras", "48", "--width", "2048", "--height", "1024",
                                   "--seed", "101"],
    "c102 (density 2, held out)": ["--cameras", "48", "--width", "1024", "--height", "512",
                                   "--seed", "102", "--density", "2.0"],
    "c103 (gps 1, heading 1, held out)": ["--cameras", "48", "--width", "1024", "--height",
                                          "512", "--seed", "103", "--gps-noise", "1",
                                          "--heading-noise", "1"],
    "c104 (800x400, 32 cameras, held out)": ["--cameras", "32", "--width", "800", "--height",
                                             "400", "--seed", "104", "--max-range", "30"],
    "c105 (density 0.5, held out)": ["--cameras", "48", "--width", "1664", "--height", "832",
                                     "--seed", "105", "--density", "0.5"],
}
# GPS and compass far off (4-5 m, 4-5 degrees), for --register: `--set noisy`.
NOISY_CITIES = {
    "g71 (gps 5, heading 5)": ["--cameras", "64", "--seed", "71", "--gps-noise", "5",
                               "--heading-noise", "5"],
    "g83 (gps 5, heading 5, 1024x512)": ["--cameras", "48", "--width", "1024", "--height",
                                         "512", "--seed", "83", "--gps-noise", "5",
                                         "--heading-noise", "5"],
    "g95 (gps 4, heading 4, 1024x512)": ["--cameras", "48", "--width", "1024", "--height",
                                         "512", "--seed", "95", "--gps-noise", "4",
                                         "--heading-noise", "4"],
    "s63 (gps 5, heading 5)": CITIES["s63 (gps 5, heading 5, held out)"],
}

_SMALL = ["--width", "1024", "--height", "512"]
# Made after registration followed --gps-sigma, to check that rule and the
# refinement's GPS hint on cities none of it was chosen on: `--set noisy2` (GPS 4-6 m) and
# `--set check` (the other eight, GPS 1.5-3 m).
NOISY2_CITIES = {
    "v206 (gps 5, heading 5)": ["--cameras", "64", "--seed", "206", "--gps-noise", "5",
                                "--heading-noise", "5"],
    "v207 (gps 5, heading 5, density 1.3)": ["--cameras", "48", *_SMALL, "--seed", "207",
                                             "--gps-noise", "5", "--heading-noise", "5",
                                             "--density", "1.3"],
    "v208 (gps 4, heading 3)": ["--cameras", "48", *_SMALL, "--seed", "208", "--gps-noise",
                                "4", "--heading-noise", "3"],
    "v212 (gps 6, heading 4)": ["--cameras", "64", *_SMALL, "--seed", "212", "--gps-noise",
                                "6", "--heading-noise", "4"],
}
CHECK_CITIES = {
    "v201": ["--cameras", "48", *_SMALL, "--seed", "201"],
    "v202 (density 1.5)": ["--cameras", "64", "--seed", "202", "--density", "1.5"],
    "v203 (gps 2.5, heading 2.5)": ["--cameras", "48", *_SMALL, "--seed", "203",
                                    "--gps-noise", "2.5", "--heading-noise", "2.5"],
    "v204 (96 cameras)": ["--cameras", "96", *_SMALL, "--seed", "204"],
    "v205 (2048x1024, density 0.8)": ["--cameras", "48", "--width", "2048", "--height",
                                      "1024", "--seed", "205", "--density", "0.8"],
    "v209 (gps 3, heading 3)": ["--cameras", "48", *_SMALL, "--seed", "209", "--gps-noise",
                                "3", "--heading-noise", "3"],
    "v210 (128 cameras)": ["--cameras", "128", *_SMALL, "--seed", "210"],
    "v211 (gps 1.5, heading 1.5)": ["--cameras", "48", *_SMALL, "--seed", "211",
                                    "--gps-noise", "1.5", "--heading-noise", "1.5"],
}
CITY_SETS = {"fresh": CITIES, "noisy": NOISY_CITIES, "noisy2": NOISY2_CITIES,
             "check": CHECK_CITIES}


def prepared_city(work: Path, name: str, synth_args: list[str]) -> Path:
    """The city made and prepared under work (reused when already there)."""
    slug = name.split()[0]
    data = work / f"{slug}_prepared"
    if not data.exists():
        raw = work / slug
        cli = [sys.executable, "-m", "geograph_cli"]
        subprocess.run([*cli, "synth", str(raw), *synth_args, "-q"], check=True)
        subprocess.run([*cli, "prepare", str(raw), "--out", str(data), "-q"], check=True,
                       stdout=subprocess.DEVNULL)
    return data


def random_names(images: MapImages) -> MapImages:
    """The images under random hexadecimal names (seeded by their number)."""
    rng = np.random.default_rng(len(images.ids))
    return replace(images, ids=[f"{rng.integers(1 << 40):010x}" for _ in images.ids])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for cities and caches")
    ap.add_argument("--model", type=Path, default=REFERENCE_MODEL)
    ap.add_argument("--variants", required=True, help="JSON: name -> MapOptions fields")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", choices=tuple(CITY_SETS), default="fresh",
                    help="fresh: the eleven cities; noisy: four at GPS 4-5 m; noisy2: four "
                         "more at 4-6 m; check: eight at 1.5-3 m")
    ap.add_argument("--ignore-unlabelled", action="store_true",
                    help="score with the trees the synth boxes without an id ignored (each "
                         "city's truth/objects.csv, as `geograph eval --ignore` does)")
    ap.add_argument("--json", type=Path,
                    help="also write the rows and means here (suite fresh_cities: the "
                         "command, commit and machine with them), for render_results.py")
    ap.add_argument("--shuffle-names", action="store_true",
                    help="give the images random names (no drive order in them), so track "
                         "smoothing rebuilds the drives from the GPS")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    variants = json.loads(args.variants)
    cities = []
    for name, synth_args in CITY_SETS[args.set].items():
        data = prepared_city(args.work, name, synth_args)
        cache = args.work / f"{name.split()[0]}_detections.pkl"
        detected = detect_once(args.model, data, None, cache)
        if args.shuffle_names:
            detected = (*detected[:2], random_names(detected[2]), *detected[3:])
        truth = truth_objects(PreparedDataset.open(data), None)
        if args.ignore_unlabelled:
            truth = with_ignored(truth, *read_ignore_positions(
                args.work / name.split()[0] / "truth" / "objects.csv"))
        cities.append((name, detected, truth))
    result: dict = {"suite": "fresh_cities", "command": shlex.join(sys.argv),
                    "commit": commit(), "machine": machine(), "set": args.set,
                    "model": ("the packaged model" if args.model == REFERENCE_MODEL
                              else str(args.model)), "variants": {}}
    print("| variant | city | objects per true | P/R/F1 @2 m | P/R/F1 @4 m | AP@4 m | MAE m |")
    print("|---|---|---|---|---|---|---|")
    for vname, fields in variants.items():
        rows = []
        for name, detected, truth in cities:
            m = score_objects(map_variant(*detected, fields), truth, args.model)
            by = {t.max_dist_m: t for t in m.thresholds}
            row = [m.objects_per_true, by[2.0].f1, by[4.0].f1, by[4.0].average_precision,
                   m.error.mean_m]
            rows.append(row)
            result["variants"].setdefault(vname, {"cities": [], "means": {}})["cities"].append(
                {"city": name, "objects_per_true": m.objects_per_true, "f1_2m": by[2.0].f1,
                 "f1_4m": by[4.0].f1, "precision_4m": by[4.0].precision,
                 "recall_4m": by[4.0].recall, "mae_m": m.error.mean_m})
            print(f"| {vname} | {name} | {m.objects_per_true:.2f} | "
                  f"{by[2.0].precision:.2f}/{by[2.0].recall:.2f}/{by[2.0].f1:.2f} | "
                  f"{by[4.0].precision:.2f}/{by[4.0].recall:.2f}/{by[4.0].f1:.2f} | "
                  f"{by[4.0].average_precision:.2f} | {m.error.mean_m:.2f} |", flush=True)
        # The first six cities are the original set: their mean stays comparable.
        parts = [("first 6", rows[:6])] if args.set == "fresh" else []
        for label, part in (*parts, (f"all {len(rows)}", rows)):
            mean = np.mean(part, axis=0)
            print(f"| **{vname}** | mean of {label} | {mean[0]:.2f} | F1 {mean[1]:.3f} | "
                  f"F1 {mean[2]:.3f} | {mean[3]:.2f} | {mean[4]:.2f} |", flush=True)
            result["variants"][vname]["means"][label] = {
                "objects_per_true": float(mean[0]), "f1_2m": float(mean[1]),
                "f1_4m": float(mean[2]), "ap_4m": float(mean[3]), "mae_m": float(mean[4])}
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
