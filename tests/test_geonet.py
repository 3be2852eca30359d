"""Torch flat-ground projection vs the numpy geometry; metadata encodings; geo net."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from geograph_cli.geometry import Equirectangular, Pinhole, local_to_pixel, pixel_to_local
from geograph_cli.model.geonet import (
    GeoNet,
    geo_inputs,
    geo_loss,
    object_positions,
    refine_positions,
)
from geograph_cli.model.metadata import (
    camera_params,
    ground_offsets,
    metadata_dim,
    node_metadata,
    scene_centres,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


@pytest.mark.parametrize("camera", [Equirectangular(256, 128), Pinhole(320, 240, 70.0)])
def test_torch_projection_matches_numpy(camera: Equirectangular | Pinhole) -> None:
    rng = np.random.default_rng(0)
    n = 50
    x = rng.uniform(0, camera.width, n)
    y = rng.uniform(camera.height * 0.55, camera.height, n)  # below the horizon
    heading, height = 37.0, 2.5
    e, nn_, az, r = pixel_to_local(camera, heading, x, y, height_m=height)
    cam = camera_params([camera.to_dict()]).index(torch.zeros(n, dtype=torch.long))
    te, tn, taz, tr = ground_offsets(cam, torch.full((n,), heading), torch.tensor(x).float(),
                                     torch.tensor(y).float(), torch.full((n,), height),
                                     min_depression_deg=0.01)
    for ours, ref in ((te, e), (tn, nn_), (tr, r)):
        np.testing.assert_allclose(ours.numpy(), ref, rtol=2e-4, atol=2e-3)
    diff = (taz.numpy() - az + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(diff, 0.0, atol=1e-3)


def test_projection_is_differentiable_and_clamped_at_the_horizon() -> None:
    cams = camera_params([Equirectangular(256, 128).to_dict(), Pinhole(200, 100, 90.0).to_dict()])
    view = torch.tensor([0, 0, 1, 1])
    y = torch.tensor([100.0, 10.0, 90.0, 20.0], requires_grad=True)  # 2nd, 4th above horizon
    x = torch.tensor([10.0, 200.0, 50.0, 150.0], requires_grad=True)
    e, n, _, r = ground_offsets(cams.index(view), torch.zeros(4), x, y, torch.full((4,), 3.0),
                                min_depression_deg=2.0)
    assert bool(torch.isfinite(r).all())
    max_range = 3.0 / math.tan(math.radians(2.0))
    assert torch.allclose(r[[1, 3]], torch.full((2,), max_range))
    (e.sum() + n.sum()).backward()
    assert bool(torch.isfinite(y.grad).all()) and y.grad[0] != 0 and y.grad[2] != 0
    assert bool(torch.isfinite(x.grad).all()) and x.grad[0] != 0


def test_metadata_encodings() -> None:
    assert [metadata_dim(k) for k in ("paper", "relative", "none")] == [4, 5, 0]
    with pytest.raises(ValueError, match="metadata"):
        metadata_dim("raw")
    centres = scene_centres(torch.tensor([[0.0, 0.0], [10.0, 0.0], [5.0, 5.0]]),
                            torch.tensor([0, 0, 1]), 2)
    assert torch.allclose(centres, torch.tensor([[5.0, 0.0], [5.0, 5.0]]))
    offset = torch.tensor([[-5.0, 0.0]])
    ground = (torch.tensor([3.0]), torch.tensor([4.0]), torch.tensor([36.87]), torch.tensor([5.0]))
    paper = node_metadata("paper", offset, torch.tensor([90.0]), ground, scale_m=10.0)
    assert torch.allclose(paper, torch.tensor([[-0.5, 0.0, 1.0, 0.0]]), atol=1e-6)
    rel = node_metadata("relative", offset, torch.tensor([90.0]), ground, scale_m=10.0)
    assert torch.allclose(rel, torch.tensor([[-0.2, 0.4, 0.6, 0.8, 0.5]]), atol=1e-4)
    assert node_metadata("none", offset, torch.tensor([90.0]), ground, 10.0).shape == (1, 0)


def test_untrained_geonet_returns_the_projection_and_means_per_object() -> None:
    net = GeoNet()
    ground = (torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]), torch.tensor([90.0, 60.0]),
              torch.tensor([1.0, 2.2]))
    cam = torch.tensor([[10.0, 10.0], [0.0, 0.0]])
    refined = refine_positions(net, cam, ground, torch.zeros(2, 4), scale_m=10.0)
    assert torch.allclose(refined, torch.tensor([[11.0, 10.0], [2.0, 1.0]]))
    pos, counts = object_positions(refined, torch.tensor([0, 0]), 1)
    assert torch.allclose(pos, torch.tensor([[6.5, 5.5]])) and counts.tolist() == [2]


def test_geo_loss_decreases_on_a_toy_problem() -> None:
    """The projection overshoots every range by 20 % (camera height wrong): the net learns it."""
    torch.manual_seed(0)
    n = 128
    az = torch.rand(n) * 360.0
    true_range = 3.0 + torch.rand(n) * 20.0
    a = torch.deg2rad(az)
    truth = torch.stack([true_range * torch.sin(a), true_range * torch.cos(a)], dim=1)
    proj_range = true_range * 1.2
    ground = (proj_range * torch.sin(a), proj_range * torch.cos(a), az, proj_range)
    boxes = torch.rand(n, 4)
    truth[:5] = float("nan")  # unknown positions are left out
    net = GeoNet(hidden_dim=32)
    opt = torch.optim.Adam(net.parameters(), lr=6e-3)
    cam = torch.zeros(n, 2)

    def loss() -> torch.Tensor:
        return geo_loss(refine_positions(net, cam, ground, boxes, 10.0), truth, 10.0)

    with torch.no_grad():
        start = float(loss())
    for _ in range(150):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    with torch.no_grad():
        end = float(loss())
    assert math.isfinite(start) and end < 0.2 * start
    assert geo_inputs(ground, boxes, 10.0).shape == (n, 9)


def test_geo_loss_without_known_positions_is_zero() -> None:
    refined = torch.zeros(3, 2, requires_grad=True)
    value = geo_loss(refined, torch.full((3, 2), float("nan")), 10.0)
    assert float(value.detach()) == 0.0
    value.backward()


def test_relative_encoding_agrees_across_views_of_one_object() -> None:
    """A ground point seen from two cameras gets the same scene position in both views."""
    obj = np.array([6.0, 4.0])
    cams = [Equirectangular(512, 256), Pinhole(400, 300, 80.0)]
    cam_pos = torch.tensor([[0.0, 0.0], [10.0, -6.0]])
    headings = [15.0, 320.0]
    xs, ys = [], []
    for cam, pos, heading in zip(cams, cam_pos.numpy(), headings, strict=True):
        x, y = local_to_pixel(cam, heading, obj[0] - pos[0], obj[1] - pos[1], height_m=2.5)
        assert np.isfinite(x) and np.isfinite(y)
        xs.append(float(x))
        ys.append(float(y))
    params = camera_params([c.to_dict() for c in cams]).index(torch.tensor([0, 1]))
    ground = ground_offsets(params, torch.tensor(headings), torch.tensor(xs), torch.tensor(ys),
                            torch.full((2,), 2.5))
    centre = cam_pos.mean(0)
    enc = node_metadata("relative", cam_pos - centre, torch.tensor(headings), ground, 20.0)
    expected = (torch.tensor(obj, dtype=torch.float32) - centre) / 20.0
    assert torch.allclose(enc[:, :2], expected.expand(2, 2), atol=1e-4)
