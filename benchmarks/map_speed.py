"""End-to-end speed of ``geograph map`` on 1024x512 panoramas with the default model.

Renders a synthetic street of N panoramas, saves a GeoGraph checkpoint of the default
``cpu`` preset (EfficientNet-Lite0, BiFPN 64x3, 1024x512 input) with RANDOM weights (speed
does not depend on training), runs ``geograph map`` on it in a subprocess and reports
images/s end to end and the share of time per stage (from the run's summary table).

A random detector scores every anchor alike (about 0.01), so the benchmark keeps the
``score_thr`` low and caps detections at --max-detections per image to give Stage B and C
realistic work (a trained model at --score-thr 0.3 keeps a similar handful per image).

    python benchmarks/map_speed.py --images 24 --batch-size 4 --workers 1
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

STAGES = ("read", "detect", "associate", "merge", "write")


def make_checkpoint(path: Path, max_detections: int) -> None:
    """The default cpu-preset GeoGraph model with random weights, as a checkpoint."""
    import torch

    from geograph_cli.model.checkpoint import Checkpoint, save_checkpoint
    from geograph_cli.model.config import detector_preset
    from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel

    torch.manual_seed(0)
    det = replace(detector_preset("cpu", num_classes=1), pretrained=False,
                  nms_pre_topk=10 * max_detections, nms_max_detections=max_detections)
    config = GeoGraphConfig(detector=det)
    model = GeoGraphModel(config)
    save_checkpoint(path, Checkpoint("geograph", config.to_dict(), model.state_dict(),
                                     classes=["tree"]))


def run(cmd: list[str]) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return done.stdout


def stage_seconds(summary: str) -> dict[str, float]:
    """'time: detect | 12.3 s' rows of the summary table -> seconds per stage."""
    out = {}
    for stage in STAGES:
        match = re.search(rf"time: {stage}\s*\S\s*([0-9.]+) s", summary)
        out[stage] = float(match.group(1)) if match else float("nan")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--max-detections", type=int, default=20)
    args = parser.parse_args()
    geograph = [sys.executable, "-m", "geograph_cli"]
    with tempfile.TemporaryDirectory(prefix="map_speed.") as tmp:
        root = Path(tmp)
        run([*geograph, "synth", str(root / "world"), "--cameras", str(args.images),
             "--seed", "1"])
        run([*geograph, "prepare", str(root / "world"), "--out", str(root / "data")])
        make_checkpoint(root / "model.pt", args.max_detections)
        start = time.perf_counter()
        summary = run([*geograph, "map", str(root / "data"), "--model", str(root / "model.pt"),
                       "--out", str(root / "map.gpkg"), "--score-thr", "0.005",
                       "--batch-size", str(args.batch_size), "--workers", str(args.workers)])
        wall = time.perf_counter() - start
    seconds = stage_seconds(summary)
    staged = sum(v for v in seconds.values() if v == v)
    print(f"{args.images} panoramas 1024x512, cpu preset (random weights), "
          f"batch {args.batch_size}, {args.workers} worker(s)")
    print(f"end to end (process start to exit): {wall:.1f} s = {args.images / wall:.2f} img/s")
    print(f"pipeline stages: {staged:.1f} s = {args.images / staged:.2f} img/s")
    for stage, value in seconds.items():
        print(f"  {stage:<10} {value:7.1f} s  {100 * value / staged:5.1f} %")


if __name__ == "__main__":
    main()
