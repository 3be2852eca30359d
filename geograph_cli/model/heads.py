"""Class and box heads shared across pyramid levels, with a BatchNorm per level."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .backbone import make_activation
from .bifpn import SeparableConvBn


class SharedHead(nn.Module):
    """repeats x (separable conv -> level BN -> act), then a separable conv predictor.

    forward: P3..P7 (B, C, H_l, W_l) -> (B, A, outputs_per_anchor), A = sum_l H_l W_l K, in
    the anchor order (levels, then cells row-major, then the K anchor types of a cell).
    """

    def __init__(self, channels: int, repeats: int, num_levels: int, anchors_per_cell: int,
                 outputs_per_anchor: int, act: str, prior_bias: float = 0.0,
                 bn_eps: float = 1e-3, bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.outputs_per_anchor = outputs_per_anchor
        self.convs = nn.ModuleList(
            # The level BN that follows makes a pointwise bias redundant.
            SeparableConvBn(channels, channels, bn=False, bias=False) for _ in range(repeats)
        )
        # Conv weights are shared by all levels, but feature statistics differ per level.
        self.level_bns = nn.ModuleList(
            nn.ModuleList(nn.BatchNorm2d(channels, eps=bn_eps, momentum=bn_momentum)
                          for _ in range(num_levels))
            for _ in range(repeats)
        )
        self.act = make_activation(act)
        self.predict = SeparableConvBn(channels, anchors_per_cell * outputs_per_anchor, bn=False)
        assert self.predict.pointwise.bias is not None
        nn.init.constant_(self.predict.pointwise.bias, prior_bias)

        self.fused: nn.ModuleList | None = None

    def fuse_levels(self) -> None:
        """Inference only: fold each level's BN into its own copy of the pointwise convs."""
        self.fused = nn.ModuleList(
            nn.ModuleList(fuse_conv_bn_eval(conv.pointwise, bns[level])
                          for conv, bns in zip(self.convs, self.level_bns, strict=True))
            for level in range(len(self.level_bns[0]) if len(self.level_bns) else 0)
        )

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        batch = features[0].shape[0]
        outputs = []
        for level, x in enumerate(features):
            if self.fused is not None and len(self.convs):
                for conv, pointwise in zip(self.convs, self.fused[level], strict=True):
                    x = self.act(pointwise(conv.depthwise(x)))
            else:
                for conv, bns in zip(self.convs, self.level_bns, strict=True):
                    x = self.act(bns[level](conv(x)))
            x = self.predict(x)
            outputs.append(x.permute(0, 2, 3, 1).reshape(batch, -1, self.outputs_per_anchor))
        return torch.cat(outputs, dim=1)


def prior_logit(prior: float = 0.01) -> float:
    """The class bias that makes every initial probability equal prior."""
    return -math.log((1.0 - prior) / prior)
