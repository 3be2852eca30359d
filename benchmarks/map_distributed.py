"""``geograph map`` on 1 process vs K processes (torchrun) on the same city.

Renders a synthetic city of N panoramas, saves the default ``cpu``-preset GeoGraph model
with RANDOM weights (as benchmarks/map_speed.py: speed does not depend on training; a low
score threshold and a cap of --max-detections per image give association real work),
then maps it with ``--tile-size`` once in one process and once under
``torchrun --nproc-per-node K`` and reports: wall time of each (process start included),
their ratio, images/s, the share of the wall time rank 0 spends merging (exchange +
merge + refine + write), the images each rank read (cores + margins: the duplication
the margins cost) and the detector's seconds per image read. The two maps are compared
(same objects within 1 cm). Run it on an idle machine for figures to quote; the machine's
load (``uptime``) is printed before and after.

    python benchmarks/map_distributed.py --images 48 --procs 2 --tile-size 100 --tile-margin 40
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map_speed import make_checkpoint  # noqa: E402  (a sibling script, not a package)

STAGES = ("read", "detect", "associate", "refine", "merge", "write", "exchange")


def run(cmd: list[str], env: dict[str, str] | None = None) -> tuple[str, float, float]:
    """stdout, wall seconds and CPU seconds (user + system, all child processes)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr[-4000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return done.stdout, wall, cpu


def stage_seconds(summary: str) -> dict[str, float]:
    """'time: detect | 12.3 s' rows of the summary table -> seconds per stage."""
    out = {}
    for stage in STAGES:
        match = re.search(rf"time: {stage}\s*\S\s*([0-9.]+) s", summary)
        out[stage] = float(match.group(1)) if match else 0.0
    return out


def rank_rows(summary: str) -> list[list[str]]:
    """The rows of the ranks table (rank, tiles, images read, ..., associate s, refine s)."""
    rows = []
    for line in summary.splitlines():
        cells = [c.strip() for c in re.split(r"[│|]", line) if c.strip()]
        if len(cells) == 13 and cells[0].isdigit():
            rows.append(cells)
    return rows


def same_objects(a: Path, b: Path) -> float:
    """Largest distance (m) between an object of a and the nearest object of b; inf when
    the counts differ."""
    import geopandas as gpd
    import numpy as np

    oa, ob = gpd.read_file(a, layer="objects"), gpd.read_file(b, layer="objects")
    if len(oa) != len(ob):
        return float("inf")
    if len(oa) == 0:
        return 0.0
    metres = np.array([111_320 * np.cos(np.radians(oa.geometry.y.mean())), 110_540])
    pa = np.c_[oa.geometry.x, oa.geometry.y] * metres
    pb = np.c_[ob.geometry.x, ob.geometry.y] * metres
    d = np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1))
    return float(d.min(axis=1).max())


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "(uptime not available)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=48)
    parser.add_argument("--procs", type=int, default=2)
    parser.add_argument("--tile-size", type=float, default=150.0)
    parser.add_argument("--tile-margin", type=float, default=None,
                        help="default: the map's own (2 x window radius + 40 m)")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--max-detections", type=int, default=20)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--association-rounds", type=int, default=None,
                        help="passed to map (default: the map's own, 2)")
    parser.add_argument("--repeats", type=int, default=2,
                        help="pairs of runs (1 process, then K), alternated")
    args = parser.parse_args()
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if torchrun is None:
        sys.exit("torchrun is not installed beside this Python")
    geograph = [sys.executable, "-m", "geograph_cli"]
    print(f"load before: {uptime()}")
    with tempfile.TemporaryDirectory(prefix="map_distributed.") as tmp:
        root = Path(tmp)
        run([*geograph, "synth", str(root / "world"), "--cameras", str(args.images),
             "--seed", "1"])
        run([*geograph, "prepare", str(root / "world"), "--out", str(root / "data")])
        make_checkpoint(root / "model.pt", args.max_detections)
        common = [str(root / "data"), "--model", str(root / "model.pt"), "--score-thr",
                  "0.005", "--batch-size", str(args.batch_size), "--workers", "0",
                  "--device", args.device, "--tile-size", str(args.tile_size),
                  "--overwrite"]
        if args.tile_margin is not None:
            common += ["--tile-margin", str(args.tile_margin)]
        if args.association_rounds is not None:
            common += ["--association-rounds", str(args.association_rounds)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        runs = []
        # Alternate the two, so that a machine shared with other jobs loads both alike.
        for _ in range(args.repeats):
            one = run([*geograph, "map", *common, "--out", str(root / "one.gpkg")])
            many = run([torchrun, "--standalone", "--nproc-per-node", str(args.procs), "-m",
                        "geograph_cli", "map", *common, "--out", str(root / "many.gpkg")], env)
            runs.append((one, many))
            print(f"  1 process {one[1]:.1f} s wall / {one[2]:.1f} s CPU; {args.procs} "
                  f"processes {many[1]:.1f} s wall / {many[2]:.1f} s CPU; {uptime()}")
        gap = same_objects(root / "one.gpkg", root / "many.gpkg")
    print(f"load after:  {uptime()}")
    rounds = "default" if args.association_rounds is None else args.association_rounds
    print(f"\n{args.images} panoramas, tiles {args.tile_size:g} m, association rounds "
          f"{rounds}, {os.cpu_count()} cores")
    print("| run | processes | wall s | CPU s | images/s | detect s (rank 0) | merge share |")
    print("|---|---|---|---|---|---|---|")
    ratios = []
    for k, ((one_out, one_wall, one_cpu), (many_out, many_wall, many_cpu)) in enumerate(runs):
        one_s, many_s = stage_seconds(one_out), stage_seconds(many_out)
        one_merge = sum(one_s[key] for key in ("merge", "refine", "write"))
        merge = sum(many_s[key] for key in ("exchange", "merge", "refine", "write"))
        print(f"| {k + 1} | 1 | {one_wall:.1f} | {one_cpu:.1f} | {args.images / one_wall:.2f} "
              f"| {one_s['detect']:.1f} | {one_merge / one_wall:.1%} |")
        print(f"| {k + 1} | {args.procs} | {many_wall:.1f} | {many_cpu:.1f} | "
              f"{args.images / many_wall:.2f} | {many_s['detect']:.1f} | "
              f"{merge / many_wall:.1%} |")
        ratios.append((many_wall / one_wall, many_cpu / one_cpu))
    for k, (wall_ratio, cpu_ratio) in enumerate(ratios):
        print(f"run {k + 1}: wall time {args.procs} / 1 processes {wall_ratio:.2f}, "
              f"CPU time {cpu_ratio:.2f}")
    many_out = runs[-1][1][0]
    rows = rank_rows(many_out)
    read = sum(int(r[2]) for r in rows)
    print(f"images read by all ranks: {read} for {args.images} images "
          f"(x{read / args.images:.2f} from the margins)")
    for r in rows:
        images, detect = int(r[2]), float(r[10])
        per = detect / images if images else float("nan")
        print(f"rank {r[0]}: {r[1]} tiles, {images} images read, {r[5]} detections, "
              f"sent {r[7]} KiB, got {r[8]} KiB of labels, detect {detect:.1f} s "
              f"({per * 1000:.0f} ms per image), associate {r[11]} s, refine {r[12]} s")
    print(f"largest object distance between the two maps: {gap:.4f} m")


if __name__ == "__main__":
    main()
