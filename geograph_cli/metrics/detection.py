"""Detection metrics: VOC AP@0.5 (all-point interpolation) and COCO-style AP@[.5:.95].

Boxes are xyxy pixels, IoU is continuous (no VOC "+1" pixel) and a match needs IoU >= the
threshold. Difficult ground truths are ignored: a detection matched to one is neither a true
nor a false positive, and they do not count towards recall. A class without ground truth has
AP NaN and is left out of the mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geograph_cli.metrics.curves import average_precision

ArrayLike = np.ndarray  # torch tensors are accepted too (converted with np.asarray)
Prediction = tuple[ArrayLike, ArrayLike, ArrayLike]  # boxes (n, 4), scores (n,), labels (n,)
Truth = tuple[ArrayLike, ArrayLike, ArrayLike | None]  # boxes (g, 4), labels (g,), difficult
COCO_THRESHOLDS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))


@dataclass(frozen=True)
class DetectionMetrics:
    """ap_per_class: (K,) AP per class, NaN where a class has no (non-difficult) ground truth;
    map: mean over classes with ground truth (NaN if none); num_gt: (K,) non-difficult counts."""

    ap_per_class: np.ndarray
    map: float
    num_gt: np.ndarray
    iou_threshold: float


@dataclass(frozen=True)
class CocoMetrics:
    """COCO-style AP (101-point interpolation) averaged over IoU 0.50:0.05:0.95.

    map: mean over thresholds and classes; map_50 / map_75 at IoU 0.5 / 0.75;
    ap_per_class: (K,) averaged over thresholds (NaN without ground truth).
    """

    map: float
    map_50: float
    map_75: float
    ap_per_class: np.ndarray


def box_iou_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4), (M, 4) xyxy -> (N, M) IoU, 0 where the union is empty."""
    a = a.reshape(-1, 4).astype(np.float64)
    b = b.reshape(-1, 4).astype(np.float64)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    wh = np.clip(np.minimum(a[:, None, 2:], b[None, :, 2:])
                 - np.maximum(a[:, None, :2], b[None, :, :2]), 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _as_numpy(value: object, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    array = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
    return array.reshape(-1, *shape_tail) if shape_tail else array.reshape(-1)


def _class_pr(predictions: Sequence[Prediction], truths: Sequence[Truth], cls: int,
              iou_threshold: float, duplicates_take_next: bool) -> tuple[np.ndarray,
                                                                        np.ndarray, int]:
    """Recall and precision after each counted detection of one class, and its GT count.

    duplicates_take_next: False is VOC (a detection is judged against its best-overlapping
    ground truth, a duplicate is a false positive); True is COCO (the best still-unmatched
    ground truth).
    """
    records = []  # (score, image, detection)
    gt_boxes, gt_difficult, num_gt = [], [], 0
    for image, (pred, truth) in enumerate(zip(predictions, truths, strict=True)):
        scores = _as_numpy(pred[1]).astype(np.float64)
        labels = _as_numpy(pred[2]).astype(np.int64)
        records += [(float(scores[d]), image, d) for d in np.flatnonzero(labels == cls)]
        t_boxes = _as_numpy(truth[0], (4,))
        t_labels = _as_numpy(truth[1]).astype(np.int64)
        difficult = (np.zeros(len(t_labels), dtype=bool) if truth[2] is None
                     else _as_numpy(truth[2]).astype(bool))
        mine = t_labels == cls
        gt_boxes.append(t_boxes[mine])
        gt_difficult.append(difficult[mine])
        num_gt += int((~difficult[mine]).sum())
    # Highest score first; ties keep image and detection order (deterministic).
    records.sort(key=lambda r: (-r[0], r[1], r[2]))
    taken = [np.zeros(len(g), dtype=bool) for g in gt_boxes]
    outcome = []  # 1 true positive, 0 false positive; ignored detections are left out
    for _, image, d in records:
        boxes = _as_numpy(predictions[image][0], (4,))[d:d + 1]
        iou = box_iou_np(boxes, gt_boxes[image])[0]
        if iou.size == 0:
            outcome.append(0)
            continue
        difficult = gt_difficult[image]
        if duplicates_take_next:
            candidates = np.where(~taken[image] & ~difficult, iou, -1.0)
            best = int(np.argmax(candidates))
            if candidates[best] >= iou_threshold:
                taken[image][best] = True
                outcome.append(1)
            elif np.any(difficult & (iou >= iou_threshold)):
                continue
            else:
                outcome.append(0)
            continue
        best = int(np.argmax(iou))
        if iou[best] < iou_threshold:
            outcome.append(0)
        elif difficult[best]:
            continue
        elif taken[image][best]:
            outcome.append(0)
        else:
            taken[image][best] = True
            outcome.append(1)
    tp = np.cumsum(np.asarray(outcome, dtype=np.float64))
    fp = np.cumsum(1.0 - np.asarray(outcome, dtype=np.float64))
    recall = tp / max(num_gt, 1)
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    return recall, precision, num_gt


def _check(predictions: Sequence[Prediction], truths: Sequence[Truth], num_classes: int) -> None:
    if len(predictions) != len(truths):
        raise ValueError(f"{len(predictions)} prediction sets for {len(truths)} images")
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")


def evaluate_detections(predictions: Sequence[Prediction], truths: Sequence[Truth],
                        num_classes: int, iou_threshold: float = 0.5,
                        method: str = "all_point") -> DetectionMetrics:
    """VOC-style AP per class at one IoU threshold (default 0.5, all-point interpolation).

    predictions: per image (boxes (n, 4) xyxy, scores (n,), labels (n,) 0..K-1);
    truths: per image (boxes (g, 4), labels (g,), difficult (g,) bool or None).
    """
    _check(predictions, truths, num_classes)
    ap = np.full(num_classes, np.nan)
    num_gt = np.zeros(num_classes, dtype=np.int64)
    for cls in range(num_classes):
        recall, precision, num_gt[cls] = _class_pr(predictions, truths, cls, iou_threshold,
                                                   duplicates_take_next=False)
        if num_gt[cls]:
            ap[cls] = average_precision(recall, precision, method)
    return DetectionMetrics(ap, _nanmean(ap), num_gt, iou_threshold)


def coco_map(predictions: Sequence[Prediction], truths: Sequence[Truth], num_classes: int,
             thresholds: Sequence[float] = COCO_THRESHOLDS) -> CocoMetrics:
    """COCO-style AP@[.5:.95]: 101-point interpolation, each detection takes the best
    still-unmatched ground truth (duplicates are false positives), difficult ignored."""
    _check(predictions, truths, num_classes)
    table = np.full((len(thresholds), num_classes), np.nan)
    for t, thr in enumerate(thresholds):
        for cls in range(num_classes):
            recall, precision, num_gt = _class_pr(predictions, truths, cls, thr,
                                                  duplicates_take_next=True)
            if num_gt:
                table[t, cls] = average_precision(recall, precision, "101_point")

    def at(threshold: float) -> float:
        hits = [i for i, v in enumerate(thresholds) if abs(v - threshold) < 1e-9]
        return _nanmean(table[hits[0]]) if hits else float("nan")

    per_class = np.array([_nanmean(table[:, cls]) for cls in range(num_classes)])
    return CocoMetrics(_nanmean(table), at(0.5), at(0.75), per_class)


def _nanmean(values: np.ndarray) -> float:
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else float("nan")


SIZE_EDGES_PX = (0.0, 16.0, 32.0, 64.0, 128.0, float("inf"))


@dataclass(frozen=True)
class SizeRecall:
    """Recall of one class by box height: bin k holds ground truths with height in
    [edges[k], edges[k + 1]) pixels; found (B,) of total (B,) non-difficult boxes."""

    edges_px: tuple[float, ...]
    found: np.ndarray
    total: np.ndarray

    @property
    def recall(self) -> np.ndarray:
        """(B,) found / total, NaN for an empty bin."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.total > 0, self.found / np.maximum(self.total, 1), np.nan)


def recall_by_size(predictions: Sequence[Prediction], truths: Sequence[Truth], cls: int,
                   score_threshold: float, iou_threshold: float = 0.5,
                   edges_px: Sequence[float] = SIZE_EDGES_PX) -> SizeRecall:
    """Which non-difficult boxes of class cls a detection at score >= score_threshold
    finds (IoU >= iou_threshold, each detection finding one box, highest score first),
    counted by the box's height in pixels."""
    edges = tuple(float(e) for e in edges_px)
    found = np.zeros(len(edges) - 1, dtype=np.int64)
    total = np.zeros(len(edges) - 1, dtype=np.int64)
    for pred, truth in zip(predictions, truths, strict=True):
        t_boxes = _as_numpy(truth[0], (4,))
        t_labels = _as_numpy(truth[1]).astype(np.int64)
        difficult = (np.zeros(len(t_labels), dtype=bool) if truth[2] is None
                     else _as_numpy(truth[2]).astype(bool))
        keep = (t_labels == cls) & ~difficult
        gt = t_boxes[keep]
        if not len(gt):
            continue
        bins = np.clip(np.searchsorted(edges, gt[:, 3] - gt[:, 1], side="right") - 1,
                       0, len(edges) - 2)
        np.add.at(total, bins, 1)
        scores = _as_numpy(pred[1]).astype(np.float64)
        labels = _as_numpy(pred[2]).astype(np.int64)
        mine = np.flatnonzero((labels == cls) & (scores >= score_threshold))
        mine = mine[np.argsort(-scores[mine], kind="stable")]
        boxes = _as_numpy(pred[0], (4,))
        taken = np.zeros(len(gt), dtype=bool)
        for d in mine:
            iou = np.where(taken, -1.0, box_iou_np(boxes[d:d + 1], gt)[0])
            best = int(np.argmax(iou))
            if iou[best] >= iou_threshold:
                taken[best] = True
        np.add.at(found, bins[taken], 1)
    return SizeRecall(edges, found, total)
