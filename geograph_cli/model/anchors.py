"""Anchors on the P3..P7 pyramid and the IoU matcher that labels them.

ANCHOR ORDER (relied on by the graph stage): level-major (P3, P4, ..., P7), then row-major
over the cells of a level (y, then x), then the anchor types of a cell (scales-major, then
ratios). It is the order of ``head_out.permute(0, 2, 3, 1).reshape(B, -1, K)`` per level,
concatenated over levels.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .boxes import BoxCoder, box_iou
from .config import DetectorConfig, check_image_size

# matched_gt / cls_target codes for anchors that are not positive.
BACKGROUND = -1
IGNORED = -2


class Anchors:
    """All anchors of one input size, in the order above.

    boxes: (A, 4) xyxy pixels; level: (A,) long pyramid level (3..7); level_shapes: the
    (H_l, W_l) cell grid of each level; strides: the stride of each level in pixels.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        min_level: int = 3,
        max_level: int = 7,
        anchor_scale: float = 4.0,
        octaves: tuple[float, ...] = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0)),
        ratios: tuple[tuple[float, float], ...] = ((1.0, 1.0), (1.4, 0.7), (0.7, 1.4)),
    ) -> None:
        check_image_size(image_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.levels = list(range(min_level, max_level + 1))
        self.anchors_per_cell = len(octaves) * len(ratios)
        self.strides = [2**lvl for lvl in self.levels]
        self.level_shapes = [(self.image_size[0] // s, self.image_size[1] // s)
                             for s in self.strides]
        per_level = [
            _level_anchors(shape, stride, anchor_scale, octaves, ratios)
            for shape, stride in zip(self.level_shapes, self.strides, strict=True)
        ]
        self.boxes = torch.cat(per_level, dim=0)
        self.level = torch.cat([
            torch.full((b.shape[0],), lvl, dtype=torch.long)
            for b, lvl in zip(per_level, self.levels, strict=True)
        ])
        counts = [b.shape[0] for b in per_level]
        self.level_offsets = [sum(counts[:i]) for i in range(len(counts))]

    @classmethod
    def from_config(cls, config: DetectorConfig) -> Anchors:
        return cls(config.image_size, config.min_level, config.max_level, config.anchor_scale,
                   config.anchor_octaves, config.anchor_ratios)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def cell_of(self, anchor_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor,
                                                            torch.Tensor]:
        """(N,) anchor indices -> (level position 0..L-1, row y, column x) of their cells."""
        anchor_index = anchor_index.long()
        offsets = torch.tensor(self.level_offsets, dtype=torch.long, device=anchor_index.device)
        level_pos = torch.searchsorted(offsets, anchor_index, right=True) - 1
        local = (anchor_index - offsets[level_pos]) // self.anchors_per_cell
        widths = torch.tensor([w for _, w in self.level_shapes], device=anchor_index.device)
        width = widths[level_pos]
        return level_pos, local // width, local % width


def _level_anchors(
    shape: tuple[int, int],
    stride: int,
    anchor_scale: float,
    octaves: tuple[float, ...],
    ratios: tuple[tuple[float, float], ...],
) -> torch.Tensor:
    """(H*W*K, 4) xyxy anchors of one level, cells row-major, types scales-major."""
    height, width = shape
    base = anchor_scale * stride
    half_sizes = torch.tensor(
        [[base * o * rx / 2, base * o * ry / 2] for o in octaves for rx, ry in ratios],
        dtype=torch.float64,
    )  # (K, 2)
    cy = (torch.arange(height, dtype=torch.float64) + 0.5) * stride
    cx = (torch.arange(width, dtype=torch.float64) + 0.5) * stride
    grid_y, grid_x = torch.meshgrid(cy, cx, indexing="ij")
    centres = torch.stack((grid_x, grid_y), dim=-1).reshape(-1, 1, 2)  # (H*W, 1, 2)
    boxes = torch.cat((centres - half_sizes, centres + half_sizes), dim=-1)  # (H*W, K, 4)
    return boxes.reshape(-1, 4).float()


@dataclass
class AnchorTargets:
    """Training targets of one image's A anchors.

    cls_target: (A,) long, the class index 0..K-1 of positives, BACKGROUND (-1) for negatives,
    IGNORED (-2) for anchors left out of the class loss.
    box_target: (A, 4) encoded deltas (meaningful for positives only; zeros elsewhere).
    matched_gt: (A,) long, index of the matched ground-truth box for positives, else
    BACKGROUND (-1) or IGNORED (-2).
    """

    cls_target: torch.Tensor
    box_target: torch.Tensor
    matched_gt: torch.Tensor

    @property
    def positive(self) -> torch.Tensor:
        return self.matched_gt >= 0


class AnchorLabeler:
    """IoU matching of anchors to ground truth.

    IoU >= pos_iou: positive; < neg_iou: background; in between: ignored. Every ground truth is
    also forced onto its best anchor (so a box no anchor overlaps well still trains). Anchors
    whose best match is a box flagged ``ignore`` (e.g. difficult) with IoU >= neg_iou are
    ignored instead of positive.
    """

    def __init__(self, anchors: Anchors, pos_iou: float = 0.5, neg_iou: float = 0.4,
                 coder: BoxCoder | None = None) -> None:
        self.anchors = anchors
        self.pos_iou = pos_iou
        self.neg_iou = neg_iou
        self.coder = coder or BoxCoder()

    @classmethod
    def from_config(cls, anchors: Anchors, config: DetectorConfig) -> AnchorLabeler:
        return cls(anchors, config.match_pos_iou, config.match_neg_iou)

    def __call__(self, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
                 ignore: torch.Tensor | None = None) -> AnchorTargets:
        """gt_boxes (G, 4) xyxy pixels, gt_labels (G,) long 0..K-1, ignore (G,) bool or None."""
        anchors = self.anchors.boxes.to(gt_boxes.device)
        num_anchors = anchors.shape[0]
        if gt_boxes.numel() == 0:
            background = torch.full((num_anchors,), BACKGROUND, dtype=torch.long,
                                    device=gt_boxes.device)
            return AnchorTargets(background.clone(), anchors.new_zeros(num_anchors, 4),
                                 background)
        iou = box_iou(anchors, gt_boxes.to(anchors.dtype))  # (A, G)
        best_iou, best_gt = iou.max(dim=1)
        matched = torch.full_like(best_gt, IGNORED)
        matched[best_iou < self.neg_iou] = BACKGROUND
        positive = best_iou >= self.pos_iou
        matched[positive] = best_gt[positive]
        # Force each ground truth onto its best anchor; a later box wins a shared anchor.
        forced_anchor = iou.argmax(dim=0)  # (G,)
        has_overlap = iou[forced_anchor, torch.arange(iou.shape[1])] > 0
        gt_index = torch.arange(iou.shape[1], device=iou.device)
        matched[forced_anchor[has_overlap]] = gt_index[has_overlap]
        if ignore is not None and bool(ignore.any()):
            to_ignore = (matched >= 0) & ignore.to(matched.device)[matched.clamp(min=0)]
            matched[to_ignore] = IGNORED
        is_pos = matched >= 0
        cls_target = matched.clone()
        cls_target[is_pos] = gt_labels.to(matched.device).long()[matched[is_pos]]
        box_target = anchors.new_zeros(num_anchors, 4)
        if bool(is_pos.any()):
            box_target[is_pos] = self.coder.encode(gt_boxes[matched[is_pos]].to(anchors.dtype),
                                                   anchors[is_pos])
        return AnchorTargets(cls_target, box_target, matched)
