"""Rebuild the reference model that ships in the package (geograph_cli/model/reference/).

Every step is a `geograph` command, run as a user would type it and printed before it
runs, from fixed seeds and step counts (no wall-time budget), so that the same commands
on the same CPU build of torch repeat the same training (README, "The reference model",
says what of that was checked):

    python tools/reference_model.py --work ref-build/

1. a synthetic city of 320 panoramas (1024x512, seed 13), prepared;
2. the detector alone at 512x256 input from the packaged ImageNet backbone, 169 steps
   (the shipped detector was trained with --epochs 10 --minutes 20, which stopped it at
   step 169, in epoch 8; --max-steps 169 replays the same steps from the same seed);
3. the association stage: GNN, edge head and geo net on the frozen detector, 25 epochs
   of the dataset's 48 training scenes (600 steps), unaugmented, so the detector's
   outputs are computed once and cached;
4. the best checkpoint of 3 (by validation group F1), cast to fp16 without optimiser
   state, written to --dest.

About 30 CPU-minutes on 2 idle cores (README, "The reference model").
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DEST = ROOT / "geograph_cli" / "model" / "reference" / "street_trees.pt"
SIZE = "512x256"


def geograph(*args: object) -> None:
    """Run one geograph command, echoed first; stop on failure."""
    argv = [sys.executable, "-m", "geograph_cli", *map(str, args)]
    print("$ geograph " + shlex.join(argv[3:]), file=sys.stderr, flush=True)
    subprocess.run(argv, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the city and runs")
    ap.add_argument("--dest", type=Path, default=DEFAULT_DEST, help="the fp16 checkpoint")
    ap.add_argument("--from-step", type=int, default=1, choices=range(1, 5),
                    help="skip the steps before this one (their outputs exist)")
    args = ap.parse_args()
    work = args.work
    world, data = work / "world", work / "data"
    detector, association = work / "detector", work / "association"
    steps = [
        lambda: (geograph("synth", world, "--cameras", 320, "--width", 1024, "--height", 512,
                          "--seed", 13, "--val-fraction", 0.25, "--test-fraction", 0.15,
                          "--max-range", 40),
                 geograph("prepare", world, "--out", data)),
        lambda: geograph("train", "--stage", "detector", "--data", data, "--out", detector,
                         "--image-size", SIZE, "--scenes-per-batch", 2, "--epochs", 10,
                         "--max-steps", 169, "--seed", 0, "--workers", 1),
        lambda: geograph("train", "--stage", "association", "--data", data, "--out",
                         association, "--init-detector", detector, "--image-size", SIZE,
                         "--scenes-per-batch", 2, "--epochs", 25, "--seed", 0, "--workers", 1,
                         "--no-augment"),
        lambda: write_reference(association, args.dest),
    ]
    for step in steps[args.from_step - 1:]:
        step()


def write_reference(run: Path, dest: Path) -> None:
    """The run's best checkpoint as fp16 inference weights at dest."""
    from geograph_cli.model.checkpoint import (
        inference_checkpoint,
        load_checkpoint,
        resolve_checkpoint,
        save_checkpoint,
    )

    source = resolve_checkpoint(run)
    save_checkpoint(dest, inference_checkpoint(load_checkpoint(source)))
    print(f"wrote {dest} ({dest.stat().st_size / 1e6:.1f} MB) from {source}", file=sys.stderr)


if __name__ == "__main__":
    main()
