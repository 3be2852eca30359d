"""The EfficientDet-style network and its training / prediction wrappers.

``EfficientDetNet`` is pure: images in, pyramid features and per-anchor outputs out. Anchor
labelling + loss (``DetectionLoss``) and decoding + NMS (``DetectionDecoder``) are separate so
the GeoGraph model can reuse the features, the anchor targets and the kept anchors.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .anchors import IGNORED, AnchorLabeler, Anchors, AnchorTargets
from .backbone import ConvBnAct, EfficientNet
from .bifpn import BiFPN, ConvBn1x1, SeparableConvBn
from .boxes import BoxCoder, clip_boxes
from .config import INPUT_MULTIPLE, DetectorConfig
from .heads import SharedHead, prior_logit
from .losses import box_regression_loss, sigmoid_focal_loss
from .nms import batched_nms
from .pretrained import load_pretrained_backbone

log = logging.getLogger(__name__)


class DetectorOutput(NamedTuple):
    """features: P3..P7, each (B, C, H/2^l, W/2^l); cls_logits (B, A, K); box_deltas (B, A, 4)."""

    features: list[torch.Tensor]
    cls_logits: torch.Tensor
    box_deltas: torch.Tensor


class EfficientDetNet(nn.Module):
    """Backbone -> BiFPN -> shared class and box heads (random init; see pretrained.py).

    forward: (B, 3, H, W) float ImageNet-normalised, H and W multiples of 128 ->
    DetectorOutput. Building is deterministic given the torch seed.
    """

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        bb = config.backbone
        self.backbone = EfficientNet(bb)
        bn = {"bn_eps": bb.bn_eps, "bn_momentum": bb.bn_momentum}
        self.bifpn = BiFPN(self.backbone.feature_channels, config.fpn_channels, config.fpn_cells,
                           config.act, config.num_levels, **bn)
        k = config.anchors_per_cell
        self.class_head = SharedHead(config.fpn_channels, config.head_repeats, config.num_levels,
                                     k, config.num_classes, config.act, prior_logit(0.01), **bn)
        self.box_head = SharedHead(config.fpn_channels, config.head_repeats, config.num_levels,
                                   k, 4, config.act, 0.0, **bn)

    def forward(self, images: torch.Tensor) -> DetectorOutput:
        check_input(images)
        features = self.bifpn(self.backbone(images))
        return DetectorOutput(features, self.class_head(features), self.box_head(features))


def check_input(images: torch.Tensor) -> None:
    """Raise ValueError unless images is (B, 3, H, W) with H, W multiples of 128."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
        raise ValueError(
            f"image size {height}x{width} (HxW) must be multiples of {INPUT_MULTIPLE} pixels; "
            f"resize keeping the aspect (a 2:1 panorama -> e.g. 512x1024), never squash it"
        )


def image_size_of(output: DetectorOutput) -> tuple[int, int]:
    """Model-input (height, width) implied by the P3 feature map (stride 8)."""
    p3 = output.features[0]
    return int(p3.shape[-2]) * 8, int(p3.shape[-1]) * 8


class _AnchorCache:
    """Anchors per (input size, device), built once."""

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        self._cache: dict[tuple[int, int, str], Anchors] = {}

    def get(self, image_size: tuple[int, int], device: torch.device) -> Anchors:
        key = (image_size[0], image_size[1], str(device))
        if key not in self._cache:
            cfg = self.config
            anchors = Anchors(image_size, cfg.min_level, cfg.max_level, cfg.anchor_scale,
                              cfg.anchor_octaves, cfg.anchor_ratios)
            anchors.boxes = anchors.boxes.to(device)
            anchors.level = anchors.level.to(device)
            self._cache[key] = anchors
        return self._cache[key]


class LossOutput(NamedTuple):
    """total = cls_loss + box_loss_weight * box_loss (scalars); targets: one per image."""

    total: torch.Tensor
    cls_loss: torch.Tensor
    box_loss: torch.Tensor
    num_positives: int
    targets: list[AnchorTargets]


class DetectionLoss:
    """Label anchors by IoU and compute focal + box losses, normalised by the positives.

    Both losses are sums over the batch divided by max(1, number of positive anchors in the
    batch); ignored anchors take no part in the class loss.
    """

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        self.anchors = _AnchorCache(config)
        self.coder = BoxCoder()

    def anchors_for(self, image_size: tuple[int, int], device: torch.device) -> Anchors:
        return self.anchors.get(image_size, device)

    def label(self, output: DetectorOutput, gt_boxes: list[torch.Tensor],
              gt_labels: list[torch.Tensor],
              ignore: list[torch.Tensor] | None = None) -> list[AnchorTargets]:
        """Per-image anchor targets (see AnchorLabeler) for B images' ground truth."""
        anchors = self.anchors_for(image_size_of(output), output.cls_logits.device)
        labeler = AnchorLabeler(anchors, self.config.match_pos_iou, self.config.match_neg_iou,
                                self.coder)
        ignores = ignore if ignore is not None else [None] * len(gt_boxes)
        return [labeler(b, lab, ign) for b, lab, ign in
                zip(gt_boxes, gt_labels, ignores, strict=True)]

    def __call__(self, output: DetectorOutput, gt_boxes: list[torch.Tensor],
                 gt_labels: list[torch.Tensor], ignore: list[torch.Tensor] | None = None,
                 targets: list[AnchorTargets] | None = None) -> LossOutput:
        """Loss of B images; gt_boxes (G_b, 4) xyxy model-input pixels, labels (G_b,) 0..K-1."""
        if len(gt_boxes) != output.cls_logits.shape[0]:
            raise ValueError(f"{len(gt_boxes)} ground-truth sets for "
                             f"{output.cls_logits.shape[0]} images")
        if targets is None:
            targets = self.label(output, gt_boxes, gt_labels, ignore)
        cfg = self.config
        cls_target = torch.stack([t.cls_target for t in targets])  # (B, A)
        box_target = torch.stack([t.box_target for t in targets])  # (B, A, 4)
        positive = cls_target >= 0
        num_pos = int(positive.sum())
        normaliser = max(1.0, float(num_pos))
        logits = output.cls_logits
        one_hot = torch.zeros_like(logits)
        one_hot[positive] = nn.functional.one_hot(
            cls_target[positive], cfg.num_classes).to(logits.dtype)
        focal = sigmoid_focal_loss(logits, one_hot, cfg.focal_alpha, cfg.focal_gamma)
        valid = (cls_target != IGNORED).to(logits.dtype).unsqueeze(-1)
        cls_loss = (focal * valid).sum() / normaliser
        if num_pos:
            box_loss = box_regression_loss(output.box_deltas[positive], box_target[positive],
                                           cfg.box_loss, cfg.box_beta).sum() / normaliser
        else:
            box_loss = output.box_deltas.sum() * 0.0  # keeps the graph connected
        total = cls_loss + cfg.box_loss_weight * box_loss
        return LossOutput(total, cls_loss, box_loss, num_pos, targets)


class Detections(NamedTuple):
    """One image: boxes (N, 4) xyxy model-input pixels, scores (N,), labels (N,) long 0..K-1,
    anchor_index (N,) long, the anchor each detection was decoded from."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    anchor_index: torch.Tensor


class DetectionDecoder:
    """Scores -> threshold -> top-k -> decode -> clip -> class-aware NMS -> max detections."""

    def __init__(self, config: DetectorConfig, score_threshold: float | None = None,
                 pre_nms_topk: int | None = None, iou_threshold: float | None = None,
                 max_detections: int | None = None) -> None:
        self.config = config
        self.score_threshold = (config.nms_score_threshold if score_threshold is None
                                else score_threshold)
        self.pre_nms_topk = config.nms_pre_topk if pre_nms_topk is None else pre_nms_topk
        self.iou_threshold = config.nms_iou_threshold if iou_threshold is None else iou_threshold
        self.max_detections = (config.nms_max_detections if max_detections is None
                               else max_detections)
        self.anchors = _AnchorCache(config)
        self.coder = BoxCoder()

    @torch.no_grad()
    def __call__(self, output: DetectorOutput) -> list[Detections]:
        image_size = image_size_of(output)
        anchors = self.anchors.get(image_size, output.cls_logits.device).boxes
        return [
            self.decode_one(logits, deltas, anchors, image_size)
            for logits, deltas in zip(output.cls_logits, output.box_deltas, strict=True)
        ]

    def decode_one(self, cls_logits: torch.Tensor, box_deltas: torch.Tensor,
                   anchors: torch.Tensor, image_size: tuple[int, int]) -> Detections:
        """cls_logits (A, K), box_deltas (A, 4), anchors (A, 4) -> Detections."""
        num_classes = cls_logits.shape[1]
        flat = cls_logits.reshape(-1)
        # Top-k on logits (sigmoid is monotonic) avoids a sigmoid over every anchor.
        k = min(self.pre_nms_topk, flat.numel())
        top_logits, top_index = flat.topk(k)
        scores = torch.sigmoid(top_logits)
        passing = scores > self.score_threshold
        scores, top_index = scores[passing], top_index[passing]
        anchor_index = torch.div(top_index, num_classes, rounding_mode="floor")
        labels = top_index % num_classes
        boxes = self.coder.decode(box_deltas[anchor_index].float(), anchors[anchor_index])
        boxes = clip_boxes(boxes, image_size)
        keep = batched_nms(boxes, scores, labels, self.iou_threshold)[: self.max_detections]
        return Detections(boxes[keep], scores[keep], labels[keep], anchor_index[keep])


def decode_detections(output: DetectorOutput, config: DetectorConfig,
                      **options: float | int) -> list[Detections]:
    """One-shot DetectionDecoder(config, **options)(output)."""
    return DetectionDecoder(config, **options)(output)  # type: ignore[arg-type]


def build_detector(config: DetectorConfig, weights: str | Path | None = None) -> EfficientDetNet:
    """EfficientDetNet(config), with ImageNet backbone weights when config.pretrained.

    weights: a lukemelas or timm EfficientNet file; default the packaged Lite0 weights (other
    backbones stay randomly initialised, with a logged warning).
    """
    model = EfficientDetNet(config)
    load_backbone_weights(model, config, weights)
    return model


def load_backbone_weights(detector: EfficientDetNet, config: DetectorConfig,
                          weights: str | Path | None = None) -> None:
    """ImageNet weights into detector's backbone when config.pretrained (see build_detector);
    otherwise it stays randomly initialised (logged)."""
    if config.pretrained:
        load_pretrained_backbone(detector.backbone, weights)
    else:
        log.info("randomly initialised %s backbone", config.backbone.name)


def fuse_for_inference(model: EfficientDetNet) -> EfficientDetNet:
    """An eval-mode copy with every BatchNorm folded into the conv before it.

    The heads' shared convs get one folded copy per pyramid level (their BNs are per level).
    Outputs equal the eval-mode model's up to float rounding; not for training.
    """
    fused = copy.deepcopy(model).eval()
    for module in list(fused.modules()):
        if isinstance(module, SharedHead):
            module.fuse_levels()
        elif isinstance(module, (ConvBnAct, ConvBn1x1)):
            module.conv = fuse_conv_bn_eval(module.conv, module.bn)
            module.bn = nn.Identity()
        elif isinstance(module, SeparableConvBn) and isinstance(module.bn, nn.BatchNorm2d):
            module.pointwise = fuse_conv_bn_eval(module.pointwise, module.bn)
            module.bn = None
    return fused
