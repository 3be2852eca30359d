"""The two training stages: the detector alone, and GeoGraph end to end.

Each is a TrainTask for training.loop.Trainer: it owns its model, a loss module whose
forward(batch) returns named losses (the module DistributedDataParallel wraps), and its
validation on a split.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import nn

from geograph_cli.errors import RunError
from geograph_cli.evaluation.scene import SceneEvaluator
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.checkpoint import DETECTOR_KIND, GEOGRAPH_KIND, Checkpoint
from geograph_cli.model.config import DetectorConfig
from geograph_cli.model.detector import (
    DetectionDecoder,
    DetectionLoss,
    EfficientDetNet,
    load_backbone_weights,
)
from geograph_cli.model.geograph import (
    GeoGraphConfig,
    GeoGraphModel,
    geograph_losses,
    infer_scenes,
    scene_views,
)

log = logging.getLogger(__name__)



class _DetectorLossModule(nn.Module):
    def __init__(self, detector: EfficientDetNet, config: DetectorConfig) -> None:
        super().__init__()
        self.detector = detector
        self.loss = DetectionLoss(config)

    def forward(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        out = self.loss(self.detector(batch.images), batch.boxes, batch.labels,
                        ignore=batch.difficult)
        return {"det_cls": out.cls_loss, "det_box": out.box_loss, "total": out.total}


class _Task:
    """What both stages share: the model, its config as data, the loss module."""

    config: DetectorConfig | GeoGraphConfig
    _model: nn.Module
    _loss: nn.Module

    @property
    def model(self) -> nn.Module:
        return self._model

    def model_config(self) -> dict[str, Any]:
        return self.config.to_dict()

    def loss_module(self) -> nn.Module:
        return self._loss


class DetectorTask(_Task):
    """Stage 'detector': EfficientDet alone, validated by detection mAP@0.5."""

    model_kind = DETECTOR_KIND
    best_metric = "det_map"

    def __init__(self, config: DetectorConfig, classes: list[str], weights: str | None = None,
                 load_weights: bool = True) -> None:
        self.config = config
        self.classes = classes
        self._model = EfficientDetNet(config)
        if load_weights:
            load_backbone_weights(self._model, config, weights)
        self._loss = _DetectorLossModule(self._model, config)

    def validate(self, batches: Iterator[SceneBatch], device: torch.device) -> dict[str, float]:
        decoder = DetectionDecoder(self.config)
        evaluator = SceneEvaluator(self.config.num_classes, self.classes)
        for batch in batches:
            batch = batch.to(device)
            detections = decoder(self._model(batch.images))
            add_detections(evaluator, batch, detections)
        return evaluator.summary()


class _GeoGraphLossModule(nn.Module):
    def __init__(self, model: GeoGraphModel, seed: int) -> None:
        super().__init__()
        self.model = model
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        return geograph_losses(self.model, batch, self.generator)


class GeoGraphTask(_Task):
    """Stage 'all': detector + GNN + geo net end to end.

    Validated by detection mAP, re-ID mAP, clustering and geo error; the best checkpoint
    maximises det_cluster_mean, the mean of detection mAP and the clustering's pairwise F1
    (README, "Design": why not re-ID mAP).
    """

    model_kind = GEOGRAPH_KIND
    best_metric = "det_cluster_mean"

    def __init__(self, config: GeoGraphConfig, classes: list[str], weights: str | None = None,
                 load_weights: bool = True, seed: int = 0) -> None:
        self.config = config
        self.classes = classes
        self._model = GeoGraphModel(config)
        if load_weights:
            load_backbone_weights(self._model.detector, config.detector, weights)
        self._loss = _GeoGraphLossModule(self._model, seed)

    def init_detector(self, ckpt: Checkpoint, source: str) -> None:
        """Start from a detector-only run's weights (same detector config required)."""
        if ckpt.model_kind != DETECTOR_KIND:
            raise RunError(f"{source}: --init-detector needs a detector-stage run, "
                           f"this one is {ckpt.model_kind!r}")
        if ckpt.classes and list(ckpt.classes) != list(self.classes):
            # The same count is not enough: label k must mean the same class in both.
            raise RunError(f"{source}: its detector was trained on classes "
                           f"{', '.join(ckpt.classes)}; this dataset has "
                           f"{', '.join(self.classes) or 'none'} (names and order must match)")
        if DetectorConfig.from_dict(ckpt.model_config) != self.config.detector:
            raise RunError(f"{source}: its detector config differs from this run's "
                           "(preset, image size or classes)")
        self._model.detector.load_state_dict(ckpt.model_state)

    def validate(self, batches: Iterator[SceneBatch], device: torch.device) -> dict[str, float]:
        evaluator = SceneEvaluator(self.config.detector.num_classes, self.classes,
                                   self.config.edge_threshold)
        decoder = DetectionDecoder(self.config.detector)
        for batch in batches:
            batch = batch.to(device)
            # Detection mAP over the whole score range, as the paper reports it; re-ID
            # and geo error at the inference settings a map is made with; one forward.
            output = self._model.detector(batch.images)
            add_detections(evaluator, batch, decoder(output))
            results = infer_scenes(self._model, batch, output=output)
            for views, r in zip(scene_views(batch), results, strict=True):
                evaluator.add_association(batch, r.scene, views, r.view, r.boxes, r.scores,
                                          r.edge_scores, r.object_id, r.object_lat,
                                          r.object_lon)
        metrics = evaluator.summary()
        metrics["det_cluster_mean"] = float(
            np.nansum([metrics["det_map"], metrics["cluster_f1"]])) / 2
        return metrics


def add_detections(evaluator: SceneEvaluator, batch: SceneBatch, detections: list[Any]
                   ) -> None:
    """Every view's decoded detections into the evaluator's detection mAP."""
    views = list(range(batch.num_views))
    view_of_det = np.concatenate([np.full(len(d.scores), v) for v, d in enumerate(detections)])
    evaluator.add_detections(
        batch, views, view_of_det,
        torch.cat([d.boxes for d in detections]).cpu().numpy().reshape(-1, 4),
        torch.cat([d.scores for d in detections]).cpu().numpy(),
        torch.cat([d.labels for d in detections]).cpu().numpy())


def build_task(kind: str, model_config: dict[str, Any], classes: list[str],
               weights: str | None = None, load_weights: bool = True, seed: int = 0
               ) -> DetectorTask | GeoGraphTask:
    """A task from a checkpoint's model kind and config dict."""
    if kind == DETECTOR_KIND:
        return DetectorTask(DetectorConfig.from_dict(model_config), classes, weights,
                            load_weights)
    if kind == GEOGRAPH_KIND:
        return GeoGraphTask(GeoGraphConfig.from_dict(model_config), classes, weights,
                            load_weights, seed)
    raise RunError(f"unknown model kind {kind!r} in checkpoint")
