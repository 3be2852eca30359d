"""Rebuild the reference model that ships in the package (geograph_cli/model/reference/).

Every step is a `geograph` command, run as a user would type it and printed before it
runs, from fixed seeds and step counts (no wall-time budget):

    python tools/reference_model.py --work ref-build/

1. a synthetic city of 320 panoramas (1024x512, seed 13), prepared: the synthetic start;
2. the detector alone on it at 512x256 input from the packaged ImageNet backbone, 169
   steps: the detector every later step starts from;
3. a synthetic city of 160 panoramas (1024x512, seed 13) and the labelled real photos of
   datasets/real, prepared, the real set with its val places moved to train (the
   packaged model sees every place but the test places);
4. the detector of 2 fine-tuned at 512x384 on the city of 3 and the real photos together,
   class 'tree' only (signs and poles are background to it), with the photometric
   augmentation on, for DETECTOR_STEPS steps;
5. the association stage (GNN, edge head, geo net) on the frozen last detector of 4 (its
   val split is synthetic only, so its best.pt is the best on the synthetic city) over
   the city of 3, unaugmented (the detector's outputs are computed once and cached);
6. the best checkpoint of 5 (by validation group F1) cast to fp16 without optimiser
   state, written to --dest, and its card (street_trees.json): what it was trained on
   and its tree AP@0.5 on the real test places (benchmarks/real_photos.py).

The shipped weights were trained with these steps, except that step 2's detector was the
one trained before the photometric augmentation existed (the same command, then without
white balance, blur, noise or JPEG), and step 4 ran as two legs (a wall-time budget, then
--resume) whose first 57 steps saw only the Lège-Cap-Ferret train places; the other
sources and the val place joined in the second leg. A rebuild is therefore trained the
same way, not to the same bytes.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DEST = ROOT / "geograph_cli" / "model" / "reference" / "street_trees.pt"
REAL = ROOT / "datasets" / "real"
SYNTH_SIZE = "512x256"
SIZE = "512x384"
DETECTOR_STEPS = 527
PLACE_NAMES = {"lege": "Lège (France)", "lund": "Lund (Sweden)"}  # for the card
ASSOCIATION_EPOCHS = 43


def geograph(*args: object) -> None:
    """Run one geograph command, echoed first; stop on failure."""
    argv = [sys.executable, "-m", "geograph_cli", *map(str, args)]
    print("$ geograph " + shlex.join(argv[3:]), file=sys.stderr, flush=True)
    subprocess.run(argv, check=True)


def real_train_and_val(work: Path) -> Path:
    """datasets/real with its val places moved to train, prepared under work."""
    root = work / "real-trainval"
    root.mkdir(parents=True, exist_ok=True)
    for name in ("images", "labels", "sources"):
        if not (root / name).exists():
            (root / name).symlink_to(REAL / name, target_is_directory=True)
    splits = (REAL / "splits.csv").read_text(encoding="utf-8").replace(",val\n", ",train\n")
    (root / "splits.csv").write_text(splits, encoding="utf-8")
    subprocess.run([sys.executable, str(ROOT / "tools" / "build_real_set.py"), "--root",
                    str(root)], check=True)
    data = work / "real-trainval-data"
    geograph("prepare", root, "--out", data, "--overwrite", "--allow-absolute-paths")
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the cities and runs")
    ap.add_argument("--dest", type=Path, default=DEFAULT_DEST, help="the fp16 checkpoint")
    ap.add_argument("--from-step", type=int, default=1, choices=range(1, 7),
                    help="skip the steps before this one (their outputs exist)")
    args = ap.parse_args()
    work = args.work
    world, data = work / "world", work / "data"
    city, city_data = work / "city160", work / "city160-data"
    synthetic, detector, association = work / "synthetic", work / "detector", work / "association"
    real = work / "real-trainval-data"
    steps = [
        lambda: (geograph("synth", world, "--cameras", 320, "--width", 1024, "--height", 512,
                          "--seed", 13, "--val-fraction", 0.25, "--test-fraction", 0.15,
                          "--max-range", 40),
                 geograph("prepare", world, "--out", data)),
        lambda: geograph("train", "--stage", "detector", "--data", data, "--out", synthetic,
                         "--image-size", SYNTH_SIZE, "--scenes-per-batch", 2, "--epochs", 10,
                         "--max-steps", 169, "--seed", 0, "--workers", 1),
        lambda: (geograph("synth", city, "--cameras", 160, "--width", 1024, "--height", 512,
                          "--seed", 13, "--val-fraction", 0.2, "--test-fraction", 0.1,
                          "--max-range", 40),
                 geograph("prepare", city, "--out", city_data),
                 real_train_and_val(work)),
        lambda: geograph("train", "--stage", "detector", "--data", city_data, "--data", real,
                         "--classes", "tree", "--init-detector", synthetic, "--out", detector,
                         "--image-size", SIZE, "--scenes-per-batch", 2, "--epochs", 40,
                         "--max-steps", DETECTOR_STEPS, "--seed", 0, "--workers", 1),
        lambda: geograph("train", "--stage", "association", "--data", city_data, "--out",
                         association, "--init-detector", detector / "last.pt", "--image-size",
                         SIZE,
                         "--scenes-per-batch", 2, "--epochs", ASSOCIATION_EPOCHS, "--seed", 0,
                         "--workers", 1, "--no-augment"),
        lambda: write_reference(association, args.dest, work),
    ]
    for step in steps[args.from_step - 1:]:
        step()


def write_reference(run: Path, dest: Path, work: Path) -> None:
    """The run's best checkpoint as fp16 inference weights at dest, and its card."""
    from geograph_cli.model.checkpoint import (
        inference_checkpoint,
        load_checkpoint,
        resolve_checkpoint,
        save_checkpoint,
    )

    source = resolve_checkpoint(run)
    save_checkpoint(dest, inference_checkpoint(load_checkpoint(source)))
    print(f"wrote {dest} ({dest.stat().st_size / 1e6:.1f} MB) from {source}", file=sys.stderr)
    test_data = work / "real-data"
    geograph("prepare", REAL, "--out", test_data, "--overwrite")
    result = work / "real_photos.json"
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "real_photos.py"), "--data",
                    str(test_data), "--split", "test", "--model", str(dest), "--out",
                    str(result)], check=True)
    write_card(dest, json.loads(result.read_text())["models"][0])


def write_card(dest: Path, scored: dict) -> None:
    """street_trees.json beside the weights: what they learnt from, what they scored."""
    splits = (REAL / "splits.csv").read_text(encoding="utf-8").splitlines()[1:]
    test_places = [line.split(",")[0] for line in splits if line.endswith(",test")]
    card = {
        "classes": ["tree"],
        "trained_on": "labelled real street photos of Cap Ferret, Meulan, Montfort-sur-Meu, "
                      "Saint-Grégoire and Portland and a synthetic city",
        "real_test_ap50": round(float(scored["ap50"]), 3),
        "real_test_images": int(scored["images"]),
        "real_test_places": " and ".join(PLACE_NAMES.get(p, p) for p in test_places),
        "input_size": SIZE,
        "built_by": "tools/reference_model.py",
    }
    card_path = dest.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=1, ensure_ascii=False) + "\n",
                         encoding="utf-8")
    print(f"wrote {card_path}", file=sys.stderr)


if __name__ == "__main__":
    main()
