"""Detector configuration as data: dataclasses with a JSON-able dict round trip, and presets.

Every checkpoint embeds ``DetectorConfig.to_dict()`` so the checkpoint alone rebuilds the
network. The ``d0``..``d7`` presets carry the published EfficientDet settings (Tan et al.
2020, table 1); ``cpu`` is the project's CPU-friendly default (EfficientNet-Lite0, BiFPN 64x3,
a 1024x512 input that keeps a panorama's 2:1 aspect).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

# EfficientNet compound scaling (Tan & Le 2019): width, depth, native resolution, dropout.
EFFICIENTNET_SCALING: dict[str, tuple[float, float, int, float]] = {
    "efficientnet_b0": (1.0, 1.0, 224, 0.2),
    "efficientnet_b1": (1.0, 1.1, 240, 0.2),
    "efficientnet_b2": (1.1, 1.2, 260, 0.3),
    "efficientnet_b3": (1.2, 1.4, 300, 0.3),
    "efficientnet_b4": (1.4, 1.8, 380, 0.4),
    "efficientnet_b5": (1.6, 2.2, 456, 0.4),
    "efficientnet_b6": (1.8, 2.6, 528, 0.5),
    "efficientnet_b7": (2.0, 3.1, 600, 0.5),
    "efficientnet_lite0": (1.0, 1.0, 224, 0.2),
}

# Divisibility of the input by the coarsest pyramid stride (P7 = 2^7).
INPUT_MULTIPLE = 128


@dataclass(frozen=True)
class BackboneConfig:
    """An EfficientNet variant.

    name: a key of EFFICIENTNET_SCALING. width/depth: the compound-scaling multipliers.
    lite: the Lite variant (no squeeze-excitation, ReLU6, stem and head not scaled).
    drop_path_rate: stochastic-depth rate of the last block (linearly less for earlier ones).
    bn_eps: the TensorFlow originals' BatchNorm epsilon. bn_momentum (PyTorch convention)
    is 0.1, not the originals' 0.01: at 0.01 the running statistics of the new BiFPN and
    heads need many hundred steps to settle, so a short CPU training validated in eval
    mode scores every anchor at the class prior.
    """

    name: str = "efficientnet_lite0"
    width: float = 1.0
    depth: float = 1.0
    lite: bool = True
    drop_path_rate: float = 0.2
    bn_eps: float = 1e-3
    bn_momentum: float = 0.1

    @classmethod
    def from_name(cls, name: str, drop_path_rate: float = 0.2) -> BackboneConfig:
        """The published scaling of ``name`` (e.g. "efficientnet_b3", "efficientnet_lite0")."""
        if name not in EFFICIENTNET_SCALING:
            known = ", ".join(sorted(EFFICIENTNET_SCALING))
            raise ValueError(f"unknown backbone {name!r}; known: {known}")
        width, depth, _, _ = EFFICIENTNET_SCALING[name]
        return cls(name=name, width=width, depth=depth, lite="lite" in name,
                   drop_path_rate=drop_path_rate)


@dataclass(frozen=True)
class DetectorConfig:
    """Everything that defines the detector network, its training targets and its decoding.

    image_size: (height, width) model-input pixels, each divisible by 128.
    anchor_scale: anchor base size in strides (base = anchor_scale * stride) for P3..P7.
    anchor_octaves: per-cell anchor scales (multiples of the base size).
    anchor_ratios: per-cell (width, height) multipliers; with octaves: scales-major order.
    match_pos_iou / match_neg_iou: IoU >= pos is positive, < neg negative, in between ignored.
    focal_alpha / focal_gamma: focal loss settings. box_loss: "smooth_l1" or "huber", box_beta
    its transition point in delta units, box_loss_weight its weight against the class loss.
    nms_*: decoding settings. act: activation of BiFPN and heads ("silu" or "relu6").
    pretrained: load ImageNet weights into the backbone when the network is built for training.
    """

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    num_classes: int = 1
    image_size: tuple[int, int] = (512, 1024)
    min_level: int = 3
    max_level: int = 7
    fpn_channels: int = 64
    fpn_cells: int = 3
    head_repeats: int = 3
    act: str = "silu"
    anchor_scale: float = 4.0
    anchor_octaves: tuple[float, ...] = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0))
    anchor_ratios: tuple[tuple[float, float], ...] = ((1.0, 1.0), (1.4, 0.7), (0.7, 1.4))
    match_pos_iou: float = 0.5
    match_neg_iou: float = 0.4
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    box_loss: str = "smooth_l1"
    box_beta: float = 0.1
    box_loss_weight: float = 1.0
    nms_score_threshold: float = 0.05
    nms_iou_threshold: float = 0.5
    nms_pre_topk: int = 1000
    nms_max_detections: int = 100
    pretrained: bool = True

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {self.num_classes}")
        check_image_size(self.image_size)
        if (self.min_level, self.max_level) != (3, 7):
            raise ValueError("only the P3..P7 pyramid is supported (min_level 3, max_level 7)")
        if not 0.0 <= self.match_neg_iou <= self.match_pos_iou <= 1.0:
            raise ValueError("need 0 <= match_neg_iou <= match_pos_iou <= 1")
        if self.box_loss not in ("smooth_l1", "huber"):
            raise ValueError(f"box_loss must be 'smooth_l1' or 'huber', got {self.box_loss!r}")
        if self.act not in ("silu", "relu6"):
            raise ValueError(f"act must be 'silu' or 'relu6', got {self.act!r}")
        if self.fpn_channels < 1 or self.fpn_cells < 1 or self.head_repeats < 0:
            raise ValueError("fpn_channels and fpn_cells must be >= 1, head_repeats >= 0")

    @property
    def anchors_per_cell(self) -> int:
        return len(self.anchor_octaves) * len(self.anchor_ratios)

    @property
    def num_levels(self) -> int:
        return self.max_level - self.min_level + 1

    def with_image_size(self, height: int, width: int) -> DetectorConfig:
        """The same detector for another input size (e.g. a 2:1 panorama size)."""
        return replace(self, image_size=(int(height), int(width)))

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples become lists)."""
        return _jsonable(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DetectorConfig:
        """Inverse of to_dict; unknown keys raise ValueError (a config from a newer version)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown detector config keys: {', '.join(sorted(unknown))}")
        values = dict(data)
        if "backbone" in values:
            backbone = dict(values["backbone"])
            bad = set(backbone) - {f.name for f in fields(BackboneConfig)}
            if bad:
                raise ValueError(f"unknown backbone config keys: {', '.join(sorted(bad))}")
            values["backbone"] = BackboneConfig(**backbone)
        if "image_size" in values:
            values["image_size"] = tuple(int(v) for v in values["image_size"])
        if "anchor_octaves" in values:
            values["anchor_octaves"] = tuple(float(v) for v in values["anchor_octaves"])
        if "anchor_ratios" in values:
            values["anchor_ratios"] = tuple(
                (float(r[0]), float(r[1])) for r in values["anchor_ratios"]
            )
        return cls(**values)


def check_image_size(image_size: tuple[int, int]) -> None:
    """Raise ValueError unless (height, width) are positive multiples of 128."""
    if len(image_size) != 2:
        raise ValueError(f"image size must be (height, width), got {image_size!r}")
    height, width = image_size
    if height <= 0 or width <= 0 or height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
        raise ValueError(
            f"image size {height}x{width} (HxW) must be positive multiples of {INPUT_MULTIPLE} "
            f"pixels (the P7 stride); resize or pad keeping the aspect, e.g. 512x1024 for a "
            f"2:1 panorama"
        )


# Published EfficientDet D0..D7 (Tan et al. 2020, table 1): backbone, input, BiFPN width and
# cells, head depth. D7 uses the B6 backbone at 1536 in the paper's table.
_EFFICIENTDET: dict[str, tuple[str, int, int, int, int]] = {
    "d0": ("efficientnet_b0", 512, 64, 3, 3),
    "d1": ("efficientnet_b1", 640, 88, 4, 3),
    "d2": ("efficientnet_b2", 768, 112, 5, 3),
    "d3": ("efficientnet_b3", 896, 160, 6, 4),
    "d4": ("efficientnet_b4", 1024, 224, 7, 4),
    "d5": ("efficientnet_b5", 1280, 288, 7, 4),
    "d6": ("efficientnet_b6", 1280, 384, 8, 5),
    "d7": ("efficientnet_b6", 1536, 384, 8, 5),
}

PRESETS = ("cpu", *_EFFICIENTDET)


def detector_preset(
    name: str, num_classes: int = 1, image_size: tuple[int, int] | None = None
) -> DetectorConfig:
    """A named configuration: "cpu" (Lite0, BiFPN 64x3, 512x1024) or "d0".."d7".

    The d-presets keep their native square input unless image_size (height, width) is given,
    e.g. ``detector_preset("d3", image_size=(512, 1024))`` for panoramas.
    """
    if name == "cpu":
        config = DetectorConfig(
            backbone=BackboneConfig.from_name("efficientnet_lite0"), num_classes=num_classes,
            image_size=(512, 1024), fpn_channels=64, fpn_cells=3, head_repeats=3,
        )
    elif name in _EFFICIENTDET:
        backbone, size, width, cells, repeats = _EFFICIENTDET[name]
        config = DetectorConfig(
            backbone=BackboneConfig.from_name(backbone), num_classes=num_classes,
            image_size=(size, size), fpn_channels=width, fpn_cells=cells, head_repeats=repeats,
            anchor_scale=5.0 if name == "d7" else 4.0,
        )
    else:
        raise ValueError(f"unknown detector preset {name!r}; known: {', '.join(PRESETS)}")
    if image_size is not None:
        config = config.with_image_size(*image_size)
    return config


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"non-finite value {value} in a detector config")
    return value
