"""Average precision: the one area-under-the-curve used by every metric here."""

from __future__ import annotations

import numpy as np


def average_precision(recall: np.ndarray, precision: np.ndarray,
                      method: str = "all_point") -> float:
    """Area under the interpolated precision-recall curve.

    recall, precision: (n,) at each detection in score order. "all_point": VOC 2010+ (exact
    area under the monotone envelope); "101_point": COCO (mean of the envelope at recall
    0, 0.01, ..., 1).
    """
    recall = np.asarray(recall, dtype=np.float64)
    precision = np.asarray(precision, dtype=np.float64)
    if recall.size == 0:
        return 0.0
    # Envelope: precision at recall r is the best precision at any recall >= r.
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    if method == "all_point":
        mrec = np.concatenate(([0.0], recall))
        return float(np.sum((mrec[1:] - mrec[:-1]) * envelope))
    if method == "101_point":
        points = np.linspace(0.0, 1.0, 101)
        index = np.searchsorted(recall, points, side="left")
        values = np.where(index < recall.size, envelope[np.minimum(index, recall.size - 1)], 0.0)
        return float(values.mean())
    raise ValueError(f"method must be 'all_point' or '101_point', got {method!r}")
