"""Detection on the labelled real photos: AP@0.5, AP@[.5:.95] and recall by box size.

Each model (a run folder or .pt: a GeoGraph or detector-only run) is scored on one split of
a prepared real set (``geograph prepare datasets/real --out DATA``) with ``geograph eval
--model``'s own evaluation, for one class (default ``tree``); the models sit side by side
in one table and one JSON file.

    python benchmarks/real_photos.py --data DATA --split test \\
        --model geograph_cli/model/reference/street_trees.pt --model runs/real

``--leave-one-out`` measures fine-tuning on a new place instead: for each place of the
real set (``datasets/real/splits.csv``), the set is rebuilt with that place as test and
every other place as train (val: ``--val-place``, else none), the detector of ``--init``
is fine-tuned on it with ``geograph train --stage detector`` for ``--minutes`` of wall
time (extra synthetic data with ``--extra-data``), and the result is scored on the place
left out:

    python benchmarks/real_photos.py --leave-one-out \\
        --init geograph_cli/model/reference/street_trees.pt \\
        --minutes 10 --places lege --work lopo/

Results go to ``benchmarks/results/real_photos.json`` (``real_photos_lopo.json`` with
``--leave-one-out``; ``--out`` to change), with the command, the commit and the machine.
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from provenance import commit, machine

from geograph_cli.evaluation.run import evaluate_run
from geograph_cli.metrics.detection import SIZE_EDGES_PX, recall_by_size

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT / "datasets" / "real"
RESULTS = ROOT / "benchmarks" / "results" / "real_photos.json"


def score_model(model: Path, data: Path, split: str, cls: str, score_thr: float,
                label: str | None = None) -> dict:
    """AP@0.5, AP@[.5:.95] and recall by box height (model-input pixels) of one class."""
    started = time.perf_counter()
    done = evaluate_run(model, data, split, warn=lambda _: None)
    evaluator = done.runs["ours"].evaluators["ours"]
    summary = done.summaries["ours"]
    assert isinstance(summary, dict)
    if cls not in done.classes:
        raise SystemExit(f"{model}: no class {cls!r} (it has {', '.join(done.classes)})")
    sizes = recall_by_size(evaluator.predictions, evaluator.truths,
                           done.classes.index(cls), score_thr)
    edges = [f"{lo:g}-{hi:g}" for lo, hi in zip(SIZE_EDGES_PX[:-1], SIZE_EDGES_PX[1:],
                                                  strict=True)]
    return {
        "model": label or str(model), "path": str(model), "split": split, "class": cls,
        "images": done.runs["ours"].n_views,
        "ap50": summary.get(f"det_ap_{cls}", float("nan")),
        "ap50_95_all_classes": summary.get("det_map_50_95", float("nan")),
        "recall_by_height_px": {e: {"found": int(f), "total": int(t)}
                                for e, f, t in zip(edges, sizes.found, sizes.total,
                                                   strict=True)},
        "score_threshold": score_thr, "seconds": round(time.perf_counter() - started, 1),
    }


def geograph(*args: object) -> None:
    """One geograph command, echoed to stderr; stop on failure."""
    argv = [sys.executable, "-m", "geograph_cli", *map(str, args)]
    print("$ geograph " + shlex.join(argv[3:]), file=sys.stderr, flush=True)
    subprocess.run(argv, check=True)


def places_of(real: Path) -> list[str]:
    with (real / "splits.csv").open(newline="", encoding="utf-8") as handle:
        return [row["place"] for row in csv.DictReader(handle)]


def leave_one_out(args: argparse.Namespace) -> list[dict]:
    """Fine-tune on every place but one, score on the one left out; one row per place."""
    rows = []
    work: Path = args.work
    for place in args.places or places_of(args.real):
        root = work / place / "real"
        root.mkdir(parents=True, exist_ok=True)
        for name in ("images", "labels", "sources"):
            link = root / name
            if not link.exists():
                link.symlink_to((args.real / name).resolve(), target_is_directory=True)
        with (root / "splits.csv").open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["place", "split"])
            for other in places_of(args.real):
                split = ("test" if other == place else
                         "val" if other == args.val_place else "train")
                writer.writerow([other, split])
        subprocess.run([sys.executable, str(ROOT / "tools" / "build_real_set.py"),
                        "--root", str(root)], check=True, stdout=subprocess.DEVNULL)
        data, run = work / place / "data", work / place / "run"
        geograph("prepare", root, "--out", data, "--overwrite", "-q",
                 "--allow-absolute-paths")
        datas = [a for d in args.extra_data for a in ("--data", d)]
        geograph("train", "--stage", "detector", "--data", data, *datas, "--classes",
                 args.cls, "--init-detector", args.init, "--image-size", args.image_size,
                 "--minutes", args.minutes, "--epochs", 1000, "--seed", 0, "-o", run,
                 "--overwrite", "-q")
        before = score_model(args.init, data, "test", args.cls, args.score_thr)
        after = score_model(run, data, "test", args.cls, args.score_thr)
        rows.append({"place": place, "minutes": args.minutes, "before": before,
                     "after": after})
        print(f"{place}: AP@0.5 {before['ap50']:.3f} -> {after['ap50']:.3f}",
              file=sys.stderr)
    return rows


def print_rows(rows: list[dict]) -> None:
    edges = list(rows[0]["recall_by_height_px"]) if rows else []
    print("model | images | AP@0.5 | AP@[.5:.95] | recall by box height (px): "
          + " ".join(edges))
    for r in rows:
        recall = " ".join(
            f"{v['found']}/{v['total']}" for v in r["recall_by_height_px"].values())
        print(f"{r['model']} | {r['images']} | {r['ap50']:.3f} | "
              f"{r['ap50_95_all_classes']:.3f} | {recall}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="a prepared real set (geograph prepare)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--model", action="append", default=[],
                    help="a run, a .pt or 'reference'; NAME=PATH names its row")
    ap.add_argument("--class", dest="cls", default="tree")
    ap.add_argument("--score-thr", type=float, default=0.3,
                    help="score at which recall by size is counted")
    ap.add_argument("--leave-one-out", action="store_true")
    ap.add_argument("--real", type=Path, default=REAL, help="the labelled set's folder")
    ap.add_argument("--init", type=Path, help="the model fine-tuning starts from")
    ap.add_argument("--places", nargs="*", help="places to leave out (default all)")
    ap.add_argument("--val-place", help="a place kept for validation in every fold")
    ap.add_argument("--extra-data", nargs="*", default=[], type=Path,
                    help="prepared synthetic data trained on beside the real places")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--image-size", default="512x384")
    ap.add_argument("--work", type=Path, default=Path("real-photos-work"))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.out is None:
        args.out = RESULTS.with_name("real_photos_lopo.json") if args.leave_one_out else RESULTS
    suite = "real_photos_lopo" if args.leave_one_out else "real_photos"
    result: dict = {"suite": suite, "command": shlex.join(sys.argv),
                    "commit": commit(), "machine": machine()}
    if args.leave_one_out:
        if args.init is None:
            ap.error("--leave-one-out needs --init MODEL")
        result["leave_one_out"] = leave_one_out(args)
        for r in result["leave_one_out"]:
            print(f"{r['place']}: {r['before']['ap50']:.3f} -> {r['after']['ap50']:.3f} "
                  f"after {r['minutes']:g} min")
        result["mean_after_ap50"] = float(np.nanmean(
            [r["after"]["ap50"] for r in result["leave_one_out"]]))
    else:
        if args.data is None or not args.model:
            ap.error("give --data DATA and at least one --model")
        named = [m.split("=", 1) if "=" in m else (None, m) for m in args.model]
        result["models"] = [score_model(Path(path), args.data, args.split, args.cls,
                                        args.score_thr, label) for label, path in named]
        print_rows(result["models"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1, allow_nan=False, default=str) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
