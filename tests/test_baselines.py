"""Geometry-only baseline: detections from exact poses cluster into the true objects."""

from __future__ import annotations

import numpy as np

from geograph_cli.evaluation.baselines import (
    OTHER_OBJECT_CEILING,
    SAME_OBJECT_FLOOR,
    geometry_association,
    ground_proximity,
)
from geograph_cli.geometry import Equirectangular, LocalFrame, haversine_m, local_to_pixel
from geograph_cli.training.samples import ViewSample, collate_scenes

W, H = 512, 256
ORIGIN = (34.1478, -118.1445)


def make_scene(cams_en: list[tuple[float, float, float]],
               objects_en: dict[int, tuple[float, float]],
               seen: dict[int, list[int]]) -> tuple:
    """A one-scene batch; cams (east, north, heading), objects by id, seen: view -> ids.

    Returns the batch, the detections' view (d,), boxes (d, 4), true ids (d,), and the
    objects' lat/lon by id. Boxes stand exactly on each object's ground point.
    """
    frame = LocalFrame(*ORIGIN)
    camera = Equirectangular(W, H)
    views, det_view, det_boxes, det_ids = [], [], [], []
    truth = {k: tuple(float(v) for v in frame.to_geo(*en)) for k, en in objects_en.items()}
    for v, (ce, cn, heading) in enumerate(cams_en):
        boxes = []
        for k in seen[v]:
            oe, on = objects_en[k]
            x, y = local_to_pixel(camera, heading, oe - ce, on - cn)
            boxes.append([float(x) - 4, float(y) - 30, float(x) + 4, float(y)])
            det_view.append(v)
            det_ids.append(k)
        lat, lon = frame.to_geo(ce, cn)
        b = np.array(boxes, dtype=np.float32).reshape(-1, 4)
        det_boxes.append(b)
        views.append(ViewSample(
            image_id=f"img{v}", image=np.zeros((H, W, 3), np.float32), boxes=b,
            labels=np.zeros(len(b), np.int64), instance_ids=np.array(seen[v], np.int64),
            difficult=np.zeros(len(b), bool),
            obj_latlon=np.array([truth[k] for k in seen[v]], float).reshape(-1, 2),
            lat=float(lat), lon=float(lon), heading_deg=heading, height_m=3.0,
            camera=camera.to_dict()))
    batch = collate_scenes([views])
    return (batch, np.array(det_view), np.concatenate(det_boxes), np.array(det_ids), truth)


def street() -> tuple:
    cams = [(0.0, 0.0, 0.0), (10.0, 0.0, 90.0), (20.0, 0.0, 45.0)]
    objects = {1: (5.0, 8.0), 2: (15.0, 9.0), 3: (30.0, -12.0)}
    seen = {0: [1, 2], 1: [1, 2], 2: [1, 2, 3]}  # object 3: one view only
    return make_scene(cams, objects, seen)


def test_detections_cluster_into_their_objects_with_exact_positions() -> None:
    batch, view, boxes, ids, truth = street()
    g = geometry_association(batch, view, boxes)
    # Same object <=> same cluster, for every pair of detections.
    for i in range(len(ids)):
        for j in range(len(ids)):
            assert (g.object_id[i] == g.object_id[j]) == (ids[i] == ids[j])
    assert g.object_id.min() >= 0 and len(g.object_lat) == 3
    for k in (1, 2, 3):
        obj = g.object_id[ids == k][0]
        err = haversine_m(g.object_lat[obj], g.object_lon[obj], *truth[k])
        # Exact poses: triangulation (and the one-view flat-ground point) is exact up to
        # the pixel rounding of the boxes.
        assert err < 0.6, (k, err)
    assert g.object_views[g.object_id[ids == 3][0]] == 1
    assert g.object_views[g.object_id[ids == 1][0]] == 3


def test_edge_scores_threshold_back_to_the_clustering() -> None:
    batch, view, boxes, ids, _ = street()
    g = geometry_association(batch, view, boxes)
    s = g.edge_scores
    assert s.shape == (len(ids), len(ids)) and np.allclose(s, s.T)
    same = g.object_id[:, None] == g.object_id[None, :]
    off = ~np.eye(len(ids), dtype=bool)
    assert np.all(s[same & off] >= SAME_OBJECT_FLOOR)
    assert np.all(s[~same] <= OTHER_OBJECT_CEILING)


def test_empty_scene_gives_empty_association() -> None:
    batch, *_ = street()
    g = geometry_association(batch, np.zeros(0, int), np.zeros((0, 4)))
    assert g.edge_scores.shape == (0, 0) and len(g.object_id) == 0 and len(g.object_lat) == 0


def test_ground_proximity_known_values() -> None:
    ground = np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, np.nan]])
    q = ground_proximity(ground, sigma_m=5.0)
    assert np.isclose(q[0, 1], np.exp(-25.0 / 50.0))
    assert q[0, 0] == 1.0 and q[0, 2] == 0.0 and q[2, 2] == 0.0
