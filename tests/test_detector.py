"""EfficientDetNet forward shapes, config round trip, loss and decoding wrappers."""

from __future__ import annotations

import json

import pytest
import torch

from geograph_cli.model.anchors import Anchors
from geograph_cli.model.boxes import BoxCoder, clip_boxes
from geograph_cli.model.config import (
    PRESETS,
    BackboneConfig,
    DetectorConfig,
    detector_preset,
)
from geograph_cli.model.detector import (
    DetectionDecoder,
    DetectionLoss,
    DetectorOutput,
    EfficientDetNet,
    decode_detections,
    fuse_for_inference,
)


def _tiny(backbone: str = "efficientnet_lite0", num_classes: int = 2) -> DetectorConfig:
    return DetectorConfig(backbone=BackboneConfig.from_name(backbone), num_classes=num_classes,
                          image_size=(128, 256), fpn_channels=16, fpn_cells=1, head_repeats=1,
                          pretrained=False)


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "efficientnet_b0"])
def test_forward_shapes_at_2_to_1(backbone: str) -> None:
    torch.manual_seed(0)
    cfg = _tiny(backbone)
    net = EfficientDetNet(cfg).eval()
    with torch.no_grad():
        out = net(torch.randn(2, 3, 128, 256))
    assert isinstance(out, DetectorOutput)
    assert [tuple(f.shape) for f in out.features] == [
        (2, 16, 16, 32), (2, 16, 8, 16), (2, 16, 4, 8), (2, 16, 2, 4), (2, 16, 1, 2)]
    num_anchors = len(Anchors((128, 256)))
    assert out.cls_logits.shape == (2, num_anchors, 2)
    assert out.box_deltas.shape == (2, num_anchors, 4)
    # Class bias starts at the 0.01 prior.
    probs = torch.sigmoid(net.class_head.predict.pointwise.bias)
    torch.testing.assert_close(probs, torch.full_like(probs, 0.01))


def test_bad_input_size_raises() -> None:
    net = EfficientDetNet(_tiny()).eval()
    with pytest.raises(ValueError, match="multiples of 128"):
        net(torch.randn(1, 3, 100, 256))
    with pytest.raises(ValueError, match="multiples of 128"):
        DetectorConfig(image_size=(512, 1000))


def test_build_is_deterministic() -> None:
    torch.manual_seed(3)
    a = EfficientDetNet(_tiny()).state_dict()
    torch.manual_seed(3)
    b = EfficientDetNet(_tiny()).state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_config_round_trip_and_presets() -> None:
    for name in PRESETS:
        cfg = detector_preset(name, num_classes=3)
        data = json.loads(json.dumps(cfg.to_dict()))
        assert DetectorConfig.from_dict(data) == cfg
    cpu = detector_preset("cpu")
    assert cpu.backbone.name == "efficientnet_lite0" and cpu.image_size == (512, 1024)
    assert (cpu.fpn_channels, cpu.fpn_cells) == (64, 3)
    d3 = detector_preset("d3")
    assert (d3.backbone.name, d3.image_size, d3.fpn_channels, d3.fpn_cells, d3.head_repeats) == (
        "efficientnet_b3", (896, 896), 160, 6, 4)
    assert detector_preset("d3", image_size=(512, 1024)).image_size == (512, 1024)
    with pytest.raises(ValueError, match="unknown detector config keys"):
        DetectorConfig.from_dict({**cpu.to_dict(), "colour": "red"})
    with pytest.raises(ValueError, match="unknown detector preset"):
        detector_preset("d9")


@pytest.fixture
def one_thread():
    """A tiny net gains nothing from intra-op threads; on a shared box they only contend."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_loss_trains_and_decoder_finds_the_box(one_thread: None) -> None:
    torch.manual_seed(0)
    cfg = DetectorConfig(backbone=BackboneConfig.from_name("efficientnet_lite0"), num_classes=2,
                         image_size=(128, 128), fpn_channels=16, fpn_cells=1, head_repeats=1,
                         pretrained=False)
    net = EfficientDetNet(cfg)
    loss_fn = DetectionLoss(cfg)
    images = torch.randn(2, 3, 128, 128)
    gt_boxes = [torch.tensor([[40.0, 30.0, 90.0, 100.0]]), torch.zeros(0, 4)]
    gt_labels = [torch.tensor([1]), torch.zeros(0, dtype=torch.long)]
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(15):
        out = net(images)
        result = loss_fn(out, gt_boxes, gt_labels)
        opt.zero_grad()
        result.total.backward()
        opt.step()
        losses.append(float(result.total.detach()))
    assert result.num_positives > 0 and losses[-1] < 0.3 * losses[0]
    assert result.targets[1].positive.sum() == 0
    # Few steps leave BN running statistics far from the batch's: decode in train mode.
    with torch.no_grad():
        out = net(images)
    dets = DetectionDecoder(cfg, score_threshold=0.3)(out)
    assert len(dets) == 2
    best = dets[0]
    assert best.labels[0] == 1
    assert float(best.boxes[0, 0]) == pytest.approx(40, abs=8)
    assert float(best.boxes[0, 3]) == pytest.approx(100, abs=8)
    # anchor_index points at an anchor the labeler made positive.
    assert bool(result.targets[0].positive[best.anchor_index[0]])


def test_decoder_options_and_anchor_index() -> None:
    cfg = _tiny(num_classes=1)
    anchors = Anchors((128, 256))
    num = len(anchors)
    logits = torch.full((1, num, 1), -10.0)
    deltas = torch.zeros(1, num, 4)
    chosen = torch.tensor([5, 700, 2000])
    logits[0, chosen, 0] = torch.tensor([3.0, 2.0, 1.0])
    feats = [torch.zeros(1, 1, h, w) for h, w in anchors.level_shapes]
    out = DetectorOutput(feats, logits, deltas)
    dets = decode_detections(out, cfg, score_threshold=0.5, iou_threshold=0.5)[0]
    assert dets.anchor_index.tolist() == chosen.tolist()
    want = clip_boxes(BoxCoder().decode(deltas[0, chosen], anchors.boxes[chosen]), (128, 256))
    torch.testing.assert_close(dets.boxes, want)
    assert decode_detections(out, cfg, score_threshold=0.5, max_detections=2)[0].scores.numel() == 2
    assert decode_detections(out, cfg, score_threshold=0.99)[0].scores.numel() == 0


def test_fused_inference_copy_matches_eval_model() -> None:
    torch.manual_seed(1)
    cfg = DetectorConfig(image_size=(128, 256), fpn_channels=16, fpn_cells=1, head_repeats=2,
                         pretrained=False)
    net = EfficientDetNet(cfg)
    # Non-trivial BN statistics, so folding them is actually exercised.
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-1, 1)
            module.running_var.uniform_(0.5, 2)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.5, 0.5)
    net.eval()
    fused = fuse_for_inference(net)
    images = torch.randn(1, 3, 128, 256)
    with torch.no_grad():
        want, got = net(images), fused(images)
    torch.testing.assert_close(got.cls_logits, want.cls_logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(got.box_deltas, want.box_deltas, atol=1e-4, rtol=1e-4)
    # The original is untouched and BNs are gone from the fused backbone and BiFPN.
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.backbone.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.backbone.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.bifpn.modules())
