"""Same map before and after a code move: compare two `geograph map` outputs' objects layers.

Issue 11 moved the engine into pipeline-stage packages without changing behaviour. This
script makes the evidence: a tiny synthetic city, a model trained a few steps, and the map
it gives; run it once on the old code (``--make``), once more on the new code (``--map``),
then ``--compare`` the two files. Everything lives under WORK (default /tmp/l11), never in
the repository.

    python benchmarks/layout_equivalence.py --make            # city, data, model, before.gpkg
    python benchmarks/layout_equivalence.py --map after.gpkg  # map again with this checkout
    python benchmarks/layout_equivalence.py --compare before.gpkg after.gpkg

The comparison: the same number of objects, every position within 1e-6 degrees, the same
n_views, class and score (to 1e-9), row for row (object ids are assigned deterministically).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

SCORE_THR = "0.01"  # a 6-step model scores near the class prior; this keeps ~2400 boxes


def run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run(args, check=True)


def make(work: Path) -> None:
    run("geograph", "synth", str(work / "w"), "--cameras", "24", "--width", "256",
        "--height", "128", "--seed", "3")
    run("geograph", "prepare", str(work / "w"), "--out", str(work / "d"))
    run("geograph", "train", "--data", str(work / "d"), "--out", str(work / "r"),
        "--image-size", "256x128", "--max-steps", "6", "--workers", "0")
    map_to(work, work / "before.gpkg")


def map_to(work: Path, out: Path) -> None:
    run("geograph", "map", str(work / "d"), "--model", str(work / "r" / "last.pt"),
        "--out", str(out), "--score-thr", SCORE_THR, "--overwrite")


def compare(before: Path, after: Path) -> bool:
    import geopandas as gpd
    import numpy as np

    a = gpd.read_file(before, layer="objects")
    b = gpd.read_file(after, layer="objects")
    print(f"objects: before {len(a)}, after {len(b)}")
    if len(a) != len(b):
        return False
    dlon = np.abs(a.geometry.x.to_numpy() - b.geometry.x.to_numpy())
    dlat = np.abs(a.geometry.y.to_numpy() - b.geometry.y.to_numpy())
    dscore = np.abs(a["score"].to_numpy() - b["score"].to_numpy())
    same_views = bool((a["n_views"].to_numpy() == b["n_views"].to_numpy()).all())
    same_class = bool((a["class"].to_numpy() == b["class"].to_numpy()).all())
    worst = max(float(dlon.max(initial=0)), float(dlat.max(initial=0)))
    print(f"max |d lat|, |d lon|: {worst:.3g} deg; max |d score|: "
          f"{float(dscore.max(initial=0)):.3g}; same n_views: {same_views}; "
          f"same class: {same_class}")
    ok = worst <= 1e-6 and float(dscore.max(initial=0)) <= 1e-9 and same_views and same_class
    print("SAME MAP" if ok else "DIFFERENT MAPS")
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/l11"))
    parser.add_argument("--make", action="store_true")
    parser.add_argument("--map", type=Path)
    parser.add_argument("--compare", type=Path, nargs=2)
    args = parser.parse_args()
    if args.make:
        make(args.work)
    if args.map:
        map_to(args.work, args.map)
    if args.compare:
        return 0 if compare(*args.compare) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
