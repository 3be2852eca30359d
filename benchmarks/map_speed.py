"""End-to-end speed of ``geograph map`` on panoramas with the default model (1024x512 input).

Renders a synthetic street of N panoramas, saves a GeoGraph checkpoint of the default
``cpu`` preset (EfficientNet-Lite0, BiFPN 64x3, 1024x512 input) with RANDOM weights (speed
does not depend on training), runs ``geograph map`` on it in a subprocess and reports
images/s end to end and the share of time per stage (from the run's summary table).

A random detector scores every anchor alike (about 0.01), so the benchmark keeps the
``score_thr`` low and caps detections at --max-detections per image to give Stage B and C
realistic work (a trained model at --score-thr 0.3 keeps a similar handful per image).

    python benchmarks/map_speed.py --images 24 --batch-size 4 --workers 1
    python benchmarks/map_speed.py --backend torch onnxruntime openvino     # side by side
    python benchmarks/map_speed.py --model runs/r1/best.pt --score-thr 0.3  # a trained model

``--backend`` takes one or more detector backends (``geograph map --backend``); each maps
the same city with the same checkpoint, one after the other (the first run of an ONNX
backend exports the detector; that export is done before timing, by a warm-up map of 4
images). ``--model`` maps with a trained checkpoint instead of random weights (it must be
a 1024x512 model for the figures to compare), at ``--score-thr`` (default 0.005 for random
weights, where every anchor scores about 0.01).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

STAGES = ("read", "detect", "associate", "refine", "merge", "write")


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
    parser.add_argument("--backend", nargs="+", default=["auto"],
                        help="detector backend(s) of geograph map, each run in turn")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--model", type=Path, default=None,
                        help="a trained GeoGraph checkpoint (default: random weights)")
    parser.add_argument("--score-thr", type=float, default=None,
                        help="default 0.005 with random weights, 0.3 with --model")
    args = parser.parse_args()
    score_thr = args.score_thr if args.score_thr is not None else (
        0.3 if args.model else 0.005)
    geograph = [sys.executable, "-m", "geograph_cli"]
    with tempfile.TemporaryDirectory(prefix="map_speed.") as tmp:
        root = Path(tmp)
        run([*geograph, "synth", str(root / "world"), "--cameras", str(args.images),
             "--seed", "1"])
        run([*geograph, "prepare", str(root / "world"), "--out", str(root / "data")])
        model = root / "model.pt"
        if args.model:
            shutil.copy(args.model, model)  # the ONNX cache goes beside this copy
        else:
            make_checkpoint(model, args.max_detections)
        from geograph_cli.model.checkpoint import load_checkpoint

        height, width = load_checkpoint(model).model_config["detector"]["image_size"]
        input_size = f"{width}x{height}"
        results = []
        for backend in args.backend:
            extra = ["--backend", backend]
            if args.threads:
                extra += ["--threads", str(args.threads)]
            if backend not in ("auto", "torch"):  # export + first compile outside the timing
                run([*geograph, "map", str(root / "data"), "--model", str(model),
                     "--out", str(root / "warm.gpkg"), "--limit", "4", "--overwrite",
                     "--score-thr", str(score_thr), *extra])
            start = time.perf_counter()
            done = subprocess.run(
                [*geograph, "map", str(root / "data"), "--model", str(model),
                 "--out", str(root / "map.gpkg"), "--score-thr", str(score_thr),
                 "--batch-size", str(args.batch_size), "--workers", str(args.workers),
                 "--overwrite", *extra], capture_output=True, text=True, check=False)
            wall = time.perf_counter() - start
            if done.returncode != 0:
                sys.exit(f"map --backend {backend} failed:\n{done.stderr}")
            chosen = re.search(r"detector backend (\w+)", done.stderr)
            results.append((backend if not chosen else f"{backend} ({chosen.group(1)})",
                            wall, stage_seconds(done.stdout), done.stdout))
    weights = f"checkpoint {args.model}" if args.model else "random weights"
    print(f"{args.images} panoramas, model input {input_size}, {weights}, --score-thr {score_thr}, "
          f"batch {args.batch_size}, {args.workers} worker(s)")
    for backend, wall, seconds, summary in results:
        staged = sum(v for v in seconds.values() if v == v)
        detections = re.search(r"detections\s*\S\s*([0-9,]+)", summary)
        objects = re.search(r"objects\s*\S\s*([0-9,]+)", summary)
        print(f"--backend {backend}: "
              f"detections {detections.group(1) if detections else '?'}, "
              f"objects {objects.group(1) if objects else '?'}")
        print(f"  end to end (process start to exit): {wall:.1f} s = "
              f"{args.images / wall:.2f} img/s")
        print(f"  pipeline stages: {staged:.1f} s = {args.images / staged:.2f} img/s")
        for stage, value in seconds.items():
            print(f"    {stage:<10} {value:7.1f} s  {100 * value / staged:5.1f} %")


if __name__ == "__main__":
    main()
