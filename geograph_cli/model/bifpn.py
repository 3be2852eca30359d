"""BiFPN (Tan et al. 2020): repeated top-down + bottom-up cells with fast normalised fusion.

Inputs are the backbone's P3..P5; P6 and P7 come from P5 by a 1x1 conv and stride-2 max
pooling. Every fusion node computes act(sum_i w_i x_i / (sum_i w_i + eps)) with w = relu(raw
weights), then a depthwise-separable 3x3 conv and BatchNorm.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import make_activation

FUSION_EPS = 1e-4


class SeparableConvBn(nn.Module):
    """Depthwise 3x3 -> pointwise 1x1 -> optional BN (pointwise bias by default only without BN)."""

    def __init__(self, in_channels: int, out_channels: int, bn: bool = True,
                 bn_eps: float = 1e-3, bn_momentum: float = 0.01,
                 bias: bool | None = None) -> None:
        super().__init__()
        self.depthwise = nn.Conv2d(in_channels, in_channels, 3, padding=1, groups=in_channels,
                                   bias=False)
        self.pointwise = nn.Conv2d(in_channels, out_channels, 1,
                                   bias=(not bn) if bias is None else bias)
        self.bn = nn.BatchNorm2d(out_channels, eps=bn_eps, momentum=bn_momentum) if bn else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.pointwise(self.depthwise(x))
        return x if self.bn is None else self.bn(x)


class ConvBn1x1(nn.Module):
    """1x1 conv -> BatchNorm: brings a backbone feature to the BiFPN width."""

    def __init__(self, in_channels: int, out_channels: int, bn_eps: float, bn_momentum: float):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels, eps=bn_eps, momentum=bn_momentum)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class FusionNode(nn.Module):
    """Weighted fusion of same-shape inputs, then act -> separable conv -> BN."""

    def __init__(self, num_inputs: int, channels: int, act: str, bn_eps: float,
                 bn_momentum: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_inputs))
        self.act = make_activation(act)
        self.conv = SeparableConvBn(channels, channels, True, bn_eps, bn_momentum)

    def forward(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        weights = F.relu(self.weight)
        weights = weights / (weights.sum() + FUSION_EPS)
        fused = inputs[0] * weights[0]
        for i in range(1, len(inputs)):
            fused = fused + inputs[i] * weights[i]
        return self.conv(self.act(fused))


def _upsample(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


def _downsample(x: torch.Tensor) -> torch.Tensor:
    return F.max_pool2d(x, kernel_size=3, stride=2, padding=1)


class BiFPNCell(nn.Module):
    """One top-down + bottom-up pass over L levels (finest first), all of the same width."""

    def __init__(self, num_levels: int, channels: int, act: str, bn_eps: float,
                 bn_momentum: float) -> None:
        super().__init__()
        kw = {"channels": channels, "act": act, "bn_eps": bn_eps, "bn_momentum": bn_momentum}
        # top_down[i] makes the intermediate of level i (levels L-2 .. 0, 0 is the finest).
        self.top_down = nn.ModuleList(FusionNode(2, **kw) for _ in range(num_levels - 1))
        # bottom_up[i] makes the output of level i + 1; the coarsest has no intermediate.
        self.bottom_up = nn.ModuleList(
            FusionNode(3 if i < num_levels - 2 else 2, **kw) for i in range(num_levels - 1)
        )

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        num_levels = len(features)
        inter: list[torch.Tensor | None] = [None] * num_levels
        prev = features[-1]
        for level in range(num_levels - 2, -1, -1):
            prev = self.top_down[level]([features[level], _upsample(prev)])
            inter[level] = prev
        outputs = [prev]  # the finest intermediate is the finest output
        for level in range(1, num_levels):
            down = _downsample(outputs[-1])
            node = self.bottom_up[level - 1]
            if level < num_levels - 1:
                mid = inter[level]
                assert mid is not None
                outputs.append(node([features[level], mid, down]))
            else:
                outputs.append(node([features[level], down]))
        return outputs


class BiFPN(nn.Module):
    """Backbone [P3, P4, P5] -> fused [P3..P7], each (B, channels, H/2^l, W/2^l)."""

    def __init__(self, in_channels: list[int], channels: int, cells: int, act: str = "silu",
                 num_levels: int = 5, bn_eps: float = 1e-3, bn_momentum: float = 0.01) -> None:
        super().__init__()
        if num_levels < len(in_channels):
            raise ValueError("num_levels must cover every backbone feature")
        self.num_extra = num_levels - len(in_channels)
        self.lateral = nn.ModuleList(
            ConvBn1x1(c, channels, bn_eps, bn_momentum) for c in in_channels
        )
        # P6 is pooled from P5 after this 1x1 conv; P7 is pooled from P6.
        self.extra_conv = (ConvBn1x1(in_channels[-1], channels, bn_eps, bn_momentum)
                           if self.num_extra else None)
        self.cells = nn.ModuleList(
            BiFPNCell(num_levels, channels, act, bn_eps, bn_momentum) for _ in range(cells)
        )

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        levels = [lat(f) for lat, f in zip(self.lateral, features, strict=True)]
        if self.extra_conv is not None:
            extra = _downsample(self.extra_conv(features[-1]))
            levels.append(extra)
            for _ in range(self.num_extra - 1):
                extra = _downsample(extra)
                levels.append(extra)
        for cell in self.cells:
            levels = cell(levels)
        return levels
