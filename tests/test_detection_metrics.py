"""Detection AP on hand-computed cases: duplicates, misses, difficult, empty, absent class."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geograph_cli.metrics.detection import average_precision, coco_map, evaluate_detections

GT = np.array([[0.0, 0, 10, 10], [20.0, 20, 30, 30]])


def _pred(boxes: list[list[float]], scores: list[float], labels: list[int] | None = None):
    labels = labels if labels is not None else [0] * len(scores)
    return (np.array(boxes, dtype=float).reshape(-1, 4), np.array(scores), np.array(labels))


def test_duplicate_is_false_positive() -> None:
    # TP (0.9), duplicate of the same box FP (0.8), TP (0.7): recall .5 .5 1, precision 1 .5 2/3.
    preds = [_pred([[0, 0, 10, 10], [0, 0, 10, 9.5], [20, 20, 30, 30]], [0.9, 0.8, 0.7])]
    truths = [(GT, np.array([0, 0]), None)]
    result = evaluate_detections(preds, truths, num_classes=1)
    assert result.ap_per_class[0] == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert result.map == pytest.approx(5 / 6)
    assert result.num_gt.tolist() == [2]
    # COCO 101-point on the same curve: recall <= .5 -> 1 (51 points), above -> 2/3 (50).
    coco = coco_map(preds, truths, 1, thresholds=(0.5,))
    assert coco.map == pytest.approx((51 + 50 * 2 / 3) / 101)


def test_miss_halves_recall() -> None:
    preds = [_pred([[0, 0, 10, 10], [50, 50, 60, 60]], [0.9, 0.95])]
    truths = [(GT, np.array([0, 0]), None)]
    # FP first (precision 0 at recall 0), then TP: recall .5 at precision .5.
    assert evaluate_detections(preds, truths, 1).map == pytest.approx(0.25)
    only_tp = [_pred([[0, 0, 10, 10]], [0.9])]
    assert evaluate_detections(only_tp, truths, 1).map == pytest.approx(0.5)


def test_difficult_ignored() -> None:
    truths = [(GT, np.array([0, 0]), np.array([False, True]))]
    # A confident hit on the difficult box counts neither way; the normal box is found.
    preds = [_pred([[20, 20, 30, 30], [0, 0, 10, 10]], [0.9, 0.5])]
    result = evaluate_detections(preds, truths, 1)
    assert result.map == pytest.approx(1.0) and result.num_gt.tolist() == [1]
    # Missing the difficult box does not lower recall either.
    assert evaluate_detections([_pred([[0, 0, 10, 10]], [0.5])], truths, 1).map == 1.0
    assert coco_map(preds, truths, 1).map == pytest.approx(1.0)


def test_empty_predictions_and_class_without_truth() -> None:
    truths = [(GT, np.array([0, 0]), None), (np.zeros((0, 4)), np.zeros(0), None)]
    empty = [_pred([], []), _pred([], [])]
    result = evaluate_detections(empty, truths, num_classes=2)
    assert result.ap_per_class[0] == 0.0 and math.isnan(result.ap_per_class[1])
    assert result.map == 0.0  # class 1 has no ground truth: left out of the mean
    # Detections of a class with no ground truth do not change the mean.
    preds = [_pred([[0, 0, 10, 10], [20, 20, 30, 30], [5, 5, 9, 9]], [0.9, 0.8, 0.99],
                   [0, 0, 1]), _pred([], [])]
    result = evaluate_detections(preds, truths, num_classes=2)
    assert result.map == 1.0 and math.isnan(result.ap_per_class[1])
    no_truth = evaluate_detections(empty, [(np.zeros((0, 4)), np.zeros(0), None)] * 2, 1)
    assert math.isnan(no_truth.map)


def test_detection_in_wrong_image_or_class_is_false_positive() -> None:
    truths = [(GT[:1], np.array([0]), None), (GT[1:], np.array([1]), None)]
    preds = [_pred([[0, 0, 10, 10]], [0.9], [1]), _pred([[20, 20, 30, 30]], [0.9], [1])]
    result = evaluate_detections(preds, truths, 2)
    assert result.ap_per_class[0] == 0.0
    assert result.ap_per_class[1] == pytest.approx(0.5)  # FP at 0.9 ties TP at 0.9: image order


def test_coco_thresholds_average() -> None:
    # IoU 0.7 exactly: a TP at 0.50..0.70 (5 of 10 thresholds), a FP above.
    truth = [(np.array([[0.0, 0, 10, 10]]), np.array([0]), None)]
    pred = [_pred([[0, 0, 10, 7]], [0.8])]
    coco = coco_map(pred, truth, 1)
    assert coco.map == pytest.approx(0.5)
    assert coco.map_50 == 1.0 and coco.map_75 == 0.0
    assert evaluate_detections(pred, truth, 1, iou_threshold=0.75).map == 0.0


def test_accepts_torch_and_checks_input() -> None:
    preds = [(torch.tensor([[0.0, 0, 10, 10]]), torch.tensor([0.7]), torch.tensor([0]))]
    truths = [(torch.tensor(GT[:1]), torch.tensor([0]), torch.tensor([False]))]
    assert evaluate_detections(preds, truths, 1).map == 1.0
    with pytest.raises(ValueError, match="prediction sets"):
        evaluate_detections(preds, truths * 2, 1)
    with pytest.raises(ValueError, match="method"):
        average_precision(np.array([1.0]), np.array([1.0]), "11_point")
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0
