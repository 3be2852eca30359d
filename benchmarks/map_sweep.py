"""Detect once, then map the same detections with many option sets: one table row each.

``geograph map`` runs the detector every time; sweeping association, scoring and
refinement settings on one model and split only needs the detections once. This script
caches them (a pickle beside --cache), runs the map stages (mapping.run.run_map) per
variant and scores each map against the split's truth (evaluation.map, the
``geograph eval --haversine`` figures). Not a test; run:

    python benchmarks/map_sweep.py --data DATA --model RUN/last.pt --split val \\
        --variants '{"default": {}, "gnn only": {"edges": "gnn"}, "no refine": {"refine": false}}'

A variant is a JSON object of MapOptions fields, and two knobs the command line does not
have: "refine": an object of RefineOptions fields (the adjustment's weights, e.g.
{"bearing_range_m": 1e9}) and "score_share": the share of the median object score that
`--min-score auto` cuts at (evidence.MIN_SCORE_SHARE). As with ``geograph map``, the GPS
sigma is read from the drives unless a variant gives "gps_sigma_m" (a number).
"""

from __future__ import annotations

import argparse
import json
import pickle
import tempfile
import time
from contextlib import ExitStack
from dataclasses import replace
from functools import partial
from pathlib import Path
from unittest import mock

import torch

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import PredictedObjects, evaluate_map, truth_objects
from geograph_cli.mapping import run as map_run_module
from geograph_cli.mapping.associate import ModelEdgeScorer
from geograph_cli.mapping.detect import BatchDetector, MapImages, detect_images
from geograph_cli.mapping.evidence import class_score_cuts
from geograph_cli.mapping.input import read_map_input
from geograph_cli.mapping.layers import map_layers
from geograph_cli.mapping.localize import localise_detections
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.run import run_map, track_smoothed, with_gps_sigma
from geograph_cli.mapping.store import PartialStore
from geograph_cli.model.loading import load_model


def detect_once(model: Path, data: Path, split: str | None, cache: Path | None,
                score_thr: float = 0.3) -> tuple:
    """(loaded model, map input, MapImages, detection chunks) of a split (None: all
    images); the chunks come from cache when it exists, else are made and saved there."""
    loaded = load_model(model, torch.device("cpu"))
    inputs = read_map_input(data, split, None, None, None)
    images = MapImages.from_records(inputs.records, inputs.paths,
                                    loaded.config.detector.image_size)
    if cache is not None and cache.exists():
        chunks = pickle.loads(cache.read_bytes())
    else:
        detector = BatchDetector(loaded.model, score_thr, 0.5, None)
        chunks = list(detect_images(detector, images, list(range(len(images))), 4, 0, 10**9))
        if cache is not None:
            cache.write_bytes(pickle.dumps(chunks))
    return loaded, inputs, images, chunks


def map_result(loaded, inputs, images, chunks, fields: dict,  # noqa: ANN001, ANN201
               scorer_for=None):  # noqa: ANN001
    """The MapResult of the map made from cached detections with MapOptions(**fields).

    scorer_for(table, frame) -> EdgeScorer replaces the model's edge scorer (None: the
    model's GNN), as ``run_map`` allows. The images' poses are track-smoothed first as
    ``map_run`` does (MapOptions.smooth_track). fields may hold "refine" and
    "score_share" (the module notes)."""
    net, cfg = loaded.model, loaded.config
    fields = dict(fields)
    knobs = ExitStack()
    if "refine" in fields:
        weights = fields.pop("refine")
        base = map_run_module.refine_options
        knobs.enter_context(mock.patch.object(
            map_run_module, "refine_options", lambda o: replace(base(o), **weights)))
    if "score_share" in fields:
        knobs.enter_context(mock.patch.object(
            map_run_module, "class_score_cuts",
            partial(class_score_cuts, share=fields.pop("score_share"))))
    fields.setdefault("gps_sigma_m", None)  # `geograph map --gps-sigma auto`
    options, _ = with_gps_sigma(images, MapOptions(**fields).for_model(cfg))
    images = track_smoothed(images, options)
    if scorer_for is None:
        def scorer_for(table, frame):  # noqa: ANN001, ANN202
            return ModelEdgeScorer(net, images, table, frame)
    with knobs, tempfile.TemporaryDirectory() as tmp:
        store = PartialStore(Path(tmp) / "partial")
        store.open({"sweep": 1}, False)
        return run_map(images, inputs.scenes, loaded.classes, lambda _: iter(chunks),
                       scorer_for,
                       lambda table, frame: localise_detections(net, images, table, frame),
                       store, options, cfg.detector.fpn_channels)


def map_variant(loaded, inputs, images, chunks, fields: dict):  # noqa: ANN001, ANN201
    """The objects layer (GeoDataFrame) of the map made from cached detections with
    MapOptions(**fields)."""
    return map_layers(map_result(loaded, inputs, images, chunks, fields))["objects"]


def score_objects(objects, truth, model: Path):  # noqa: ANN001, ANN201
    """``geograph eval --haversine``'s MapMetrics of an objects layer against the truth."""
    pred = PredictedObjects(objects.geometry.y.to_numpy(), objects.geometry.x.to_numpy(),
                            objects["score"].to_numpy(), model)
    return evaluate_map(pred, truth).metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--split", default="val", help="a split, or 'all'")
    ap.add_argument("--variants", required=True, help="JSON: name -> MapOptions fields")
    ap.add_argument("--cache", type=Path, help="detections pickle (made if missing)")
    ap.add_argument("--score-thr", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    split = None if args.split == "all" else args.split
    loaded, inputs, images, chunks = detect_once(args.model, args.data, split, args.cache,
                                                 args.score_thr)
    truth = truth_objects(PreparedDataset.open(args.data), split)
    print("| variant | objects | per true | duplicates | P/R/F1 @2 m | @4 m | @8 m | AP@4 m "
          "| MAE / median m |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, fields in json.loads(args.variants).items():
        t0 = time.perf_counter()
        m = score_objects(map_variant(loaded, inputs, images, chunks, fields), truth,
                          args.model)
        by = {t.max_dist_m: t for t in m.thresholds}
        prf = " | ".join(f"{by[d].precision:.2f}/{by[d].recall:.2f}/{by[d].f1:.2f}"
                         for d in (2.0, 4.0, 8.0))
        print(f"| {name} | {m.n_pred} | {m.objects_per_true:.2f} | {m.duplicates} | {prf} "
              f"| {by[4.0].average_precision:.2f} | {m.error.mean_m:.2f} / "
              f"{m.error.median_m:.2f} |  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
