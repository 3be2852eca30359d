"""Refinement of a map (mapping.refine): how the views of an object are weighed."""

from __future__ import annotations

import numpy as np

from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.refine import RefineOptions, refine_map


def _street_with_biased_far_views(bias_deg: float) -> dict:
    """Cameras every 5 m along y = 0 (exact GPS and compass), trees every 10 m on the kerb
    y = 7 m, each seen from the cameras within 40 m; views beyond 20 m read their bearing
    bias_deg off (as a far box cut by nearer trees in line does), near views are exact."""
    cams = np.stack([np.arange(0.0, 101.0, 5.0), np.zeros(21)], 1)
    trees = np.stack([np.arange(5.0, 100.0, 10.0), np.full(10, 7.0)], 1)
    d = np.linalg.norm(cams[:, None] - trees[None], axis=2)
    cam, obj = np.nonzero(d < 40.0)
    delta = trees[obj] - cams[cam]
    bearing = np.degrees(np.arctan2(delta[:, 0], delta[:, 1]))
    bearing = bearing + np.where(d[cam, obj] > 20.0, bias_deg, 0.0)
    t = np.radians(bearing)
    pos = cams[cam] + d[cam, obj][:, None] * np.stack([np.sin(t), np.cos(t)], 1)
    n, m = len(cam), len(cams)
    boxes = np.zeros((n, 4), np.float32)
    boxes[:, 2] = 5.0  # 5 deg of a 360 px panorama: sigma 0.5 deg before the range term
    table = DetectionTable(cam.astype(np.int64), boxes, boxes.copy(), np.ones(n, np.float32),
                           np.zeros(n, np.int64), np.zeros((n, 0), np.float16))
    images = MapImages([f"c{i}" for i in range(m)], [None] * m, np.zeros(m), np.zeros(m),
                       np.zeros(m), np.zeros(m), [{"kind": "panorama", "width": 360}] * m)
    start = np.array([pos[obj == k].mean(0) for k in range(len(trees))])
    return {"labels": obj.astype(np.int64), "start": start, "table": table,
            "places": DetectionPlaces(pos, cams[cam], bearing), "images": images,
            "trees": trees}


def _object_error_m(street: dict, options: RefineOptions) -> float:
    refined = refine_map(street["labels"], street["start"], street["table"], street["places"],
                         street["images"], options)
    return float(np.hypot(*(refined.obj_pos - street["trees"]).T).mean())


def test_far_views_count_less_than_near_ones() -> None:
    street = _street_with_biased_far_views(1.5)
    by_range = _object_error_m(street, RefineOptions())
    flat = _object_error_m(street, RefineOptions(bearing_range_m=1e9))
    assert by_range < 0.8 * flat  # measured: 0.42 m against 0.65 m


def test_exact_views_refine_to_the_truth_whatever_their_weights() -> None:
    street = _street_with_biased_far_views(0.0)
    assert _object_error_m(street, RefineOptions()) < 0.05
    assert _object_error_m(street, RefineOptions(bearing_range_m=1e9)) < 0.05
