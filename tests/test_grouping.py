"""Scene grouping: radius, heading rule for pinholes, scene sizes, splits, dedupe, extents."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.data.grouping import chord_for_arc, group_cameras, group_poses, sphere_xyz
from geograph_cli.data.records import CameraRecord
from geograph_cli.geometry import LocalFrame, haversine_m

PANO = {"kind": "equirectangular", "width": 128, "height": 64}
PIN = {"kind": "pinhole", "width": 160, "height": 90, "hfov_deg": 90.0}


def _street_cameras(n: int, seed: int, spread_m: float = 200.0, split: str = "") -> list[
        CameraRecord]:
    rng = np.random.default_rng(seed)
    frame = LocalFrame(34.1478, -118.1445)
    east, north = rng.uniform(0, spread_m, n), rng.uniform(0, spread_m / 4, n)
    lat, lon = frame.to_geo(east, north)
    heading = rng.uniform(0, 360, n)
    pinhole = rng.random(n) < 0.5
    return [CameraRecord(f"i{k:04d}", f"i{k}.jpg", float(lat[k]), float(lon[k]),
                         float(heading[k]), PIN if pinhole[k] else PANO, split=split)
            for k in range(n)]


def _heading_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scenes_respect_radius_heading_and_size(seed: int) -> None:
    cams = _street_cameras(300, seed)
    by_id = {c.image_id: c for c in cams}
    radius, views, max_diff = 25.0, 4, 60.0
    scenes = group_cameras(cams, radius_m=radius, views=views, max_heading_diff_deg=max_diff)
    assert {s.image_ids[0] for s in scenes} <= set(by_id)
    for scene in scenes:
        seed_cam = by_id[scene.image_ids[0]]
        assert 1 <= len(scene.image_ids) <= views
        assert len(set(scene.image_ids)) == len(scene.image_ids)
        for other in (by_id[i] for i in scene.image_ids[1:]):
            assert haversine_m(seed_cam.lat, seed_cam.lon, other.lat, other.lon) <= radius + 1e-6
            if seed_cam.camera["kind"] == other.camera["kind"] == "pinhole":
                assert _heading_diff(seed_cam.heading_deg, other.heading_deg) <= max_diff + 1e-9
    # Where enough admissible neighbours exist, the scene is full (checked by brute force).
    for scene in scenes:
        s = by_id[scene.image_ids[0]]
        admissible = [
            c for c in cams if c is not s
            and haversine_m(s.lat, s.lon, c.lat, c.lon) <= radius
            and not (s.camera["kind"] == c.camera["kind"] == "pinhole"
                     and _heading_diff(s.heading_deg, c.heading_deg) > max_diff)
        ]
        assert len(scene.image_ids) == min(views, 1 + len(admissible))
        # ... and they are the nearest admissible ones.
        dist = sorted(haversine_m(s.lat, s.lon, c.lat, c.lon) for c in admissible)
        got = [float(haversine_m(s.lat, s.lon, by_id[i].lat, by_id[i].lon))
               for i in scene.image_ids[1:]]
        assert got == pytest.approx(dist[: views - 1])


def test_identical_scenes_are_kept_once_and_isolated_images_are_alone() -> None:
    frame = LocalFrame(51.5, -0.14)
    lat, lon = frame.to_geo(np.array([0.0, 1.0, 2.0, 500.0]), np.zeros(4))
    cams = [CameraRecord(f"c{k}", "", float(lat[k]), float(lon[k]), 0.0, PANO) for k in range(4)]
    scenes = group_cameras(cams, radius_m=10.0, views=4)
    assert [sorted(s.image_ids) for s in scenes] == [["c0", "c1", "c2"], ["c3"]]
    assert all(s.source == "group" and s.scene_id == f"g-{s.image_ids[0]}" for s in scenes)


def test_neighbours_stay_in_the_seed_split() -> None:
    train = _street_cameras(40, 5, spread_m=30.0, split="train")
    test = [CameraRecord(f"t{c.image_id}", "", c.lat, c.lon, c.heading_deg, c.camera,
                         split="test") for c in _street_cameras(40, 6, spread_m=30.0)]
    scenes = group_cameras(train + test, radius_m=50.0, views=4)
    split_of = {c.image_id: c.split for c in train + test}
    for scene in scenes:
        assert {split_of[i] for i in scene.image_ids} == {scene.split}
    assert all(len(s.image_ids) == 4 for s in scenes)


def test_seeds_limit_which_images_start_scenes() -> None:
    cams = _street_cameras(50, 3, spread_m=40.0)
    scenes = group_cameras(cams, radius_m=30.0, seeds=["i0001", "i0007"])
    assert [s.image_ids[0] for s in scenes] == ["i0001", "i0007"]


def test_opposite_pinholes_never_pair_but_panoramas_pair_with_all() -> None:
    frame = LocalFrame(48.85, 2.35)
    lat, lon = frame.to_geo(np.array([0.0, 3.0, 6.0]), np.zeros(3))
    rows = group_poses(lat, lon, np.array([0.0, 180.0, 90.0]), np.array([True, True, False]),
                       radius_m=10.0, views=3)
    members = {int(r[0]): {int(i) for i in r if i >= 0} for r in rows}
    assert 1 not in members[0] and 0 not in members[1]
    assert members[2] == {0, 1, 2}


def test_pinhole_with_unknown_heading_pairs_with_panoramas_only() -> None:
    frame = LocalFrame(48.85, 2.35)
    lat, lon = frame.to_geo(np.array([0.0, 2.0, 4.0]), np.zeros(3))
    rows = group_poses(lat, lon, np.array([np.nan, 10.0, 0.0]), np.array([True, True, False]),
                       radius_m=10.0, views=3)
    members = {int(r[0]): {int(i) for i in r if i >= 0} for r in rows}
    assert members[0] == {0, 2} and members[1] == {1, 2}


def test_chord_test_equals_haversine_test_far_from_any_origin() -> None:
    # Two pairs 29.9 m and 30.1 m apart, 3000 km from each other: one frame-free criterion.
    lat = np.array([10.0, 10.0, 40.0, 40.0])
    step = 29.9 / 6_371_000.0 * 180.0 / np.pi
    step2 = 30.1 / 6_371_000.0 * 180.0 / np.pi
    lat[1] += step
    lat[3] += step2
    lon = np.array([20.0, 20.0, 50.0, 50.0])
    xyz = sphere_xyz(lat, lon)
    chord = chord_for_arc(30.0)
    assert np.linalg.norm(xyz[0] - xyz[1]) <= chord < np.linalg.norm(xyz[2] - xyz[3])
    rows = group_poses(lat, lon, np.zeros(4), np.zeros(4, bool), radius_m=30.0, views=2)
    assert sorted(tuple(sorted(int(i) for i in r if i >= 0)) for r in rows) == [(0, 1), (2,),
                                                                                (3,)]


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError):
        group_poses(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2, bool), views=0)
    with pytest.raises(ValueError):
        group_poses(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2, bool), radius_m=0.0)
    assert group_cameras([]) == []
