"""A model on a split's scenes against the truth (``geograph eval --model``).

A SceneEvaluator collects, over a split: every view's detections against its boxes
(detection mAP@0.5), every scene's edge scores against the instances the detections
matched (re-ID mAP and edge P/R/F1, metrics.reid), how the final objects group those
detections (pairwise clustering P/R/F1), and every predicted object's position against
the true object it stands for (geo error, haversine metres).

``evaluate_model`` runs a loaded GeoGraph model (model.loading) and optionally the
geometry-only baseline (evaluation.baselines) over a split's scenes into SceneEvaluators.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame, haversine_m
from geograph_cli.metrics.detection import box_iou_np, coco_map, evaluate_detections
from geograph_cli.metrics.geo import (
    error_stats,
)
from geograph_cli.metrics.reid import SceneEdges, edge_prf, reid_metrics, scene_edges
from geograph_cli.model.batch import SceneBatch

if TYPE_CHECKING:  # heavy (torch, geopandas) modules load when a model is evaluated
    import torch

    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.data.records import SceneRecord
    from geograph_cli.model.loading import LoadedModel

MATCH_IOU = 0.5


def match_detections(boxes: np.ndarray, scores: np.ndarray, gt_boxes: np.ndarray,
                     iou_threshold: float = MATCH_IOU) -> np.ndarray:
    """Greedy score-order matching of detections (n, 4) to ground truth (g, 4), xyxy.

    Returns (n,) the matched ground-truth index, -1 for none; each ground truth takes at
    most one detection, the highest-scoring one that overlaps it by iou_threshold.
    """
    out = np.full(len(boxes), -1, dtype=int)
    if len(boxes) == 0 or len(gt_boxes) == 0:
        return out
    iou = box_iou_np(boxes, gt_boxes)
    taken = np.zeros(len(gt_boxes), dtype=bool)
    for d in np.argsort(-np.asarray(scores), kind="stable"):
        cand = np.where(taken, -1.0, iou[d])
        g = int(np.argmax(cand))
        if cand[g] >= iou_threshold:
            out[d] = g
            taken[g] = True
    return out


@dataclass
class SceneEvaluator:
    """Accumulates detections, edges and positions over scenes; summary() scores them."""

    num_classes: int
    class_names: list[str]
    edge_threshold: float = 0.5
    coco: bool = False  # also AP@[.5:.95] in summary() (ten matchings: not for every validation)
    predictions: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    truths: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    edges: list[SceneEdges] = field(default_factory=list)
    # The clustering as 0/1 edges (1: one object), scored like edges: pairwise P/R/F1.
    groupings: list[SceneEdges] = field(default_factory=list)
    n_objects_seen: int = 0  # predicted objects holding a matched detection
    n_true_seen: int = 0  # true objects with a matched detection
    # Per true object seen in a scene: the predicted objects holding its detections.
    objects_of_true: list[int] = field(default_factory=list)
    geo_errors_m: list[float] = field(default_factory=list)
    # (pred_lat, pred_lon, true_lat, true_lon) degrees of each scored object, for plots.
    geo_pairs: list[tuple[float, float, float, float]] = field(default_factory=list)

    def add_detections(self, batch: SceneBatch, views: list[int], view_of_det: np.ndarray,
                       boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray) -> None:
        """Detections (d,) of the given views (global view indices) for detection mAP."""
        for v in views:
            at = view_of_det == v
            self.predictions.append((boxes[at].reshape(-1, 4), scores[at], labels[at]))
            self.truths.append((batch.boxes[v].cpu().numpy().reshape(-1, 4),
                                batch.labels[v].cpu().numpy(), batch.difficult[v].cpu().numpy()))

    def add_association(self, batch: SceneBatch, scene: int, views: list[int],
                        view_of_det: np.ndarray, boxes: np.ndarray, scores: np.ndarray,
                        edge_scores: np.ndarray, object_id: np.ndarray, object_lat: np.ndarray,
                        object_lon: np.ndarray) -> None:
        """One scene's re-identification: detections (d,), edge scores (d, d), object ids
        (d,) and object positions (k,) in degrees."""
        det_object = np.full(len(boxes), -1, dtype=int)
        truth_latlon: dict[int, tuple[float, float]] = {}
        frame = LocalFrame(*(float(v) for v in batch.scene_origin[scene].tolist()))
        for v in views:
            at = np.flatnonzero(view_of_det == v)
            gt_ids = batch.instance_ids[v].cpu().numpy()
            matched = match_detections(boxes[at], scores[at],
                                       batch.boxes[v].cpu().numpy().reshape(-1, 4))
            ok = matched >= 0
            det_object[at[ok]] = gt_ids[matched[ok]]
            local = batch.obj_local[v].cpu().numpy().reshape(-1, 2)
            for g, inst in enumerate(gt_ids):
                if inst >= 0 and np.isfinite(local[g]).all():
                    lat, lon = frame.to_geo(local[g, 0], local[g, 1])
                    truth_latlon[int(inst)] = (float(lat), float(lon))
        if len(boxes):
            self.edges.append(scene_edges(edge_scores, det_object, view_of_det,
                                          self.edge_threshold))
            self._add_grouping(det_object, np.asarray(object_id), view_of_det)
        self._add_positions(det_object, object_id, object_lat, object_lon, truth_latlon)

    def _add_grouping(self, det_object: np.ndarray, object_id: np.ndarray,
                      view_of_det: np.ndarray) -> None:
        """Cross-view pairs of detections: same true object vs put in one object."""
        together = (object_id[:, None] == object_id[None, :]).astype(float)
        self.groupings.append(scene_edges(together, det_object, view_of_det, 0.5))
        matched = det_object >= 0
        self.n_objects_seen += len(np.unique(object_id[matched]))
        self.n_true_seen += len(np.unique(det_object[matched]))
        for true in np.unique(det_object[matched]):
            self.objects_of_true.append(len(np.unique(object_id[det_object == true])))

    def _add_positions(self, det_object: np.ndarray, object_id: np.ndarray,
                       object_lat: np.ndarray, object_lon: np.ndarray,
                       truth_latlon: dict[int, tuple[float, float]]) -> None:
        """Error of each predicted object against the true object most of its detections
        matched; each true object scored once (by its best-supported prediction)."""
        best: dict[int, tuple[int, float, int]] = {}
        for k in range(len(object_lat)):
            ids = det_object[(object_id == k) & (det_object >= 0)]
            ids = ids[np.isin(ids, list(truth_latlon))]
            if len(ids) == 0:
                continue
            values, counts = np.unique(ids, return_counts=True)
            inst = int(values[np.argmax(counts)])
            lat, lon = truth_latlon[inst]
            err = float(haversine_m(object_lat[k], object_lon[k], lat, lon))
            support = int(counts.max())
            if inst not in best or support > best[inst][0]:
                best[inst] = (support, err, k)
        for inst, (_, err, k) in best.items():
            self.geo_errors_m.append(err)
            self.geo_pairs.append((float(object_lat[k]), float(object_lon[k]),
                                   *truth_latlon[inst]))

    def summary(self) -> dict[str, float]:
        """det_map, det_ap_<class>, reid_map, edge_precision/recall/f1,
        cluster_precision/recall/f1, objects_per_true, geo error stats."""
        out: dict[str, float] = {}
        det = evaluate_detections(self.predictions, self.truths, self.num_classes)
        out["det_map"] = float(det.map)
        if self.coco:
            out["det_map_50_95"] = float(coco_map(self.predictions, self.truths,
                                                  self.num_classes).map)
        for name, ap in zip(self.class_names, det.ap_per_class, strict=False):
            out[f"det_ap_{name}"] = float(ap)
        reid = reid_metrics(self.edges, self.edge_threshold) if self.edges else None
        # NaN, not absent, when no scene had a detection: the run is scored, badly.
        out["reid_map"] = float(reid.map_pooled) if reid else float("nan")
        out["edge_precision"] = float(reid.edges.precision) if reid else float("nan")
        out["edge_recall"] = float(reid.edges.recall) if reid else float("nan")
        out["edge_f1"] = float(reid.edges.f1) if reid else float("nan")
        grouping = edge_prf(self.groupings, 0.5) if self.groupings else None
        out["cluster_precision"] = grouping.precision if grouping else float("nan")
        out["cluster_recall"] = grouping.recall if grouping else float("nan")
        out["cluster_f1"] = grouping.f1 if grouping else float("nan")
        out["objects_per_true"] = (self.n_objects_seen / self.n_true_seen
                                   if self.n_true_seen else float("nan"))
        geo = error_stats(np.asarray(self.geo_errors_m, dtype=float))
        out["geo_mae_m"] = geo.mean_m
        out["geo_median_m"] = geo.median_m
        out["geo_p90_m"] = geo.p90_m
        out["geo_matched"] = float(geo.n)
        return out

    def edge_curve(self) -> tuple[np.ndarray, np.ndarray]:
        """Pooled re-ID precision and recall (K,) as the edge threshold falls (ties cut
        together, the contamination rule of metrics.reid)."""
        if not self.edges:
            return np.zeros(0), np.zeros(0)
        scores = np.concatenate([e.scores for e in self.edges])
        is_tp = np.concatenate([e.is_tp for e in self.edges])
        n_pos = sum(e.n_positive for e in self.edges)
        order = np.argsort(-scores, kind="stable")
        scores, tp = scores[order], np.cumsum(is_tp[order])
        cut = np.flatnonzero(np.append(np.diff(scores) != 0, True)) if len(scores) else \
            np.zeros(0, dtype=int)
        precision = tp[cut] / (cut + 1)
        recall = tp[cut] / n_pos if n_pos else np.zeros(len(cut))
        return precision, recall


# --- a model on a split (geograph eval --model) -----------------------------------------


def load_eval_model(run: Path, device: torch.device | None = None) -> LoadedModel:
    """A run folder or checkpoint -> its model on device (default the CPU; model.loading):
    a GeoGraph run, or a detector-only run (scored on detection alone)."""
    from geograph_cli.model.loading import load_model

    return load_model(run, device)


def is_detector_only(loaded: LoadedModel) -> bool:
    """Whether a loaded model is a detector-stage run (no GNN, no geo net)."""
    from geograph_cli.model.checkpoint import DETECTOR_KIND

    return loaded.kind == DETECTOR_KIND


def split_scenes(dataset: PreparedDataset, split: str | None) -> list[SceneRecord]:
    """The scenes of a split that have images; DataError when there are none."""
    scenes = [s for s in dataset.scenes_in(split) if s.image_ids]
    if not scenes:
        known = sorted({s.split for s in dataset.scenes})
        raise DataError(f"no scenes in split {split!r} (splits here: "
                        f"{', '.join(known) or 'none'}; run geograph group)", path=dataset.root)
    return scenes


@dataclass
class ModelEvaluation:
    """Evaluators by method name ('ours', 'geometry') and what was run."""

    evaluators: dict[str, SceneEvaluator]
    n_scenes: int
    n_views: int
    views: int | None


def evaluate_model(loaded: LoadedModel, dataset: PreparedDataset, split: str | None,
                   views: int | None = None, score_thr: float = 0.3,
                   cluster: str | None = None, scenes_per_batch: int = 2,
                   edge_thr: float | None = None,
                   geometry: bool = False, progress: Callable[[int, int], None] | None = None
                   ) -> ModelEvaluation:
    """Run a model on a split's scenes (each cut to its first ``views`` images) and score it.

    Detection mAP uses every decoded detection (the whole score range); re-ID and geo error
    use the detections kept at score_thr, clustered with ``cluster`` ('cc' | 'cannot_link',
    default the model's) at edge score ``edge_thr`` (default the model's), which is also
    the re-ID metrics' threshold. With geometry, the geometry-only baseline (evaluation.baselines)
    re-associates the same detections from bearings alone and is scored beside it.
    A detector-only model is scored on detection alone (its re-ID and geo figures are NaN).
    """
    import torch

    from geograph_cli.evaluation.baselines import geometry_association
    from geograph_cli.model.detector import DetectionDecoder
    from geograph_cli.model.geograph import infer_scenes, scene_views
    from geograph_cli.training.samples import AugmentConfig, SceneDataset, collate_scenes

    model, cfg = loaded.model, loaded.config
    detector_only = is_detector_only(loaded)
    det_cfg = cfg if detector_only else cfg.detector
    shared = set(loaded.classes) & set(dataset.classes)
    if not shared:
        raise DataError(f"the dataset's classes ({', '.join(dataset.classes) or 'none'}) "
                        f"share none with the model's ({', '.join(loaded.classes)})",
                        path=dataset.root)
    scenes = split_scenes(dataset, split)
    data = SceneDataset(scenes, dataset.cameras, dataset.annotations, dataset.image_path,
                        loaded.classes, det_cfg.image_size, AugmentConfig.off(),
                        max_views=views)
    loader = torch.utils.data.DataLoader(data, batch_size=scenes_per_batch, shuffle=False,
                                         num_workers=0, collate_fn=collate_scenes)
    geometry = geometry and not detector_only
    names = ["ours"] + (["geometry"] if geometry else [])
    if edge_thr is None:
        edge_thr = 0.5 if detector_only else cfg.edge_threshold
    evaluators = {n: SceneEvaluator(det_cfg.num_classes, loaded.classes, edge_thr, coco=True)
                  for n in names}
    decoder = DetectionDecoder(det_cfg)
    detector = model if detector_only else model.detector
    seen_images: set[str] = set()
    done = n_views = 0
    device = next(model.parameters()).device
    with torch.no_grad():
        for batch in loader:
            batch = batch.to(device)
            n_views += batch.num_views
            _add_unseen_detections(evaluators["ours"], batch,
                                   decoder(detector(batch.images)), seen_images)
            done += batch.num_scenes
            if progress is not None:
                progress(done, len(scenes))
            if detector_only:
                continue
            results = infer_scenes(model, batch, score_thr=score_thr, edge_thr=edge_thr,
                                   cluster=cluster)
            for scene_views_, r in zip(scene_views(batch), results, strict=True):
                evaluators["ours"].add_association(
                    batch, r.scene, scene_views_, r.view, r.boxes, r.scores, r.edge_scores,
                    r.object_id, r.object_lat, r.object_lon)
                if geometry:
                    g = geometry_association(batch, r.view, r.boxes)
                    evaluators["geometry"].add_association(
                        batch, r.scene, scene_views_, r.view, r.boxes, r.scores,
                        g.edge_scores, g.object_id, g.object_lat, g.object_lon)
    if geometry:
        # Same detector, same detections: the baseline differs in association only.
        evaluators["geometry"].predictions = evaluators["ours"].predictions
        evaluators["geometry"].truths = evaluators["ours"].truths
    return ModelEvaluation(evaluators, len(scenes), n_views, views)


def _add_unseen_detections(evaluator: SceneEvaluator, batch: SceneBatch, detections: list[Any],
                           seen_images: set[str]) -> None:
    """Detections of the batch's views whose image was not scored yet: overlapping scenes
    share images, and detection mAP counts each image once."""
    import torch

    views = []
    for v, image_id in enumerate(batch.image_ids):  # a batch may hold an image twice too
        if image_id not in seen_images:
            seen_images.add(image_id)
            views.append(v)
    if not views:
        return
    view_of_det = np.concatenate([np.full(len(detections[v].scores), v) for v in views])
    evaluator.add_detections(
        batch, views, view_of_det,
        torch.cat([detections[v].boxes for v in views]).cpu().numpy().reshape(-1, 4),
        torch.cat([detections[v].scores for v in views]).cpu().numpy(),
        torch.cat([detections[v].labels for v in views]).cpu().numpy())
