"""Scoring model output against ground truth, scene by scene: the paper's three metrics.

A SceneEvaluator collects, over a split: every view's detections against its boxes
(detection mAP@0.5), every scene's edge scores against the instances the detections
matched (re-ID mAP and edge P/R/F1, metrics.reid), and every predicted object's position
against the true object it stands for (geo error, haversine metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geograph_cli.engine.batch import SceneBatch
from geograph_cli.geometry import LocalFrame, haversine_m
from geograph_cli.metrics.detection import box_iou_np, evaluate_detections
from geograph_cli.metrics.reid import SceneEdges, reid_metrics, scene_edges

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
    predictions: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    truths: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    edges: list[SceneEdges] = field(default_factory=list)
    geo_errors_m: list[float] = field(default_factory=list)
    n_objects: int = 0
    n_true_objects: int = 0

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
        self.n_true_objects += len(truth_latlon)
        if len(boxes):
            self.edges.append(scene_edges(edge_scores, det_object, view_of_det,
                                          self.edge_threshold))
        self._add_positions(det_object, object_id, object_lat, object_lon, truth_latlon)

    def _add_positions(self, det_object: np.ndarray, object_id: np.ndarray,
                       object_lat: np.ndarray, object_lon: np.ndarray,
                       truth_latlon: dict[int, tuple[float, float]]) -> None:
        """Error of each predicted object against the true object most of its detections
        matched; each true object scored once (by its best-supported prediction)."""
        self.n_objects += len(object_lat)
        best: dict[int, tuple[int, float]] = {}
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
                best[inst] = (support, err)
        self.geo_errors_m.extend(err for _, err in best.values())

    def summary(self) -> dict[str, float]:
        """det_map, det_ap_<class>, reid_map, edge_precision/recall/f1, geo error stats."""
        out: dict[str, float] = {}
        det = evaluate_detections(self.predictions, self.truths, self.num_classes)
        out["det_map"] = float(det.map)
        for name, ap in zip(self.class_names, det.ap_per_class, strict=False):
            out[f"det_ap_{name}"] = float(ap)
        reid = reid_metrics(self.edges, self.edge_threshold) if self.edges else None
        # NaN, not absent, when no scene had a detection: the run is scored, badly.
        out["reid_map"] = float(reid.map_pooled) if reid else float("nan")
        out["edge_precision"] = float(reid.edges.precision) if reid else float("nan")
        out["edge_recall"] = float(reid.edges.recall) if reid else float("nan")
        out["edge_f1"] = float(reid.edges.f1) if reid else float("nan")
        errs = np.asarray(self.geo_errors_m, dtype=float)
        out["geo_mae_m"] = float(errs.mean()) if len(errs) else float("nan")
        out["geo_median_m"] = float(np.median(errs)) if len(errs) else float("nan")
        out["geo_p90_m"] = float(np.percentile(errs, 90)) if len(errs) else float("nan")
        out["geo_matched"] = float(len(errs))
        return out
