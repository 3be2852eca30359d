"""Small pure box functions: area, pairwise IoU, clipping, and the anchor-relative box coder.

Boxes are (..., 4) xyxy in pixels, float. Deltas are (dx, dy, dw, dh): the centre offset in
anchor widths/heights and the log of the size ratio.
"""

from __future__ import annotations

import math

import torch

# exp(dw) is clamped so a wild regression output cannot make a box 1000/16 times its anchor
# (and cannot overflow to inf).
DELTA_LOG_CLAMP = math.log(1000.0 / 16.0)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyxy -> (...) area in square pixels (zero for degenerate boxes)."""
    return (boxes[..., 2] - boxes[..., 0]).clamp(min=0) * (boxes[..., 3] - boxes[..., 1]).clamp(
        min=0
    )


def box_iou(boxes1: torch.Tensor, boxes2: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU: (N, 4), (M, 4) xyxy -> (N, M) in [0, 1]; 0 where the union is empty."""
    area1 = box_area(boxes1)
    area2 = box_area(boxes2)
    top_left = torch.maximum(boxes1[:, None, :2], boxes2[None, :, :2])
    bottom_right = torch.minimum(boxes1[:, None, 2:], boxes2[None, :, 2:])
    wh = (bottom_right - top_left).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area1[:, None] + area2[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def clip_boxes(boxes: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Clip (..., 4) xyxy boxes to an image of (height, width) pixels."""
    height, width = image_size
    x = boxes[..., 0::2].clamp(0, width)
    y = boxes[..., 1::2].clamp(0, height)
    return torch.stack((x[..., 0], y[..., 0], x[..., 1], y[..., 1]), dim=-1)


def xyxy_to_cxcywh(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyxy -> (..., 4) centre x, centre y, width, height."""
    wh = boxes[..., 2:] - boxes[..., :2]
    return torch.cat((boxes[..., :2] + 0.5 * wh, wh), dim=-1)


def cxcywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 4) centre x, centre y, width, height -> (..., 4) xyxy."""
    half = 0.5 * boxes[..., 2:]
    return torch.cat((boxes[..., :2] - half, boxes[..., :2] + half), dim=-1)


class BoxCoder:
    """Encode boxes as deltas relative to anchors and back.

    weights (wx, wy, ww, wh) scale the deltas (1s: plain deltas). Decoding clamps dw, dh at
    log(1000/16) before exp.
    """

    def __init__(self, weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
                 log_clamp: float = DELTA_LOG_CLAMP) -> None:
        self.weights = weights
        self.log_clamp = log_clamp

    def encode(self, boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(..., 4) xyxy boxes, broadcastable (..., 4) xyxy anchors -> (..., 4) deltas."""
        wx, wy, ww, wh = self.weights
        box = xyxy_to_cxcywh(boxes)
        anc = xyxy_to_cxcywh(anchors)
        # Degenerate boxes would give log(0); their deltas are never used as targets.
        box_wh = box[..., 2:].clamp(min=1e-6)
        dxy = (box[..., :2] - anc[..., :2]) / anc[..., 2:]
        dwh = torch.log(box_wh / anc[..., 2:])
        scale = dxy.new_tensor([wx, wy])
        scale_wh = dxy.new_tensor([ww, wh])
        return torch.cat((dxy * scale, dwh * scale_wh), dim=-1)

    def decode(self, deltas: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """(..., 4) deltas, broadcastable (..., 4) xyxy anchors -> (..., 4) xyxy boxes."""
        wx, wy, ww, wh = self.weights
        anc = xyxy_to_cxcywh(anchors)
        dxy = deltas[..., :2] / deltas.new_tensor([wx, wy])
        dwh = (deltas[..., 2:] / deltas.new_tensor([ww, wh])).clamp(max=self.log_clamp)
        centre = anc[..., :2] + dxy * anc[..., 2:]
        size = anc[..., 2:] * torch.exp(dwh)
        return cxcywh_to_xyxy(torch.cat((centre, size), dim=-1))
