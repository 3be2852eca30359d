"""The map's accuracy under each association variant, one trained model, one split.

Runs ``geograph map`` once per variant on the same prepared split with the same model,
scores each map with ``geograph eval --haversine`` and prints one table row per variant:
objects, objects per true object, duplicates, P/R/F1 at 2/4/8 m, AP at 4 m, the mean and
median error of the matches within 4 m. Not a test; run (a minute or two per variant):

    python benchmarks/map_ablation.py --data DATA --model RUN/last.pt --split test
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

VARIANTS: dict[str, list[str]] = {
    "per-scene + radius merge (before)": ["--association", "scenes", "--min-views", "1",
                                          "--object-score", "detections", "--no-refine",
                                          "--nested-overlap", "1", "--edges", "gnn"],
    "per-scene + nested-box filter": ["--association", "scenes", "--min-views", "1",
                                      "--object-score", "detections", "--no-refine",
                                      "--edges", "gnn"],
    "windows": ["--min-views", "1", "--object-score", "detections", "--no-refine",
                "--edges", "gnn"],
    "windows + evidence": ["--min-views", "1", "--no-refine", "--edges", "gnn"],
    "windows + evidence + min-views 2": ["--no-refine", "--edges", "gnn"],
    "... + refine": ["--edges", "gnn"],
    "... + GNN/geometry mean edges (default)": [],
}


def run_variant(data: Path, model: Path, split: str, extra: list[str], work: Path,
                common: list[str]) -> dict:
    """Map and score one variant; the eval JSON."""
    out = work / "map.gpkg"
    cmd = [sys.executable, "-m", "geograph_cli", "map", str(data), "--split", split,
           "--model", str(model), "--out", str(out), "--overwrite", *common, *extra]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    report = work / "eval.json"
    subprocess.run([sys.executable, "-m", "geograph_cli", "eval", "--haversine", str(out),
                    "--truth", str(data), "--split", split, "--json", str(report)],
                   check=True, stdout=subprocess.DEVNULL)
    return json.loads(report.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--map-args", default="", help="extra map options for every variant")
    ap.add_argument("--json", type=Path, help="also write every figure here")
    args = ap.parse_args()
    rows = {}
    print("| variant | objects | per true | duplicates | P/R/F1 @2 m | @4 m | @8 m | AP@4 m "
          "| MAE / median m |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.variants:
        with tempfile.TemporaryDirectory() as tmp:
            report = run_variant(args.data, args.model, args.split, VARIANTS[name],
                                 Path(tmp), args.map_args.split())
        m = report["haversine"]
        rows[name] = m
        by = {t["max_dist_m"]: t for t in m["thresholds"]}
        prf = [f"{by[d]['precision']:.2f}/{by[d]['recall']:.2f}/{by[d]['f1']:.2f}"
               for d in (2.0, 4.0, 8.0)]
        e = m["error"]
        print(f"| {name} | {m['n_pred']} | {m['objects_per_true']:.2f} | {m['duplicates']} "
              f"| {' | '.join(prf)} | {by[4.0]['ap']:.2f} | {e['mean_m']:.2f} / "
              f"{e['median_m']:.2f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
