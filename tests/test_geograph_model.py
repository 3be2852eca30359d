"""The joint model on a tiny fake SceneBatch: losses, gradients to the backbone, inference."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from geograph_cli.geometry import Equirectangular, Pinhole
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.config import BackboneConfig, DetectorConfig
from geograph_cli.model.geograph import (
    GeoGraphConfig,
    GeoGraphModel,
    geograph_losses,
    infer_scenes,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


TINY_DETECTOR = DetectorConfig(
    backbone=BackboneConfig(width=0.25, depth=0.34, drop_path_rate=0.0), image_size=(128, 256),
    fpn_channels=16, fpn_cells=1, head_repeats=1, pretrained=False)


def tiny_config(**changes: object) -> GeoGraphConfig:
    base = GeoGraphConfig(detector=TINY_DETECTOR, gnn_hidden=16, geo_hidden=16,
                          max_neg_per_view=8, max_nodes_per_scene=48)
    return replace(base, **changes)


def fake_batch() -> SceneBatch:
    """Two scenes: 2 panoramas and 2 views (a panorama and a pinhole), objects on the ground."""
    torch.manual_seed(0)
    v = 4
    pano, pin = Equirectangular(256, 128).to_dict(), Pinhole(256, 128, 90.0).to_dict()
    boxes = [torch.tensor([[40.0, 60, 64, 100], [150, 70, 170, 96]]),
             torch.tensor([[100.0, 58, 130, 104]]),
             torch.tensor([[20.0, 66, 44, 98], [200, 60, 230, 110]]),
             torch.tensor([[90.0, 64, 140, 120]])]
    return SceneBatch(
        images=torch.randn(v, 3, 128, 256), view_scene=torch.tensor([0, 0, 1, 1]),
        boxes=boxes, labels=[torch.zeros(len(b), dtype=torch.long) for b in boxes],
        instance_ids=[torch.tensor([0, 1]), torch.tensor([0]), torch.tensor([2, -1]),
                      torch.tensor([2])],
        difficult=[torch.zeros(len(b), dtype=torch.bool) for b in boxes],
        obj_local=[torch.tensor([[4.0, 2.0], [-3.0, -5.0]]), torch.tensor([[4.0, 2.0]]),
                   torch.tensor([[1.0, 6.0], [float("nan"), float("nan")]]),
                   torch.tensor([[1.0, 6.0]])],
        cam_local=torch.tensor([[0.0, 0.0], [8.0, 0.0], [0.0, 0.0], [2.0, 9.0]]),
        cam_heading_deg=torch.tensor([0.0, 270.0, 10.0, 180.0]),
        cam_latlon=torch.tensor([[34.1, -118.1]] * v), cam_height_m=torch.full((v,), 3.0),
        cameras=[pano, pano, pano, pin], scene_origin=torch.tensor([[34.1, -118.1]] * 2),
        image_ids=[f"img{i}" for i in range(v)],
    )


@pytest.mark.parametrize("metadata,head", [("relative", "distance"), ("paper", "paper"),
                                           ("none", "bilinear")])
def test_losses_finite_and_every_head_reaches_the_backbone(metadata: str, head: str) -> None:
    torch.manual_seed(0)
    model = GeoGraphModel(tiny_config(metadata=metadata, edge_head=head))
    losses = geograph_losses(model, fake_batch(), torch.Generator().manual_seed(0))
    assert set(losses) == {"det", "det_cls", "det_box", "reid", "geo", "total"}
    assert all(math.isfinite(float(v.detach())) for v in losses.values())
    assert float(losses["reid"].detach()) > 0 and float(losses["geo"].detach()) > 0
    backbone = [p for p in model.detector.backbone.parameters() if p.requires_grad]
    for name in ("det", "reid", "geo"):
        model.zero_grad()
        losses[name].backward(retain_graph=True)
        grad = sum(float(p.grad.abs().sum()) for p in backbone if p.grad is not None)
        assert grad > 0, f"{name} loss gives no backbone gradient"
    model.zero_grad()
    losses["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_training_step_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = GeoGraphModel(tiny_config(gnn_dropout=0.0))
    batch = fake_batch()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    values = []
    for _ in range(4):
        opt.zero_grad()
        loss = geograph_losses(model, batch, torch.Generator().manual_seed(0))["total"]
        loss.backward()
        opt.step()
        values.append(float(loss.detach()))
    assert values[-1] < values[0]


def test_infer_scenes_shapes_and_object_means() -> None:
    torch.manual_seed(0)
    model = GeoGraphModel(tiny_config()).train()
    results = infer_scenes(model, fake_batch(), score_thr=0.005, nms_iou=0.5,
                           cluster="cannot_link")
    assert model.training  # mode restored
    assert len(results) == 2
    for s, res in enumerate(results):
        d = res.view.shape[0]
        assert d > 0 and set(res.view.tolist()) <= ({0, 1} if s == 0 else {2, 3})
        assert res.boxes.shape == (d, 4) and res.scores.shape == (d,) and res.east.shape == (d,)
        assert res.edge_scores.shape == (d, d)
        k = res.num_objects
        assert sorted(set(res.object_id.tolist())) == list(range(k))
        for j in range(k):
            members = res.object_id == j
            assert math.isclose(res.object_east[j], res.east[members].mean(), abs_tol=1e-4)
            assert res.object_views[j] == members.sum()  # cannot-link: one per view
        assert np.all(np.isfinite(res.object_lat)) and np.all(np.abs(res.object_lat - 34.1) < 0.1)


def test_config_round_trip_and_validation() -> None:
    config = tiny_config(metadata="paper", cluster="cc")
    data = json.loads(json.dumps(config.to_dict()))
    assert GeoGraphConfig.from_dict(data) == config
    assert config.node_dim == 16 + 4 + 4
    with pytest.raises(ValueError, match="metadata"):
        tiny_config(metadata="raw")
    with pytest.raises(ValueError, match="unknown"):
        GeoGraphConfig.from_dict({**data, "colour": 1})
