"""What a detector backend and precision do to the results: detection AP@0.5 and the map.

For a trained GeoGraph checkpoint and a prepared DATA split, each variant (a backend and a
precision, e.g. ``openvino:bf16``) runs the split's images through the map's detector
(``mapping.detect.BatchDetector``) for detection AP@0.5 (VOC all-point, difficult boxes
ignored, score threshold 0.05), then maps the split (``map_run``, default options) and
scores the map against the true objects (``evaluate_map_file``: F1 at 2 and 4 m, objects
per true object, mean error). The first variant is the reference: the table also gives
each variant's largest object shift from the reference map's nearest object.

    python benchmarks/backend_quality.py --data DATA --model RUN/best.pt --split val \\
        --variants torch:fp32 onnxruntime:fp32 openvino:fp32 openvino:bf16 torch:bf16
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import evaluate_map_file, read_map_objects
from geograph_cli.geometry import haversine_m
from geograph_cli.mapping.detect import BatchDetector, MapImages, detect_images
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.run import map_run
from geograph_cli.metrics.detection import evaluate_detections
from geograph_cli.model.backends import make_backend
from geograph_cli.model.loading import load_model


def detection_ap(model_path: Path, data: PreparedDataset, split: str, backend: str,
                 precision: str) -> float:
    """AP@0.5 of the map's detector on split's images through one backend."""
    loaded = load_model(model_path)
    net = loaded.model
    runner = make_backend(backend, net.detector, torch.device("cpu"), loaded.path,
                          precision=precision)
    detector = BatchDetector(net, 0.05, 0.5, None, runner)
    cams = sorted((c for c in data.cameras.values() if c.split == split),
                  key=lambda c: c.image_id)
    images = MapImages.from_records(cams, [data.image_path(c.image_id) for c in cams],
                                    tuple(net.config.detector.image_size))
    tables = [chunk.table for chunk in detect_images(detector, images, range(len(cams)), 4,
                                                     1, 10_000)]
    classes = loaded.classes
    predictions, truths = [], []
    for k, cam in enumerate(cams):
        rows = np.concatenate([t.image == k for t in tables]) if tables else np.zeros(0, bool)
        boxes = np.concatenate([t.boxes_image for t in tables])[rows]
        scores = np.concatenate([t.score for t in tables])[rows]
        labels = np.concatenate([t.label for t in tables])[rows]
        predictions.append((boxes, scores, labels))
        anns = data.annotations.get(cam.image_id, [])
        truths.append((np.array([a.box for a in anns], float).reshape(-1, 4),
                       np.array([classes.index(a.class_name) for a in anns], int),
                       np.array([a.difficult for a in anns], bool)))
    return evaluate_detections(predictions, truths, len(classes)).map


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--split", default="val")
    parser.add_argument("--variants", nargs="+",
                        default=["torch:fp32", "openvino:fp32", "openvino:bf16"])
    args = parser.parse_args()
    data = PreparedDataset.open(args.data)
    rows: list[str] = []
    reference = None
    with tempfile.TemporaryDirectory(prefix="backend_quality.") as tmp:
        model = Path(tmp) / args.model.name  # the ONNX cache goes beside this copy
        shutil.copy(args.model, model)
        for variant in args.variants:
            backend, precision = variant.split(":")
            ap = detection_ap(model, data, args.split, backend, precision)
            out = Path(tmp) / f"{backend}_{precision}.gpkg"
            options = replace(MapOptions(), split=args.split, backend=backend,
                              precision=precision)
            map_run(args.data, model, out, options)
            metrics = evaluate_map_file(out, args.data, args.split, 4.0).metrics
            objects = read_map_objects(out)
            shift = float("nan")
            if reference is None:
                reference = objects
            elif len(objects.lat) and len(reference.lat):
                d = haversine_m(objects.lat[:, None], objects.lon[:, None],
                                reference.lat[None, :], reference.lon[None, :])
                shift = float(d.min(axis=1).max())
            if not rows:
                print(f"{args.model} on {args.data} split {args.split}")
                print("| variant | det AP@0.5 | F1@2 m | F1@4 m | objects per tree "
                      "| mean error (m) | objects | largest shift from the first (m) |")
                print("|---|---|---|---|---|---|---|---|")
            rows.append(variant)
            print(f"| {variant} | {ap:.4f} | {metrics.at(2.0).f1:.3f} | "
                  f"{metrics.at(4.0).f1:.3f} | {metrics.objects_per_true:.2f} | "
                  f"{metrics.error.mean_m:.2f} | {len(objects.lat)} | {shift:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
