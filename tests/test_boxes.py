"""Box IoU, clipping and the anchor-relative box coder."""

from __future__ import annotations

import math

import torch

from geograph_cli.model.boxes import (
    DELTA_LOG_CLAMP,
    BoxCoder,
    box_area,
    box_iou,
    clip_boxes,
    cxcywh_to_xyxy,
    xyxy_to_cxcywh,
)


def _random_boxes(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 200
    wh = torch.rand(n, 2, generator=g) * 80 + 2
    return torch.cat((xy, xy + wh), dim=1)


def test_iou_known_values() -> None:
    a = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    b = torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 15.0, 10.0], [20.0, 20, 30, 30],
                      [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(box_iou(a, b), torch.tensor([[1.0, 50 / 150, 0.0, 0.0]]))
    assert box_area(torch.tensor([3.0, 3.0, 1.0, 5.0])) == 0  # inverted box has no area


def test_iou_symmetric_and_bounded() -> None:
    boxes = _random_boxes(30)
    iou = box_iou(boxes, boxes)
    torch.testing.assert_close(iou, iou.T)
    torch.testing.assert_close(iou.diagonal(), torch.ones(30))
    assert (iou >= 0).all() and (iou <= 1 + 1e-6).all()


def test_encode_decode_round_trip() -> None:
    boxes = _random_boxes(100, seed=1)
    anchors = _random_boxes(100, seed=2)
    for weights in [(1.0, 1.0, 1.0, 1.0), (10.0, 10.0, 5.0, 5.0)]:
        coder = BoxCoder(weights)
        deltas = coder.encode(boxes, anchors)
        torch.testing.assert_close(coder.decode(deltas, anchors), boxes, atol=1e-3, rtol=1e-5)
    # A box equal to its anchor encodes to zero deltas.
    torch.testing.assert_close(BoxCoder().encode(anchors, anchors), torch.zeros(100, 4))


def test_decode_clamp_prevents_inf() -> None:
    anchors = torch.tensor([[0.0, 0.0, 16.0, 16.0]])
    deltas = torch.tensor([[0.0, 0.0, 1e4, 88.0]])  # exp(88) and exp(1e4) overflow float32
    boxes = BoxCoder().decode(deltas, anchors)
    assert torch.isfinite(boxes).all()
    width, height = float(boxes[0, 2] - boxes[0, 0]), float(boxes[0, 3] - boxes[0, 1])
    assert math.isclose(width, 1000.0, rel_tol=1e-4) and math.isclose(height, 1000.0, rel_tol=1e-4)
    assert math.isclose(DELTA_LOG_CLAMP, math.log(1000 / 16))


def test_clip_and_conversions() -> None:
    boxes = torch.tensor([[-5.0, -3.0, 300.0, 50.0]])
    torch.testing.assert_close(clip_boxes(boxes, (40, 256)), torch.tensor([[0.0, 0, 256, 40]]))
    some = _random_boxes(10)
    torch.testing.assert_close(cxcywh_to_xyxy(xyxy_to_cxcywh(some)), some)
