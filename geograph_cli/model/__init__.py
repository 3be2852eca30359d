"""The EfficientDet-style detector: backbone, BiFPN, heads, anchors, losses, decoding.

Public API: ``DetectorConfig`` / ``detector_preset`` (config.py), ``EfficientDetNet`` and its
``DetectorOutput``, ``DetectionLoss`` (anchor labelling + focal/box loss), ``DetectionDecoder``
/ ``decode_detections`` -> ``Detections`` (detector.py), ``Anchors`` / ``AnchorLabeler``
(anchors.py), ``batched_nms`` (nms.py; the ``nms`` submodule is
not shadowed by its function), ``build_detector`` (with ImageNet
weights) and ``load_pretrained_backbone`` (pretrained.py).
"""

from .anchors import BACKGROUND, IGNORED, AnchorLabeler, Anchors, AnchorTargets
from .boxes import BoxCoder, box_iou, clip_boxes
from .config import BackboneConfig, DetectorConfig, detector_preset
from .detector import (
    DetectionDecoder,
    DetectionLoss,
    Detections,
    DetectorOutput,
    EfficientDetNet,
    LossOutput,
    build_detector,
    decode_detections,
)
from .losses import sigmoid_focal_loss
from .nms import batched_nms
from .pretrained import load_pretrained_backbone

__all__ = [
    "BACKGROUND", "IGNORED", "AnchorLabeler", "AnchorTargets", "Anchors", "BackboneConfig",
    "BoxCoder", "DetectionDecoder", "DetectionLoss", "Detections", "DetectorConfig",
    "DetectorOutput", "EfficientDetNet", "LossOutput", "batched_nms", "box_iou",
    "build_detector", "clip_boxes",
    "decode_detections", "detector_preset", "load_pretrained_backbone",
    "sigmoid_focal_loss",
]
