"""Offline ImageNet weights: every tensor loaded, predictions equal a functional reference."""

from __future__ import annotations

import logging
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from geograph_cli.errors import DataError
from geograph_cli.model.backbone import EfficientNet
from geograph_cli.model.config import BackboneConfig, DetectorConfig
from geograph_cli.model.detector import build_detector
from geograph_cli.model.pretrained import (
    lite0_imagenet_path,
    load_backbone_state,
    load_pretrained_backbone,
    read_state_dict,
)

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
# Blocks of the published B0/Lite0 layout whose depthwise conv has stride 2.
STRIDE2_BLOCKS = {1, 3, 5, 11}


@pytest.fixture(scope="module")
def raw() -> dict[str, torch.Tensor]:
    return read_state_dict(lite0_imagenet_path())


@pytest.fixture(scope="module")
def classifier(raw: dict[str, torch.Tensor]) -> EfficientNet:
    net = EfficientNet(BackboneConfig.from_name("efficientnet_lite0"), with_classifier=True)
    load_backbone_state(net, raw)
    return net.eval()


def _tf_same(x: torch.Tensor, kernel: int, stride: int) -> torch.Tensor:
    pads = []
    for size in (x.shape[-1], x.shape[-2]):
        total = max((-(-size // stride) - 1) * stride + kernel - size, 0)
        pads += [total // 2, total - total // 2]
    return F.pad(x, pads)


def _reference_lite0(sd: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """EfficientNet-Lite0 written directly on the lukemelas state dict (ReLU6, no SE)."""

    def bn(t: torch.Tensor, prefix: str) -> torch.Tensor:
        return F.batch_norm(t, sd[f"{prefix}.running_mean"], sd[f"{prefix}.running_var"],
                            sd[f"{prefix}.weight"], sd[f"{prefix}.bias"], False, 0.0, 1e-3)

    def conv(t: torch.Tensor, weight: torch.Tensor, stride: int = 1, groups: int = 1):
        return F.conv2d(_tf_same(t, weight.shape[-1], stride), weight, None, stride, 0, 1, groups)

    x = F.relu6(bn(conv(x, sd["_conv_stem.weight"], 2), "_bn0"))
    num_blocks = len({k.split(".")[1] for k in sd if k.startswith("_blocks.")})
    for i in range(num_blocks):
        p = f"_blocks.{i}."
        block_in = x
        if p + "_expand_conv.weight" in sd:
            x = F.relu6(bn(conv(x, sd[p + "_expand_conv.weight"]), p + "_bn0"))
        stride = 2 if i in STRIDE2_BLOCKS else 1
        x = F.relu6(bn(conv(x, sd[p + "_depthwise_conv.weight"], stride, x.shape[1]),
                       p + "_bn1"))
        x = bn(conv(x, sd[p + "_project_conv.weight"]), p + "_bn2")
        if stride == 1 and x.shape == block_in.shape:
            x = x + block_in
    x = F.relu6(bn(conv(x, sd["_conv_head.weight"]), "_bn1")).mean((2, 3))
    return F.linear(x, sd["_fc.weight"], sd["_fc.bias"])


def test_every_tensor_loaded(raw: dict[str, torch.Tensor], classifier: EfficientNet) -> None:
    own = classifier.state_dict()
    assert len(own) == len(raw) == 296
    assert torch.equal(own["stem.conv.weight"], raw["_conv_stem.weight"])
    assert torch.equal(own["blocks.15.project.bn.running_var"], raw["_blocks.15._bn2.running_var"])
    assert torch.equal(own["fc.weight"], raw["_fc.weight"])
    # A detection backbone (no classifier) uses all but the head, and says which it skipped.
    backbone = EfficientNet(BackboneConfig.from_name("efficientnet_lite0"))
    report = load_backbone_state(backbone, raw)
    assert report.loaded == len(backbone.state_dict()) == 296 - 8
    assert {k.split(".")[0] for k in report.skipped_head} == {"head", "fc"}


def test_predictions_match_functional_reference(raw: dict[str, torch.Tensor],
                                                classifier: EfficientNet) -> None:
    g = torch.Generator().manual_seed(0)
    # Smooth synthetic input: low-frequency noise upsampled, ImageNet-normalised range.
    x = F.interpolate(torch.randn(2, 3, 14, 14, generator=g), size=(224, 224), mode="bilinear")
    with torch.no_grad():
        ours = classifier.classify(x)
        ref = _reference_lite0(raw, x)
    torch.testing.assert_close(ours, ref, atol=1e-4, rtol=1e-4)
    assert torch.equal(ours.topk(5).indices, ref.topk(5).indices)


def _photo(path: Path) -> torch.Tensor:
    from PIL import Image

    image = Image.open(path).convert("RGB")
    side = min(image.size)
    left, top = (image.width - side) // 2, (image.height - side) // 2
    image = image.crop((left, top, left + side, top + side)).resize((224, 224), Image.BILINEAR)
    pixels = torch.from_numpy(np.array(image)).permute(2, 0, 1).float() / 255.0
    return ((pixels - IMAGENET_MEAN) / IMAGENET_STD)[None]


def test_real_photos_give_confident_plausible_classes(realdata: Path,
                                                      classifier: EfficientNet) -> None:
    # A red-headed lizard on a rock, and an Italian church with a bell tower.
    with torch.no_grad():
        lizard = classifier.classify(_photo(realdata / "exif-py/jpg/Kodak_CX7530.jpg"))
        church = classifier.classify(_photo(realdata / "exif-py/gps/DSCN0027.jpg"))
    p_lizard, c_lizard = lizard.softmax(1).max(1)
    assert int(c_lizard) == 42 and float(p_lizard) > 0.5  # ImageNet 42: agama
    p_church, c_church = church.softmax(1).max(1)
    assert int(c_church) in {442, 497, 663} and float(p_church) > 0.5  # bell cote/church/monastery


def _to_timm(key: str) -> str:
    """lukemelas -> timm names, from the B0 stage sizes (independent of our mapper)."""
    stage_sizes = [1, 2, 2, 3, 3, 4, 1]
    top = {"_conv_stem": "conv_stem", "_bn0": "bn1", "_conv_head": "conv_head", "_bn1": "bn2",
           "_fc": "classifier"}
    m = re.fullmatch(r"_blocks\.(\d+)\.(\w+)\.(\w+)", key)
    if not m:
        module, param = key.split(".")
        return f"{top[module]}.{param}"
    flat, module, param = int(m.group(1)), m.group(2), m.group(3)
    stage = next(s for s in range(7) if flat < sum(stage_sizes[: s + 1]))
    j = flat - sum(stage_sizes[:stage])
    names = ({"_depthwise_conv": "conv_dw", "_bn1": "bn1", "_project_conv": "conv_pw",
              "_bn2": "bn2"} if stage == 0 else
             {"_expand_conv": "conv_pw", "_bn0": "bn1", "_depthwise_conv": "conv_dw",
              "_bn1": "bn2", "_project_conv": "conv_pwl", "_bn2": "bn3"})
    return f"blocks.{stage}.{j}.{names[module]}.{param}"


def test_timm_layout_loads_the_same_tensors(raw: dict[str, torch.Tensor],
                                            classifier: EfficientNet) -> None:
    timm_sd = {_to_timm(k): v for k, v in raw.items()}
    net = EfficientNet(BackboneConfig.from_name("efficientnet_lite0"), with_classifier=True)
    report = load_backbone_state(net, timm_sd)
    assert report.layout == "timm" and report.loaded == 296
    want = classifier.state_dict()
    assert all(torch.equal(v, want[k]) for k, v in net.state_dict().items())


def test_mismatches_are_named(raw: dict[str, torch.Tensor], tmp_path: Path) -> None:
    net = EfficientNet(BackboneConfig.from_name("efficientnet_lite0"))
    missing = {k: v for k, v in raw.items() if k != "_blocks.3._bn1.running_mean"}
    with pytest.raises(ValueError, match=r"missing 1: blocks\.3\.dw\.bn\.running_mean"):
        load_backbone_state(net, missing)
    extra = {**raw, "_blocks.3._se_reduce.weight": torch.zeros(6, 144, 1, 1)}
    with pytest.raises(ValueError, match=r"unexpected 1: blocks\.3\.se\.reduce\.weight"):
        load_backbone_state(net, extra)
    with pytest.raises(ValueError, match="fit no EfficientNet module: _blocks.0.bogus"):
        load_backbone_state(net, {**raw, "_blocks.0.bogus.weight": torch.zeros(1)})
    b0 = EfficientNet(BackboneConfig.from_name("efficientnet_b0"))
    with pytest.raises(ValueError, match="missing .*se"):
        load_backbone_state(b0, raw)  # Lite0 weights lack B0's squeeze-excitation
    wrong = {**raw, "_conv_stem.weight": torch.zeros(16, 3, 3, 3)}
    path = tmp_path / "wrong.pth"
    torch.save(wrong, path)
    with pytest.raises(DataError, match=r"wrong\.pth: .*shape mismatch 1: stem\.conv\.weight"):
        load_pretrained_backbone(net, path)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="cannot read weights"):
        load_pretrained_backbone(net, tmp_path / "junk.pth")
    with pytest.raises(DataError, match="not found"):
        load_pretrained_backbone(net, tmp_path / "absent.pth")


def test_random_init_is_logged_and_detector_loads(caplog: pytest.LogCaptureFixture,
                                                  raw: dict[str, torch.Tensor]) -> None:
    b0 = EfficientNet(BackboneConfig.from_name("efficientnet_b0"))
    with caplog.at_level(logging.WARNING, logger="geograph_cli.model.pretrained"):
        assert load_pretrained_backbone(b0) is None
    assert "random initialisation" in caplog.text
    cfg = DetectorConfig(image_size=(128, 256), fpn_channels=16, fpn_cells=1, head_repeats=1)
    model = build_detector(cfg)
    assert torch.equal(model.backbone.stem.conv.weight, raw["_conv_stem.weight"])
    scratch = build_detector(replace(cfg, pretrained=False))
    assert not torch.equal(scratch.backbone.stem.conv.weight, raw["_conv_stem.weight"])
