"""Detection losses: sigmoid focal loss on logits and the box regression loss.

Both return an unreduced tensor or a sum; normalising by the number of positive anchors is
the caller's job (see ``DetectionLoss`` in ``detector.py``), because the count is taken over a
whole batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    reduction: str = "none",
) -> torch.Tensor:
    """Focal loss (Lin et al. 2017) of independent sigmoid outputs.

    logits, targets: same shape (any), targets in [0, 1] (one-hot class targets).
    alpha weighs positives (1 - alpha weighs negatives); alpha < 0 disables the weighting.
    gamma >= 0 down-weights easy examples; gamma = 0 gives alpha-weighted BCE.
    reduction: "none" (element-wise loss, same shape), "sum" or "mean".
    """
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ")
    targets = targets.to(logits.dtype)
    # BCE from logits is the numerically stable form of -log(p_t).
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    prob = torch.sigmoid(logits)
    p_t = prob * targets + (1.0 - prob) * (1.0 - targets)
    loss = ce * (1.0 - p_t).pow(gamma) if gamma != 0 else ce
    if alpha >= 0:
        alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
        loss = alpha_t * loss
    return _reduce(loss, reduction)


def smooth_l1_loss(
    pred: torch.Tensor, target: torch.Tensor, beta: float = 0.1, reduction: str = "none"
) -> torch.Tensor:
    """Smooth-L1 (Girshick 2015): 0.5 x^2 / beta for |x| < beta, |x| - 0.5 beta beyond.

    pred, target: same shape, box deltas (dimensionless). beta > 0; beta = 0 gives L1.
    """
    diff = (pred - target).abs()
    if beta <= 0:
        loss = diff
    else:
        loss = torch.where(diff < beta, 0.5 * diff.square() / beta, diff - 0.5 * beta)
    return _reduce(loss, reduction)


def huber_loss(
    pred: torch.Tensor, target: torch.Tensor, delta: float = 0.1, reduction: str = "none"
) -> torch.Tensor:
    """Huber: 0.5 x^2 for |x| < delta, delta (|x| - 0.5 delta) beyond (= delta * smooth-L1)."""
    diff = (pred - target).abs()
    loss = torch.where(diff < delta, 0.5 * diff.square(), delta * (diff - 0.5 * delta))
    return _reduce(loss, reduction)


def box_regression_loss(
    pred: torch.Tensor, target: torch.Tensor, kind: str = "smooth_l1", beta: float = 0.1
) -> torch.Tensor:
    """Element-wise box loss of the configured kind ("smooth_l1" or "huber"), shape of pred."""
    if kind == "smooth_l1":
        return smooth_l1_loss(pred, target, beta)
    if kind == "huber":
        return huber_loss(pred, target, beta)
    raise ValueError(f"box loss kind must be 'smooth_l1' or 'huber', got {kind!r}")


def _reduce(loss: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    raise ValueError(f"reduction must be 'none', 'sum' or 'mean', got {reduction!r}")
