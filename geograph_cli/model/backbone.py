"""EfficientNet backbones (B0..B7 and Lite0) returning the stride 8, 16 and 32 features.

Layout follows Tan & Le (2019): a stride-2 stem, seven stages of MBConv blocks, and (for
classification only) a 1x1 head conv, global pooling and a linear classifier. Convolutions use
TensorFlow "same" padding, so weights converted from the TF originals give the same features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .config import BackboneConfig


@dataclass(frozen=True)
class StageArgs:
    """One stage of MBConv blocks at B0 size: repeats, kernel, first stride, expansion, channels."""

    repeats: int
    kernel: int
    stride: int
    expand: int
    in_channels: int
    out_channels: int
    se_ratio: float = 0.25


B0_STAGES: tuple[StageArgs, ...] = (
    StageArgs(1, 3, 1, 1, 32, 16),
    StageArgs(2, 3, 2, 6, 16, 24),
    StageArgs(2, 5, 2, 6, 24, 40),
    StageArgs(3, 3, 2, 6, 40, 80),
    StageArgs(3, 5, 1, 6, 80, 112),
    StageArgs(4, 5, 2, 6, 112, 192),
    StageArgs(1, 3, 1, 6, 192, 320),
)
# Stages whose last block gives the P3 (stride 8), P4 (16) and P5 (32) features.
FEATURE_STAGES = (2, 4, 6)
STEM_CHANNELS = 32
HEAD_CHANNELS = 1280


def round_channels(channels: int, width: float, divisor: int = 8) -> int:
    """Channels scaled by width, rounded to a multiple of divisor, never 10% under."""
    scaled = channels * width
    rounded = max(divisor, int(scaled + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * scaled:
        rounded += divisor
    return int(rounded)


def round_repeats(repeats: int, depth: float) -> int:
    """Blocks in a stage scaled by depth (rounded up)."""
    return int(math.ceil(depth * repeats))


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow "same" padding (before, after) of one spatial axis."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class SameConv2d(nn.Conv2d):
    """Conv2d with TensorFlow "same" padding: symmetric for stride 1, computed for stride 2."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int = 1,
                 groups: int = 1, bias: bool = False) -> None:
        symmetric = stride == 1
        super().__init__(in_channels, out_channels, kernel, stride,
                         padding=kernel // 2 if symmetric else 0, groups=groups, bias=bias)
        self.dynamic_pad = not symmetric and kernel > 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.dynamic_pad:
            k, s = self.kernel_size[0], self.stride[0]
            top, bottom = same_padding(x.shape[-2], k, s)
            left, right = same_padding(x.shape[-1], k, s)
            if top or bottom or left or right:
                x = F.pad(x, (left, right, top, bottom))
        return super().forward(x)


def make_activation(name: str) -> nn.Module:
    """"silu" (swish) or "relu6"."""
    if name == "silu":
        return nn.SiLU(inplace=True)
    if name == "relu6":
        return nn.ReLU6(inplace=True)
    raise ValueError(f"unknown activation {name!r}")


class ConvBnAct(nn.Module):
    """Conv (same padding, no bias) -> BatchNorm -> optional activation."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int = 1,
                 groups: int = 1, act: str | None = "silu", bn_eps: float = 1e-3,
                 bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.conv = SameConv2d(in_channels, out_channels, kernel, stride, groups)
        self.bn = nn.BatchNorm2d(out_channels, eps=bn_eps, momentum=bn_momentum)
        self.act = make_activation(act) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class SqueezeExcite(nn.Module):
    """Channel gating: global mean -> 1x1 reduce -> act -> 1x1 expand -> sigmoid -> scale."""

    def __init__(self, channels: int, reduced: int, act: str) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(channels, reduced, 1)
        self.expand = nn.Conv2d(reduced, channels, 1)
        self.act = make_activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = x.mean((2, 3), keepdim=True)
        gate = self.expand(self.act(self.reduce(gate)))
        return x * torch.sigmoid(gate)


class MBConv(nn.Module):
    """Inverted residual: 1x1 expand -> depthwise kxk -> [SE] -> 1x1 project (+ skip)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int,
                 expand: int, se_ratio: float | None, act: str, drop_path: float,
                 bn_eps: float, bn_momentum: float) -> None:
        super().__init__()
        mid = in_channels * expand
        bn = {"bn_eps": bn_eps, "bn_momentum": bn_momentum}
        self.expand = ConvBnAct(in_channels, mid, 1, act=act, **bn) if expand != 1 else None
        self.dw = ConvBnAct(mid, mid, kernel, stride, groups=mid, act=act, **bn)
        self.se = (SqueezeExcite(mid, max(1, int(in_channels * se_ratio)), act)
                   if se_ratio else None)
        self.project = ConvBnAct(mid, out_channels, 1, act=None, **bn)
        self.residual = stride == 1 and in_channels == out_channels
        self.drop_path = drop_path

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = x if self.expand is None else self.expand(x)
        out = self.dw(out)
        if self.se is not None:
            out = self.se(out)
        out = self.project(out)
        if self.residual:
            out = _drop_path(out, self.drop_path, self.training) + x
        return out


def _drop_path(x: torch.Tensor, rate: float, training: bool) -> torch.Tensor:
    """Stochastic depth: drop whole samples' residual branches with probability rate."""
    if not training or rate <= 0.0:
        return x
    keep = 1.0 - rate
    mask = x.new_empty((x.shape[0], 1, 1, 1)).bernoulli_(keep)
    return x * mask / keep


class EfficientNet(nn.Module):
    """EfficientNet feature extractor.

    forward: (B, 3, H, W) ImageNet-normalised -> [P3 (B, C3, H/8, W/8), P4 (H/16), P5 (H/32)].
    With ``with_classifier=True`` it also has the ImageNet head; ``classify`` gives (B, 1000).
    """

    def __init__(self, config: BackboneConfig, with_classifier: bool = False,
                 num_classes: int = 1000, dropout: float = 0.2) -> None:
        super().__init__()
        self.config = config
        act = "relu6" if config.lite else "silu"
        bn = {"bn_eps": config.bn_eps, "bn_momentum": config.bn_momentum}
        # Lite keeps stem and head at B0 size and the first and last stages unscaled in depth.
        stem = STEM_CHANNELS if config.lite else round_channels(STEM_CHANNELS, config.width)
        self.stem = ConvBnAct(3, stem, 3, stride=2, act=act, **bn)
        plan: list[tuple[int, int, int, int, int, float | None]] = []
        self.stage_ends: list[int] = []
        for index, stage in enumerate(B0_STAGES):
            fixed = config.lite and index in (0, len(B0_STAGES) - 1)
            repeats = stage.repeats if fixed else round_repeats(stage.repeats, config.depth)
            in_ch = stem if index == 0 else round_channels(stage.in_channels, config.width)
            out_ch = round_channels(stage.out_channels, config.width)
            for r in range(repeats):
                plan.append((in_ch if r == 0 else out_ch, out_ch, stage.kernel,
                             stage.stride if r == 0 else 1, stage.expand,
                             None if config.lite else stage.se_ratio))
            self.stage_ends.append(len(plan) - 1)
        total = len(plan)
        self.blocks = nn.ModuleList(
            MBConv(*args, act=act, drop_path=config.drop_path_rate * i / total, **bn)
            for i, args in enumerate(plan)
        )
        self.feature_blocks = [self.stage_ends[s] for s in FEATURE_STAGES]
        self.feature_channels = [plan[i][1] for i in self.feature_blocks]
        self.head: ConvBnAct | None = None
        self.fc: nn.Linear | None = None
        if with_classifier:
            head = HEAD_CHANNELS if config.lite else round_channels(HEAD_CHANNELS, config.width)
            self.head = ConvBnAct(plan[-1][1], head, 1, act=act, **bn)
            self.dropout = nn.Dropout(dropout)
            self.fc = nn.Linear(head, num_classes)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = []
        x = self.stem(x)
        for index, block in enumerate(self.blocks):
            x = block(x)
            if index in self.feature_blocks:
                features.append(x)
        return features

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) ImageNet-normalised -> (B, num_classes) logits (needs the head)."""
        if self.head is None or self.fc is None:
            raise RuntimeError("this backbone was built without its classifier head")
        x = self.forward(x)[-1]
        x = self.head(x).mean((2, 3))
        return self.fc(self.dropout(x))
