"""The training stages: the detector alone, GeoGraph end to end, and the association alone.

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
    DetectorOutput,
    EfficientDetNet,
    load_backbone_weights,
)
from geograph_cli.model.geograph import (
    GeoGraphConfig,
    GeoGraphModel,
    geograph_losses,
    infer_scenes,
    recluster_scene,
    scene_views,
)
from geograph_cli.model.transfer import transferred_detector_state
from geograph_cli.training.calibration import PlattFit, calibrated_config, fit_scene_edges

log = logging.getLogger(__name__)

ASSOCIATION_STAGE = "association"
# What `geograph train --stage` accepts: the detector alone, everything end to end, or the
# association (GNN, edge head, geo net) on a frozen detector from --init-detector.
TRAIN_STAGES = ("all", "detector", ASSOCIATION_STAGE)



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

    def init_detector(self, ckpt: Checkpoint, source: str) -> list[str]:
        """Start from a trained detector (a detector or GeoGraph run): every layer, and the
        class head's rows of the classes both know (model.transfer); returns those."""
        state, shared = transferred_detector_state(ckpt, source, self.config, self.classes,
                                                   self._model.state_dict())
        self._model.load_state_dict(state)
        return shared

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
    (docs/design.md: why not re-ID mAP).
    """

    model_kind = GEOGRAPH_KIND
    best_metric = "det_cluster_mean"

    def __init__(self, config: GeoGraphConfig, classes: list[str], weights: str | None = None,
                 load_weights: bool = True, seed: int = 0, calibrate_edges: bool = False
                 ) -> None:
        self.config = config
        self.classes = classes
        self.calibrate_edges = calibrate_edges
        self._model = GeoGraphModel(config)
        if load_weights:
            load_backbone_weights(self._model.detector, config.detector, weights)
        self._loss = _GeoGraphLossModule(self._model, seed)

    def init_detector(self, ckpt: Checkpoint, source: str) -> list[str]:
        """Start from a detector-only run's weights (same detector config and classes
        required); returns the classes carried over (all of them)."""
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
        return list(self.classes)

    def set_config(self, config: GeoGraphConfig) -> None:
        """A new config for the same weights (e.g. a new edge calibration)."""
        self.config = config
        self._model.config = config

    def validate(self, batches: Iterator[SceneBatch], device: torch.device) -> dict[str, float]:
        """Detection mAP over the whole score range, as the paper reports it; re-ID,
        clustering and geo error at the inference settings a map is made with; with
        calibrate_edges, the edge calibration is refitted on these scenes first
        (training.calibration) and those figures are under it."""
        decoder = DetectionDecoder(self.config.detector)
        det_evaluator = SceneEvaluator(self.config.detector.num_classes, self.classes)
        scenes: list[tuple[SceneBatch, list[Any]]] = []
        for batch in batches:
            batch = batch.to(device)
            output = self._model.detector(batch.images)  # one forward for both
            add_detections(det_evaluator, batch, decoder(output))
            scenes.append((batch.without_images(), infer_scenes(self._model, batch,
                                                                output=output)))
        if self.calibrate_edges:
            fit = fit_scene_edges(self._association(scenes).edges)
            self.set_config(calibrated_config(self.config, fit))
            scenes = [(batch, [self._recalibrated(batch, r, fit) for r in results])
                      for batch, results in scenes]
        metrics = det_evaluator.summary()
        association = self._association(scenes).summary()
        metrics.update({k: v for k, v in association.items() if not k.startswith("det_")})
        metrics["edge_logit_scale"] = self.config.edge_logit_scale
        metrics["edge_logit_bias"] = self.config.edge_logit_bias
        metrics["det_cluster_mean"] = float(
            np.nansum([metrics["det_map"], metrics["cluster_f1"]])) / 2
        return metrics

    def _association(self, scenes: list[tuple[SceneBatch, list[Any]]]) -> SceneEvaluator:
        evaluator = SceneEvaluator(self.config.detector.num_classes, self.classes,
                                   self.config.edge_threshold)
        for batch, results in scenes:
            for views, r in zip(scene_views(batch), results, strict=True):
                evaluator.add_association(batch, r.scene, views, r.view, r.boxes, r.scores,
                                          r.edge_scores, r.object_id, r.object_lat,
                                          r.object_lon)
        return evaluator

    def _recalibrated(self, batch: SceneBatch, result: Any, fit: PlattFit) -> Any:
        origin = tuple(float(v) for v in batch.scene_origin[result.scene].tolist())
        return recluster_scene(result, fit.apply(result.edge_scores), origin,  # type: ignore[arg-type]
                               self.config.edge_threshold, self.config.cluster)


class _AssociationLossModule(nn.Module):
    """The association losses on a frozen detector. With cache_outputs (only when the
    training images are not augmented, so an image always gives the same input), the
    detector's output for each image is kept after its first forward: later epochs run
    the GNN and geo net alone (about 0.7 MB a view at 512x256, in memory)."""

    def __init__(self, model: GeoGraphModel, seed: int, cache_outputs: bool = False) -> None:
        super().__init__()
        self.model = model
        self.generator = torch.Generator().manual_seed(seed)
        self.cache: dict[str, DetectorOutput] | None = {} if cache_outputs else None

    def detector_output(self, batch: SceneBatch) -> DetectorOutput:
        # The Trainer puts the whole model in train mode each epoch; the frozen detector
        # must keep its BatchNorm statistics and run without drop-path.
        self.model.detector.eval()
        if self.cache is None:
            with torch.no_grad():
                return self.model.detector(batch.images)
        missing = [i for i, name in enumerate(batch.image_ids) if name not in self.cache]
        if missing:
            with torch.no_grad():
                out = self.model.detector(batch.images[missing])
            for row, i in enumerate(missing):
                self.cache[batch.image_ids[i]] = DetectorOutput(
                    [f[row] for f in out.features], out.cls_logits[row], out.box_deltas[row])
        views = [self.cache[name] for name in batch.image_ids]
        return DetectorOutput(
            [torch.stack([v.features[level] for v in views])
             for level in range(len(views[0].features))],
            torch.stack([v.cls_logits for v in views]),
            torch.stack([v.box_deltas for v in views]))

    def forward(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        losses = geograph_losses(self.model, batch, self.generator,
                                 output=self.detector_output(batch))
        cfg = self.model.config
        total = cfg.reid_weight * losses["reid"] + cfg.geo_weight * losses["geo"]
        return {"reid": losses["reid"], "geo": losses["geo"], "total": total}


class AssociationTask(GeoGraphTask):
    """Stage 'association': the GNN, edge head and geo net on a frozen, trained detector.

    The detector (from --init-detector) runs forward only, in eval mode, so a step costs
    a fraction of an end-to-end one and the detector keeps what it learnt; validated like
    stage 'all', the best checkpoint maximises the clustering's pairwise F1 (the detector,
    and so detection mAP, does not change).
    """

    best_metric = "cluster_f1"

    def __init__(self, config: GeoGraphConfig, classes: list[str], weights: str | None = None,
                 load_weights: bool = True, seed: int = 0, cache_outputs: bool = False,
                 calibrate_edges: bool = False) -> None:
        super().__init__(config, classes, weights, load_weights, seed, calibrate_edges)
        for p in self._model.detector.parameters():
            p.requires_grad_(False)
        self._loss = _AssociationLossModule(self._model, seed, cache_outputs)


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
               weights: str | None = None, load_weights: bool = True, seed: int = 0,
               stage: str = "all", cache_outputs: bool = False, calibrate_edges: bool = False
               ) -> DetectorTask | GeoGraphTask:
    """A task from a checkpoint's model kind and config dict (and its training stage;
    cache_outputs: AssociationTask's, for unaugmented training; calibrate_edges: refit the
    edge calibration at every validation)."""
    if kind == DETECTOR_KIND:
        return DetectorTask(DetectorConfig.from_dict(model_config), classes, weights,
                            load_weights)
    if kind == GEOGRAPH_KIND:
        config = GeoGraphConfig.from_dict(model_config)
        if stage == ASSOCIATION_STAGE:
            return AssociationTask(config, classes, weights, load_weights, seed, cache_outputs,
                                   calibrate_edges)
        return GeoGraphTask(config, classes, weights, load_weights, seed, calibrate_edges)
    raise RunError(f"unknown model kind {kind!r} in checkpoint")
