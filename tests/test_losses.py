"""Focal and box losses against their direct formulas."""

from __future__ import annotations

import math

import pytest
import torch

from geograph_cli.model.losses import (
    box_regression_loss,
    huber_loss,
    sigmoid_focal_loss,
    smooth_l1_loss,
)


def _focal_reference(x: float, t: float, alpha: float, gamma: float) -> float:
    p = 1.0 / (1.0 + math.exp(-x))
    if t == 1.0:
        return -alpha * (1 - p) ** gamma * math.log(p)
    return -(1 - alpha) * p**gamma * math.log(1 - p)


@pytest.mark.parametrize("gamma", [0.0, 1.5, 2.0])
def test_focal_loss_matches_formula(gamma: float) -> None:
    torch.manual_seed(0)
    logits = torch.randn(50, dtype=torch.float64) * 3
    targets = (torch.rand(50) > 0.7).double()
    got = sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=gamma)
    pairs = zip(logits, targets, strict=True)
    want = [_focal_reference(float(x), float(t), 0.25, gamma) for x, t in pairs]
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64))


def test_focal_loss_stable_for_extreme_logits_and_reductions() -> None:
    logits = torch.tensor([100.0, -100.0, 100.0, -100.0])
    targets = torch.tensor([1.0, 0.0, 0.0, 1.0])
    loss = sigmoid_focal_loss(logits, targets)
    assert torch.isfinite(loss).all()
    assert loss[0] == 0 and loss[1] == 0  # confident and right: nothing to learn
    assert loss[2] > 50 and loss[3] > 20  # confident and wrong: large but finite
    assert sigmoid_focal_loss(logits, targets, reduction="sum") == pytest.approx(float(loss.sum()))
    with pytest.raises(ValueError):
        sigmoid_focal_loss(logits, targets[:2])


def test_focal_easy_examples_weigh_less_than_bce() -> None:
    logits = torch.tensor([3.0])
    targets = torch.tensor([1.0])
    bce = sigmoid_focal_loss(logits, targets, alpha=-1, gamma=0)
    focal = sigmoid_focal_loss(logits, targets, alpha=-1, gamma=2)
    assert focal < bce / 100


def test_smooth_l1_and_huber() -> None:
    pred = torch.tensor([0.0, 0.05, 0.3, -1.0])
    target = torch.zeros(4)
    sl1 = smooth_l1_loss(pred, target, beta=0.1)
    want = torch.tensor([0.0, 0.5 * 0.05**2 / 0.1, 0.3 - 0.05, 1.0 - 0.05])
    torch.testing.assert_close(sl1, want)
    torch.testing.assert_close(huber_loss(pred, target, delta=0.1), 0.1 * sl1)
    torch.testing.assert_close(box_regression_loss(pred, target, "huber", 0.1), 0.1 * sl1)
    with pytest.raises(ValueError, match="box loss kind"):
        box_regression_loss(pred, target, "l2")
