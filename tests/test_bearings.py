"""Geometry-only mapping of bearing rays: synthetic scenes with known objects."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from geograph_cli.bearings.triangulate import (
    NO_OBJECT,
    BearingParams,
    Observations,
    map_bearings,
    pair_intersections,
)


def bearing_to(cam: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Degrees clockwise from north from cam (..., 2) to obj (..., 2)."""
    d = obj - cam
    return np.degrees(np.arctan2(d[..., 0], d[..., 1])) % 360.0


def street_scene(rng: np.random.Generator, n_objects: int = 12, noise_deg: float = 0.7,
                 with_depth: bool = False):
    """Cameras every 8 m along a street (north = 0), objects 6-10 m off either side."""
    cams = np.column_stack([np.arange(0.0, 120.0, 8.0), np.zeros(15)])
    xs = np.linspace(10.0, 110.0, n_objects)
    ys = rng.uniform(6.0, 10.0, n_objects) * np.where(np.arange(n_objects) % 2 == 0, 1, -1)
    objects = np.column_stack([xs, ys])
    rows = []
    for c, cam in enumerate(cams):
        for k, obj in enumerate(objects):
            dist = float(np.hypot(*(obj - cam)))
            if dist < 25.0:
                b = bearing_to(cam, obj) + rng.normal(0.0, noise_deg)
                depth = dist * rng.uniform(0.9, 1.1) if with_depth else np.nan
                rows.append((cam[0], cam[1], b, depth, c, k))
    table = np.asarray(rows)
    obs = Observations.from_arrays(table[:, 0], table[:, 1], table[:, 2], table[:, 3],
                                   table[:, 4].astype(int))
    return obs, objects, table[:, 5].astype(int)


@pytest.mark.parametrize("with_depth", [False, True])
def test_recovers_object_count_and_positions(with_depth: bool) -> None:
    obs, objects, truth_of_obs = street_scene(np.random.default_rng(3), with_depth=with_depth)
    # Exact camera positions here, so no camera-position error in the uncertainty.
    params = BearingParams(max_range_m=30.0, bearing_sigma_deg=1.0, camera_sigma_m=0.0)
    result = map_bearings(obs, params)
    assert len(result) == len(objects)
    est = np.column_stack([result.east, result.north])
    dist, nearest = cKDTree(est).query(objects)
    assert sorted(nearest.tolist()) == list(range(len(objects)))  # one estimate per object
    assert np.max(dist) < 0.6
    # The reported uncertainty is of the size of the actual error.
    unc = result.uncertainty_m[nearest]
    assert np.all(unc < 1.0) and np.all(unc > 0.0)
    assert np.mean(dist < 2.5 * unc) > 0.9
    # Camera GPS error adds to the uncertainty, less so with more views.
    noisy = map_bearings(obs, BearingParams(max_range_m=30.0, bearing_sigma_deg=1.0))
    assert np.all(noisy.uncertainty_m > result.uncertainty_m)
    assert np.all(noisy.uncertainty_m >= np.sqrt(2.0 / noisy.n_views) - 1e-9)
    # Every observation went to the object it came from.
    assert np.array_equal(nearest[truth_of_obs], result.assignment)
    assert np.array_equal(np.bincount(result.assignment), result.n_views)
    assert np.all(result.score > result.n_views) and np.all(result.score < result.n_views + 1)


def test_cannot_link_one_camera_never_gives_two_rays_to_an_object() -> None:
    # Camera 0 sees the object twice (a duplicate detection, 1 degree apart); the object
    # keeps only one of them.
    obj = np.array([0.0, 10.0])
    cams = np.array([[-8.0, 0.0], [-8.0, 0.0], [8.0, 0.0], [0.0, -5.0]])
    b = bearing_to(cams, obj) + np.array([0.0, 1.0, 0.0, 0.0])
    obs = Observations.from_arrays(cams[:, 0], cams[:, 1], b, camera=np.array([0, 0, 1, 2]))
    result = map_bearings(obs)
    assert len(result) == 1 and result.n_views.tolist() == [3]
    members = np.flatnonzero(result.assignment == 0)
    assert len(set(obs.camera[members].tolist())) == 3
    assert result.assignment[1] == NO_OBJECT
    # Without camera ids, distinct positions define the cameras: same answer.
    same = map_bearings(Observations.from_arrays(cams[:, 0], cams[:, 1], b))
    assert same.n_views.tolist() == [3]


def test_two_rays_from_one_camera_never_make_an_object() -> None:
    cams = np.zeros((2, 2))
    obs = Observations.from_arrays(cams[:, 0], cams[:, 1], [10.0, 80.0])
    assert len(pair_intersections(obs, BearingParams())[0]) == 0
    assert len(map_bearings(obs)) == 0


def test_parallel_rays_give_no_object_but_depth_gives_single_views() -> None:
    obs = Observations.from_arrays([0.0, 5.0], [0.0, 0.0], [0.0, 0.0], depth=[10.0, 12.0])
    assert len(map_bearings(obs)) == 0
    lone = map_bearings(obs, BearingParams(single_view=True))
    assert lone.n_views.tolist() == [1, 1]
    np.testing.assert_allclose(np.column_stack([lone.east, lone.north]),
                               [[0.0, 10.0], [5.0, 12.0]], atol=1e-9)
    assert lone.assignment.tolist() == [0, 1]
    assert np.all(lone.uncertainty_m > 2.0)  # a depth-only position is vague
    # Without depth nothing can place a lone ray.
    no_depth = Observations.from_arrays([0.0, 5.0], [0.0, 0.0], [0.0, 0.0])
    assert len(map_bearings(no_depth, BearingParams(single_view=True))) == 0


def test_rays_crossing_behind_a_camera_are_not_an_object() -> None:
    # The lines cross at (0, 10), but camera B looks away from that point.
    cams = np.array([[-10.0, 0.0], [10.0, 15.0]])
    toward = bearing_to(cams, np.array([0.0, 10.0]))
    obs = Observations.from_arrays(cams[:, 0], cams[:, 1], [toward[0], (toward[1] + 180) % 360])
    assert len(pair_intersections(obs, BearingParams())[0]) == 0
    assert len(map_bearings(obs)) == 0
    ahead = Observations.from_arrays(cams[:, 0], cams[:, 1], toward)
    result = map_bearings(ahead)
    assert len(result) == 1
    assert result.east[0] == pytest.approx(0.0, abs=1e-6)
    assert result.north[0] == pytest.approx(10.0, abs=1e-6)


def test_max_range_and_depth_consistency_reject_crossings() -> None:
    cams = np.array([[-30.0, 0.0], [30.0, 0.0]])
    obj = np.array([0.0, 30.0])  # 42 m from each camera
    b = bearing_to(cams, obj)
    obs = Observations.from_arrays(cams[:, 0], cams[:, 1], b)
    assert len(map_bearings(obs, BearingParams(max_range_m=40.0))) == 0
    assert len(map_bearings(obs, BearingParams(max_range_m=50.0))) == 1
    wrong_depth = Observations.from_arrays(cams[:, 0], cams[:, 1], b, depth=[10.0, 10.0])
    assert len(map_bearings(wrong_depth)) == 0
    right_depth = Observations.from_arrays(cams[:, 0], cams[:, 1], b, depth=[21.0, 21.0])
    assert len(map_bearings(right_depth, BearingParams(depth_scale=2.0))) == 1


def test_a_third_ray_that_misses_is_left_out() -> None:
    obj = np.array([0.0, 10.0])
    cams = np.array([[-8.0, 0.0], [8.0, 0.0], [0.0, -5.0]])
    b = bearing_to(cams, obj)
    b[2] += 20.0  # misses by ~5 m
    result = map_bearings(Observations.from_arrays(cams[:, 0], cams[:, 1], b))
    assert result.n_views.tolist() == [2]
    assert result.assignment.tolist() == [0, 0, NO_OBJECT]


def test_empty_and_invalid_inputs() -> None:
    empty = Observations.from_arrays([], [], [])
    result = map_bearings(empty)
    assert len(result) == 0 and len(result.assignment) == 0
    with pytest.raises(ValueError, match="differ in length"):
        Observations.from_arrays([0.0], [0.0, 1.0], [0.0])
    with pytest.raises(ValueError, match="finite"):
        Observations.from_arrays([0.0], [0.0], [np.nan])
    with pytest.raises(ValueError, match="max_range_m"):
        BearingParams(max_range_m=0.0)
    with pytest.raises(ValueError, match="min_views"):
        BearingParams(min_views=1)
    # Zero or negative depth means "no depth".
    obs = Observations.from_arrays([0.0, 1.0], [0.0, 0.0], [0.0, 370.0], depth=[0.0, -1.0])
    assert np.isnan(obs.depth).all() and obs.bearing_deg[1] == pytest.approx(10.0)


def test_a_city_block_of_thousands_of_rays() -> None:
    # 6 parallel streets 40 m apart, a camera every 10 m, an object every 15 m on alternate
    # sides; every camera sees every object within 35 m (about 1,700 rays).
    rng = np.random.default_rng(11)
    cams, objects = [], []
    for street in range(6):
        y = street * 40.0
        xs = np.arange(0.0, 500.0, 10.0)
        cams.append(np.column_stack([xs, np.full_like(xs, y)]))
        ox = np.arange(5.0, 500.0, 15.0)
        objects.append(np.column_stack([ox + rng.normal(0, 2, len(ox)),
                                        y + np.where(np.arange(len(ox)) % 2 == 0, 7.0, -7.0)]))
    cams, objects = np.vstack(cams), np.vstack(objects)
    tree = cKDTree(objects)
    rows = [(c, k) for c in range(len(cams)) for k in tree.query_ball_point(cams[c], 35.0)]
    cam_of, obj_of = np.array(rows).T
    b = bearing_to(cams[cam_of], objects[obj_of]) + rng.normal(0, 0.7, len(rows))
    obs = Observations.from_arrays(cams[cam_of, 0], cams[cam_of, 1], b, camera=cam_of)
    assert len(obs) > 1500
    result = map_bearings(obs, BearingParams(max_range_m=40.0, bearing_sigma_deg=1.0))
    est = np.column_stack([result.east, result.north])
    recall = np.mean(cKDTree(est).query(objects)[0] < 1.0)
    precision = np.mean(tree.query(est)[0] < 1.0)
    assert recall > 0.97 and precision > 0.97
