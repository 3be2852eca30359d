"""EfficientNet backbones: published scaling, stage-end features, Lite0 specifics."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from geograph_cli.model.backbone import (
    EfficientNet,
    SqueezeExcite,
    round_channels,
    round_repeats,
    same_padding,
)
from geograph_cli.model.config import EFFICIENTNET_SCALING, BackboneConfig


def test_rounding_rules() -> None:
    assert round_channels(32, 1.0) == 32
    assert round_channels(32, 1.1) == 32  # 35.2 -> 32 (not under 90 %)
    assert round_channels(320, 1.8) == 576
    assert round_channels(1280, 2.0) == 2560
    assert round_repeats(3, 1.1) == 4
    assert same_padding(224, 3, 2) == (0, 1)
    assert same_padding(224, 5, 2) == (1, 2)
    assert same_padding(7, 3, 1) == (1, 1)


def _count_blocks(name: str) -> tuple[int, list[int]]:
    net = EfficientNet(BackboneConfig.from_name(name))
    return len(net.blocks), net.feature_channels


def test_published_block_counts_and_channels() -> None:
    # Block counts and P3..P5 channels of the published B0, B3 and B7 (Tan & Le 2019).
    assert _count_blocks("efficientnet_b0") == (16, [40, 112, 320])
    assert _count_blocks("efficientnet_b3") == (26, [48, 136, 384])
    assert _count_blocks("efficientnet_b7") == (55, [80, 224, 640])
    assert set(EFFICIENTNET_SCALING) >= {f"efficientnet_b{i}" for i in range(8)}


def test_lite0_has_no_se_and_relu6() -> None:
    lite = EfficientNet(BackboneConfig.from_name("efficientnet_lite0"), with_classifier=True)
    b0 = EfficientNet(BackboneConfig.from_name("efficientnet_b0"))
    assert not any(isinstance(m, SqueezeExcite) for m in lite.modules())
    assert any(isinstance(m, SqueezeExcite) for m in b0.modules())
    assert any(isinstance(m, nn.ReLU6) for m in lite.modules())
    assert not any(isinstance(m, nn.SiLU) for m in lite.modules())
    assert lite.stem.conv.out_channels == 32 and lite.head is not None
    assert lite.head.conv.out_channels == 1280


@pytest.mark.parametrize("name", ["efficientnet_lite0", "efficientnet_b0"])
def test_feature_strides_at_2_to_1(name: str) -> None:
    net = EfficientNet(BackboneConfig.from_name(name)).eval()
    with torch.no_grad():
        feats = net(torch.randn(1, 3, 128, 256))
    assert [tuple(f.shape[-2:]) for f in feats] == [(16, 32), (8, 16), (4, 8)]
    assert [f.shape[1] for f in feats] == net.feature_channels


def test_unknown_backbone() -> None:
    with pytest.raises(ValueError, match="unknown backbone"):
        BackboneConfig.from_name("resnet50")
