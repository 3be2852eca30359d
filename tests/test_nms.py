"""Pure-torch NMS against a brute-force greedy reference."""

from __future__ import annotations

import torch

from geograph_cli.model import nms as nms_module
from geograph_cli.model.boxes import box_iou
from geograph_cli.model.nms import batched_nms, nms


def _reference(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None,
               thr: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    iou = box_iou(boxes, boxes).tolist()
    kept: list[int] = []
    for i in order:
        ok = True
        for j in kept:
            same = labels is None or int(labels[i]) == int(labels[j])
            if same and iou[i][j] > thr:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


def _clustered_boxes(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    centres = torch.rand(6, 2, generator=g) * 300
    pick = torch.randint(0, 6, (n,), generator=g)
    xy = centres[pick] + torch.randn(n, 2, generator=g) * 8
    wh = torch.rand(n, 2, generator=g) * 30 + 20
    return torch.cat((xy, xy + wh), 1), torch.rand(n, generator=g)


def test_nms_matches_reference() -> None:
    for seed in range(5):
        boxes, scores = _clustered_boxes(120, seed)
        for thr in (0.3, 0.5, 0.7):
            assert nms(boxes, scores, thr).tolist() == _reference(boxes, scores, None, thr)


def test_long_chain_uses_sequential_path_and_stays_exact(monkeypatch) -> None:
    calls: list[int] = []
    sequential = nms_module._greedy_keep_sequential
    monkeypatch.setattr(nms_module, "_greedy_keep_sequential",
                        lambda over: calls.append(1) or sequential(over))
    # Boxes shifted one pixel at a time: every box suppresses its neighbour, a chain of 200.
    n = 200
    x = torch.arange(n, dtype=torch.float32)
    boxes = torch.stack((x, torch.zeros(n), x + 10, torch.full((n,), 10.0)), 1)
    scores = torch.linspace(1.0, 0.1, n)
    kept = nms(boxes, scores, 0.5)
    assert kept.tolist() == _reference(boxes, scores, None, 0.5)
    assert kept.tolist() == list(range(0, n, 4))  # IoU(shift 3) = 7/13 > 0.5, shift 4 is 6/14
    assert calls == [1]


def test_batched_nms_separates_classes_and_fallback_agrees() -> None:
    boxes, scores = _clustered_boxes(150, 7)
    labels = torch.randint(0, 3, (150,), generator=torch.Generator().manual_seed(3))
    want = _reference(boxes, scores, labels, 0.5)
    assert batched_nms(boxes, scores, labels, 0.5).tolist() == want
    assert batched_nms(boxes, scores, labels, 0.5, per_class_above=10).tolist() == want
    # Two identical boxes of different classes both survive.
    twin = torch.tensor([[0.0, 0, 10, 10], [0.0, 0, 10, 10]])
    assert sorted(batched_nms(twin, torch.tensor([0.9, 0.8]), torch.tensor([0, 1]), 0.5)
                  .tolist()) == [0, 1]


def test_empty_and_default_fallback_threshold() -> None:
    assert nms(torch.zeros(0, 4), torch.zeros(0), 0.5).numel() == 0
    assert batched_nms(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long),
                       0.5).numel() == 0
    assert nms_module.PER_CLASS_FALLBACK == 4000
