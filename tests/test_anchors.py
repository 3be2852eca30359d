"""Anchors on P3..P7 (count, order contract, sizes) and IoU matching."""

from __future__ import annotations

import pytest
import torch

from geograph_cli.model.anchors import BACKGROUND, IGNORED, AnchorLabeler, Anchors
from geograph_cli.model.boxes import BoxCoder, box_iou


def test_count_and_level_shapes() -> None:
    anchors = Anchors((128, 256))
    assert anchors.level_shapes == [(16, 32), (8, 16), (4, 8), (2, 4), (1, 2)]
    assert anchors.anchors_per_cell == 9
    cells = sum(h * w for h, w in anchors.level_shapes)
    assert len(anchors) == cells * 9 == anchors.boxes.shape[0]
    pairs = zip(range(3, 8), anchors.level_shapes, strict=True)
    assert anchors.level.tolist() == sum(([lvl] * h * w * 9 for lvl, (h, w) in pairs), [])


def test_order_contract_centres_lie_in_their_cells() -> None:
    anchors = Anchors((128, 256))
    index = 0
    centres = (anchors.boxes[:, :2] + anchors.boxes[:, 2:]) / 2
    for lvl_pos, (height, width) in enumerate(anchors.level_shapes):
        stride = anchors.strides[lvl_pos]
        for y in range(height):
            for x in range(width):
                for _ in range(9):
                    cx, cy = centres[index].tolist()
                    assert x * stride < cx < (x + 1) * stride
                    assert y * stride < cy < (y + 1) * stride
                    index += 1
    assert index == len(anchors)
    # cell_of inverts the order on every anchor.
    level_pos, row, col = anchors.cell_of(torch.arange(len(anchors)))
    strides = torch.tensor(anchors.strides)[level_pos]
    torch.testing.assert_close((col.float() + 0.5) * strides, centres[:, 0])
    torch.testing.assert_close((row.float() + 0.5) * strides, centres[:, 1])


def test_anchor_sizes_scales_major_then_ratios() -> None:
    anchors = Anchors((128, 128))
    first_cell = anchors.boxes[:9]
    wh = first_cell[:, 2:] - first_cell[:, :2]
    base = 4 * 8
    expected = torch.tensor([[base * o * rx, base * o * ry]
                             for o in (1.0, 2 ** (1 / 3), 2 ** (2 / 3))
                             for rx, ry in ((1.0, 1.0), (1.4, 0.7), (0.7, 1.4))])
    torch.testing.assert_close(wh, expected)
    p7 = anchors.boxes[anchors.level == 7]
    assert float(p7[0, 2] - p7[0, 0]) == pytest.approx(4 * 128)


def test_bad_size_raises() -> None:
    with pytest.raises(ValueError, match="multiples of 128"):
        Anchors((100, 256))


def _labeler(pos: float = 0.5, neg: float = 0.4) -> AnchorLabeler:
    return AnchorLabeler(Anchors((128, 256)), pos, neg)


def test_matching_thresholds_and_ignore_band() -> None:
    labeler = _labeler()
    gt = torch.tensor([[40.0, 30.0, 90.0, 100.0], [150.0, 20.0, 230.0, 60.0]])
    labels = torch.tensor([0, 2])
    targets = labeler(gt, labels)
    iou = box_iou(labeler.anchors.boxes, gt)
    best, arg = iou.max(1)
    pos = targets.matched_gt >= 0
    forced = iou.argmax(0)
    not_forced = torch.ones(len(best), dtype=torch.bool)
    not_forced[forced] = False
    assert bool((best[pos & not_forced] >= 0.5).all())
    assert bool((targets.matched_gt[best < 0.4] == BACKGROUND)[not_forced[best < 0.4]].all())
    band = (best >= 0.4) & (best < 0.5) & not_forced
    assert band.any() and bool((targets.matched_gt[band] == IGNORED).all())
    assert torch.equal(targets.matched_gt[pos & not_forced], arg[pos & not_forced])
    # Class targets follow the matched box; negatives and ignored share the codes.
    assert torch.equal(targets.cls_target[pos], labels[targets.matched_gt[pos]])
    assert torch.equal(targets.cls_target[~pos], targets.matched_gt[~pos])
    # Box targets decode back to the matched box.
    decoded = BoxCoder().decode(targets.box_target[pos], labeler.anchors.boxes[pos])
    torch.testing.assert_close(decoded, gt[targets.matched_gt[pos]], atol=1e-3, rtol=1e-4)


def test_each_ground_truth_forced_to_its_best_anchor() -> None:
    labeler = _labeler()
    # A thin box no anchor overlaps at IoU >= 0.4.
    gt = torch.tensor([[10.0, 10.0, 14.0, 60.0]])
    iou = box_iou(labeler.anchors.boxes, gt)[:, 0]
    assert float(iou.max()) < 0.4
    targets = labeler(gt, torch.tensor([1]))
    assert int((targets.matched_gt >= 0).sum()) == 1
    assert int(targets.matched_gt[int(iou.argmax())]) == 0


def test_no_ground_truth_all_background_and_ignore_flag() -> None:
    labeler = _labeler()
    empty = labeler(torch.zeros(0, 4), torch.zeros(0, dtype=torch.long))
    assert bool((empty.matched_gt == BACKGROUND).all())
    assert bool((empty.cls_target == BACKGROUND).all())
    gt = torch.tensor([[40.0, 30.0, 90.0, 100.0]])
    normal = labeler(gt, torch.tensor([0]))
    ignored = labeler(gt, torch.tensor([0]), ignore=torch.tensor([True]))
    assert int((ignored.matched_gt >= 0).sum()) == 0
    assert bool((ignored.matched_gt[normal.matched_gt >= 0] == IGNORED).all())
