"""Shared pieces of the map tests: tiny models, a synthetic street, a truth detector and an
oracle edge scorer (so Stages B and C are tested on real synthetic geometry)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from geograph_cli.data.grouping import group_cameras
from geograph_cli.data.index import PreparedDataset
from geograph_cli.mapping.detect import DetectChunk, DetectionTable, MapImages
from geograph_cli.mapping.localize import localise_detections
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.result import MapResult
from geograph_cli.mapping.run import run_map
from geograph_cli.mapping.store import PartialStore
from geograph_cli.model.checkpoint import Checkpoint, save_checkpoint
from geograph_cli.model.config import detector_preset
from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel

FEATURES = 16


def tiny_model(num_classes: int = 1, image_hw: tuple[int, int] = (128, 256)) -> GeoGraphModel:
    """A random-weights GeoGraph model small enough for a test (its geo net starts at zero,
    so its positions are the flat-ground projections)."""
    torch.manual_seed(0)
    det = replace(detector_preset("cpu", num_classes=num_classes, image_size=image_hw),
                  fpn_channels=FEATURES, fpn_cells=1, head_repeats=1, pretrained=False,
                  nms_pre_topk=300, nms_max_detections=8)
    return GeoGraphModel(GeoGraphConfig(detector=det, gnn_hidden=16)).eval()


def save_tiny_checkpoint(path: Path, model: GeoGraphModel, classes: list[str],
                         kind: str = "geograph") -> Path:
    state = model.state_dict() if kind == "geograph" else model.detector.state_dict()
    config = model.config.to_dict() if kind == "geograph" else model.config.detector.to_dict()
    save_checkpoint(path, Checkpoint(kind, config, state, classes=classes))
    return path


def synth_data(root: Path, cameras: int, width: int, height: int, seed: int,
               gps_noise: float = 0.0, heading_noise: float = 0.0) -> Path:
    """A prepared synthetic street (exact poses unless noise is asked for, no distractors)
    under root/data."""
    from geograph_cli.cli.main import run

    for args in (["synth", root / "world", "--cameras", str(cameras), "--width", str(width),
                  "--height", str(height), "--seed", str(seed), "--gps-noise", str(gps_noise),
                  "--heading-noise", str(heading_noise), "--distractors", "0",
                  "--val-fraction", "0",
                  "--test-fraction", "0"],
                 ["prepare", root / "world", "--out", root / "data"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    return root / "data"


class TruthRun:
    """Stage A from the annotations (one detection per true box) and an oracle GNN."""

    def __init__(self, data_dir: Path, views: int = 4, radius_m: float = 30.0) -> None:
        self.data = PreparedDataset.open(data_dir)
        cams = sorted(self.data.cameras.values(), key=lambda c: c.image_id)
        self.model = tiny_model(image_hw=(cams[0].height, cams[0].width))
        self.images = MapImages.from_records(cams, [self.data.image_path(c.image_id)
                                                    for c in cams],
                                             (cams[0].height, cams[0].width))
        index = {c.image_id: k for k, c in enumerate(cams)}
        self.scenes = [[index[i] for i in s.image_ids]
                       for s in group_cameras(cams, radius_m=radius_m, views=views)]
        rows = [(index[a.image_id], a) for c in cams for a in self.data.annotations[c.image_id]]
        self.instance = np.array([a.instance_id for _, a in rows], dtype=np.int64)
        boxes = np.array([a.box for _, a in rows], dtype=np.float32).reshape(-1, 4)
        self.table = DetectionTable(
            np.array([i for i, _ in rows], dtype=np.int64), boxes, boxes.copy(),
            np.ones(len(rows), np.float32), np.zeros(len(rows), np.int64),
            np.zeros((len(rows), FEATURES), np.float16))
        self.truth = {a.instance_id: (a.obj_lat, a.obj_lon) for _, a in rows}
        self.scorer_calls = 0
        self.detect_calls = 0
        self.fail_after: int | None = None

    def detect(self, indices: list[int]):  # noqa: ANN201 - a generator of DetectChunks
        self.detect_calls += 1
        keep = np.isin(self.table.image, indices)
        yield DetectChunk(np.asarray(indices, np.int64),
                          DetectionTable(*(getattr(self.table, f)[keep] for f in
                                           ("image", "boxes_model", "boxes_image", "score",
                                            "label", "features"))), [])

    def scorer_for(self, table: DetectionTable, frame: object):  # noqa: ANN201
        # The table a run rebuilds has the same rows as ours (sorted by image already).
        assert np.array_equal(table.image, self.table.image)

        def score(scenes: list[np.ndarray]) -> list[np.ndarray]:
            self.scorer_calls += 1
            if self.fail_after is not None and self.scorer_calls > self.fail_after:
                raise KeyboardInterrupt("injected interruption")
            out = []
            for dets in scenes:
                inst = self.instance[dets]
                out.append((inst[:, None] == inst[None, :]).astype(float))
            return out

        return score

    def localise(self, table: DetectionTable, frame: object):  # noqa: ANN201
        return localise_detections(self.model, self.images, table, frame)  # type: ignore[arg-type]

    def run(self, store_dir: Path, resume: bool = False, scene_batch: int = 4,
            merge_radius_m: float = 1.5, **options: object) -> MapResult:
        """run_map with MapOptions(scene_batch, merge_radius_m, **options); the truth boxes
        are kept as they are (nested_overlap 1: occluded trees' boxes may be nested) and
        the oracle alone scores pairs (edges 'gnn')."""
        options.setdefault("nested_overlap", 1.0)
        options.setdefault("edges", "gnn")
        store = PartialStore(store_dir)
        store.open({"test": 1}, resume)
        return run_map(self.images, self.scenes, ["tree"], self.detect, self.scorer_for,
                       self.localise, store,
                       MapOptions(scene_batch=scene_batch, merge_radius_m=merge_radius_m,
                                  **options),  # type: ignore[arg-type]
                       FEATURES)
