"""Pure-torch non-maximum suppression: greedy, score ordered, batched over classes.

``nms`` solves the greedy recursion "box j is kept iff no kept, higher-scored box overlaps it
above the threshold" as a fixed point of whole-matrix steps (no per-box Python loop, so it
suits a GPU); long suppression chains fall back to the sequential loop. ``batched_nms``
separates classes by offsetting each class's boxes beyond every other class's, or loops
over classes when there are too many boxes for one IoU matrix.
"""

from __future__ import annotations

import numpy as np
import torch

from .boxes import box_iou

# Above this many boxes batched_nms loops over classes instead of building one N x N matrix.
PER_CLASS_FALLBACK = 4000
# Fixed-point sweeps before switching to the sequential loop.
MAX_SWEEPS = 64


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """(N, 4) xyxy, (N,) scores -> (K,) long indices of kept boxes, highest score first.

    A box is suppressed when its IoU with a kept, higher-scored box exceeds iou_threshold.
    """
    if boxes.numel() == 0:
        return torch.empty(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    ordered = boxes[order]
    # over[i, j]: box i (earlier in score order) would suppress box j.
    over = torch.triu(box_iou(ordered, ordered) > iou_threshold, diagonal=1)
    keep = _greedy_keep(over)
    return order[keep]


def _greedy_keep(over: torch.Tensor) -> torch.Tensor:
    """(N, N) strictly upper-triangular suppression matrix -> (N,) bool greedy keep mask."""
    num = over.shape[0]
    keep = torch.ones(num, dtype=torch.bool, device=over.device)
    if not bool(over.any()):
        return keep
    # keep_j = not any_i(keep_i and over_ij): entry j depends only on i < j, so iterating
    # from all-True fixes one more leading entry per sweep and the fixed point is unique.
    over_f = over.to(torch.float32)
    for _ in range(min(num, MAX_SWEEPS)):
        new_keep = (keep.to(torch.float32) @ over_f) == 0
        if torch.equal(new_keep, keep):
            return keep
        keep = new_keep
    return _greedy_keep_sequential(over)


def _greedy_keep_sequential(over: torch.Tensor) -> torch.Tensor:
    """The plain greedy loop, on CPU: exact for any chain length."""
    over_np = over.cpu().numpy()
    keep_np = np.ones(over_np.shape[0], dtype=bool)
    for i in range(over_np.shape[0]):
        if keep_np[i]:
            keep_np[i + 1:] &= ~over_np[i, i + 1:]
    return torch.from_numpy(keep_np).to(over.device)


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor,
                iou_threshold: float, per_class_above: int = PER_CLASS_FALLBACK) -> torch.Tensor:
    """NMS within each class: (N, 4), (N,), (N,) long -> (K,) kept indices, score descending."""
    if boxes.numel() == 0:
        return torch.empty(0, dtype=torch.long, device=boxes.device)
    if boxes.shape[0] > per_class_above:
        return _per_class_nms(boxes, scores, labels, iou_threshold)
    # Shift each class into its own region so boxes of different classes never overlap.
    span = boxes.max() - boxes.min() + 1.0
    shifted = boxes - boxes.min() + (labels.to(boxes.dtype) * span)[:, None]
    return nms(shifted, scores, iou_threshold)


def _per_class_nms(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor,
                   iou_threshold: float) -> torch.Tensor:
    kept = []
    for label in torch.unique(labels):
        index = torch.nonzero(labels == label).squeeze(1)
        kept.append(index[nms(boxes[index], scores[index], iou_threshold)])
    keep = torch.cat(kept)
    return keep[torch.argsort(scores[keep], descending=True, stable=True)]
