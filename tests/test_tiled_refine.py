"""Refinement tile by tile (mapping.tiled_refine) against the map refined in one piece.

A synthetic city of 3 x 3 blocks (100 m): cameras every 10 m along the streets with GPS
noise 2 m and compass noise 2 deg, trees along both kerbs, every tree seen by the cameras
within 25 m with 1 deg of bearing noise; the city starts 25 m east and north of the
origin, so tiles of 175 m cut it into 4, each with 100 m of margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.mapping.detect import DetectionTable, MapImages
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.refine import RefineOptions, refine_map
from geograph_cli.mapping.tiled_refine import (
    assemble_tiles,
    camera_tiles,
    detection_tiles,
    refine_tiles,
)
from geograph_cli.mapping.tiles import make_tiles, owning_tile

TILE, MARGIN = 175.0, 100.0
OPTIONS = RefineOptions(bearing_floor_deg=1.0)


def _city(seed: int = 0, blocks: int = 3) -> dict:
    """Cameras, trees and observations of the city in the module notes."""
    rng = np.random.default_rng(seed)
    side = blocks * 100.0
    along = np.arange(5.0, side, 10.0)
    lines = np.arange(blocks + 1) * 100.0
    ew = np.stack(np.meshgrid(along, lines), -1).reshape(-1, 2)
    cams = np.concatenate([ew, ew[:, ::-1]]) + 25.0
    o_along = np.arange(2.0, side, 4.0)
    kerb = np.concatenate([lines - 7.0, lines + 7.0])
    o_ew = np.stack(np.meshgrid(o_along, kerb), -1).reshape(-1, 2)
    objs = np.concatenate([o_ew, o_ew[:, ::-1]]) + 25.0 + rng.uniform(-1.0, 1.0, (2 * len(o_ew), 2))
    d = np.linalg.norm(cams[:, None] - objs[None], axis=2)
    cam, obj = np.nonzero(d < 25.0)
    gps = cams + rng.normal(0.0, 2.0, cams.shape)
    heading_err = rng.normal(0.0, 2.0, len(cams))
    true_b = np.degrees(np.arctan2(*(objs[obj] - cams[cam]).T[[0, 1]]))
    bearing = true_b - heading_err[cam] + rng.normal(0.0, 1.0, len(cam))
    rng_m = d[cam, obj] * (1.0 + rng.normal(0.0, 0.1, len(cam)))
    t = np.radians(bearing)
    pos = gps[cam] + rng_m[:, None] * np.stack([np.sin(t), np.cos(t)], 1)
    labels = obj.astype(np.int64)
    # The fused positions the map starts from: the mean of each tree's per-view positions.
    start = np.zeros((len(objs), 2))
    np.add.at(start, labels, pos)
    start /= np.bincount(labels, minlength=len(objs))[:, None]
    n = len(cam)
    boxes = np.zeros((n, 4), np.float32)
    boxes[:, 2] = 5.0  # 5 px of a 360 px panorama: 5 deg, sigma = the 1 deg floor
    table = DetectionTable(cam.astype(np.int64), boxes, boxes.copy(), np.ones(n, np.float32),
                           np.zeros(n, np.int64), np.zeros((n, 0), np.float16))
    m = len(cams)
    images = MapImages([f"c{i}" for i in range(m)], [None] * m, np.zeros(m), np.zeros(m),
                       np.zeros(m), np.zeros(m), [{"kind": "panorama", "width": 360}] * m)
    return {"labels": labels, "start": start, "table": table, "truth": objs, "cams": cams,
            "places": DetectionPlaces(pos, gps[cam], bearing), "images": images, "gps": gps}


@pytest.fixture(scope="module")
def city() -> dict:
    return _city()


def _tiled(c: dict, tile: float = TILE, margin: float = MARGIN):  # noqa: ANN202
    tiles = make_tiles(c["gps"], tile, margin)
    results = refine_tiles(tiles, margin, c["labels"], c["start"], c["table"], c["places"],
                           c["images"], c["gps"], OPTIONS)
    return tiles, results, assemble_tiles(results, c["start"], c["places"], len(c["images"]),
                                          OPTIONS.sigma_gps_m)


@pytest.fixture(scope="module")
def whole(city):  # noqa: ANN001, ANN201 - the city refined in one piece
    return refine_map(city["labels"], city["start"], city["table"], city["places"],
                      city["images"], OPTIONS)


@pytest.fixture(scope="module")
def tiled(city):  # noqa: ANN001, ANN201 - (tiles, per-tile results, assembled map)
    return _tiled(city)


def test_tiles_refine_the_city_like_the_whole_map(city, whole, tiled) -> None:
    tiles, results, refined = tiled
    assert len(tiles) == 4 and not any(r.failure for r in results)
    # Each object, camera and detection is given by exactly one tile.
    assert sorted(np.concatenate([r.objects for r in results]).tolist()) == \
        list(range(len(city["start"])))
    assert sorted(np.concatenate([r.cameras for r in results]).tolist()) == \
        list(range(len(city["gps"])))
    assert sorted(np.concatenate([r.rows for r in results]).tolist()) == \
        list(range(len(city["labels"])))
    # A tile differs from the whole map only by the context beyond its margin. Along a
    # street the bearings tie neighbouring cameras far tighter than GPS (2 m) does, so a
    # camera's pose leans on GPS fixes a few hundred metres away; a 100 m margin (the
    # map's default for 30 m windows) leaves a tile's own objects within a few cm of the
    # whole map's. Measured on this city: median 1.0 cm, p99 6.6 cm, max 10.6 cm (before
    # far views counted less: 2.3 / 10.7 / 14.1 cm; with 50 m: p99 66 cm; with a margin
    # covering the city: identical).
    gap = np.hypot(*(refined.obj_pos - whole.obj_pos).T)
    assert np.median(gap) < 0.05 and np.percentile(gap, 99) < 0.15 and gap.max() < 0.25
    cam_gap = np.hypot(*(refined.camera_shift_m - whole.camera_shift_m).T)
    assert cam_gap.max() < 0.25
    assert (refined.outlier != whole.outlier).mean() < 0.001
    # The tiled map is as close to the truth as the whole map, and far closer than the
    # fused starting positions.
    err = np.hypot(*(refined.obj_pos - city["truth"]).T).mean()
    err_whole = np.hypot(*(whole.obj_pos - city["truth"]).T).mean()
    assert err < 1.05 * err_whole
    assert err < 0.6 * np.hypot(*(city["start"] - city["truth"]).T).mean()
    # A camera in a tile's core has that tile's pose; a tile keeps the objects it owns.
    owner = owning_tile(tiles, city["start"])
    for r in results:
        assert tiles[r.tile].holds(city["gps"][r.cameras]).all()
        np.testing.assert_array_equal(refined.camera_shift_m[r.cameras], r.camera_shift_m)
        np.testing.assert_array_equal(refined.heading_shift_deg[r.cameras],
                                      r.heading_shift_deg)
        assert (owner[r.objects] == r.tile).all()
        np.testing.assert_array_equal(refined.obj_pos[r.objects], r.obj_pos)


def test_a_margin_that_covers_the_city_gives_the_whole_map(city, whole) -> None:
    _, _, refined = _tiled(city, margin=400.0)
    np.testing.assert_allclose(refined.obj_pos, whole.obj_pos, atol=1e-6)
    np.testing.assert_allclose(refined.camera_shift_m, whole.camera_shift_m, atol=1e-6)
    np.testing.assert_allclose(refined.det_pos, whole.det_pos, atol=1e-6)


def test_a_detection_takes_the_place_its_objects_tile_gives(city, tiled) -> None:
    tiles, results, refined = tiled
    owner = owning_tile(tiles, city["start"])
    cam_tile = camera_tiles(tiles, city["gps"])[city["table"].image]
    det_tile = detection_tiles(city["labels"], owner, city["table"].image, tiles,
                               camera_tiles(tiles, city["gps"]))
    # With a 100 m margin every camera that sees an object is in its owner's tile.
    assert np.array_equal(det_tile, owner[city["labels"]])
    across = np.flatnonzero(det_tile != cam_tile)
    assert len(across)  # detections of objects across a tile border from their camera
    by_tile = {r.tile: r for r in results}
    for k in across:
        r = by_tile[int(det_tile[k])]
        j = int(np.flatnonzero(r.rows == k)[0])
        np.testing.assert_allclose(refined.det_cam[k], city["places"].cam[k] + r.det_shift_m[j])
        assert refined.det_bearing_deg[k] == city["places"].bearing_deg[k] + r.det_turn_deg[j]
    # A detection in no object takes its camera's core tile's pose.
    labels = city["labels"].copy()
    labels[across[0]] = -1
    det_tile = detection_tiles(labels, owner, city["table"].image, tiles,
                               camera_tiles(tiles, city["gps"]))
    assert det_tile[across[0]] == cam_tile[across[0]]


def test_one_tile_is_the_whole_map_refinement(city, whole) -> None:
    tiles, _, refined = _tiled(city, tile=10_000.0)
    assert len(tiles) == 1
    np.testing.assert_allclose(refined.obj_pos, whole.obj_pos, atol=1e-9)
    np.testing.assert_allclose(refined.camera_shift_m, whole.camera_shift_m, atol=1e-9)


def test_a_tile_with_no_shared_object_leaves_its_cameras_at_gps(city) -> None:
    """Every object in the south-west tile's core + margin keeps one view, and the tile's
    core cameras see nothing else: the tile has nothing to adjust."""
    tiles = make_tiles(city["gps"], TILE, MARGIN)
    sw = 0
    xmin, ymin, xmax, ymax = tiles[sw].bounds
    s = city["start"]
    zone = ((s[:, 0] >= xmin - MARGIN) & (s[:, 0] < xmax + MARGIN)
            & (s[:, 1] >= ymin - MARGIN) & (s[:, 1] < ymax + MARGIN))
    labels, image = city["labels"].copy(), city["table"].image
    first = np.full(len(s), -1)
    first[labels[::-1]] = image[::-1]
    labels[zone[labels] & (image != first[labels])] = -1
    core = camera_tiles(tiles, city["gps"])[image] == sw
    labels[core & (labels >= 0) & ~zone[np.maximum(labels, 0)]] = -1
    _, results, refined = _tiled({**city, "labels": labels})
    r = next(r for r in results if r.tile == sw)
    assert r.failure is None and len(r.cameras)
    assert not r.camera_shift_m.any() and not r.heading_shift_deg.any()
    assert not refined.camera_shift_m[r.cameras].any()
    others = np.concatenate([q.cameras for q in results if q.tile != sw])
    assert refined.camera_shift_m[others].any()  # the other tiles did move theirs


def test_a_failing_tile_keeps_gps_poses_and_the_others_still_refine(city, monkeypatch) -> None:
    import geograph_cli.mapping.refine as refine_module

    real = refine_module.refine_cameras
    calls = []

    def fail_first(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls.append(1)
        if len(calls) == 1:
            raise np.linalg.LinAlgError("reduced camera matrix is not positive definite")
        return real(*args, **kwargs)

    monkeypatch.setattr(refine_module, "refine_cameras", fail_first)
    _, results, refined = _tiled(city)
    assert results[0].failure is not None and "did not solve" in results[0].failure
    assert not refined.camera_shift_m[results[0].cameras].any()
    assert not np.isfinite(refined.uncertainty_m[results[0].objects]).any()
    assert all(r.failure is None for r in results[1:])
    assert refined.camera_shift_m[results[1].cameras].any()


# --- the map's refine stage -----------------------------------------------------------------
@pytest.fixture(scope="module")
def noisy_street(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    from map_fixtures import synth_data

    return synth_data(tmp_path_factory.mktemp("tnoisy"), cameras=16, width=512, height=256,
                      seed=5, gps_noise=2.0, heading_noise=2.0)


def _unrefined(run, tmp_path, **options):  # noqa: ANN001, ANN003, ANN202
    """The map without refinement (every object kept) and the refinement inputs."""
    plain = run.run(tmp_path / "plain", refine=False, min_views=1, **options)
    pos = np.stack([plain.fused.east, plain.fused.north], axis=1)
    return plain, pos, RefineOptions(sigma_gps_m=2.0, sigma_heading_deg=2.0)


@pytest.mark.usefixtures("one_torch_thread")
def test_without_tiles_the_map_is_refined_in_one_piece_exactly_as_before(noisy_street,
                                                                          tmp_path) -> None:
    from map_fixtures import TruthRun

    run = TruthRun(noisy_street, views=4)
    plain, pos, settings = _unrefined(run, tmp_path)
    whole = refine_map(plain.labels, pos, plain.table, plain.places, plain.images, settings)
    refined = run.run(tmp_path / "refined", min_views=1)  # tile_size_m 0: one piece
    assert whole.solution is not None
    assert np.array_equal(refined.camera_shift_m, whole.camera_shift_m)  # bit-identical
    assert np.array_equal(refined.heading_shift_deg, whole.heading_shift_deg)
    assert np.array_equal(refined.places.pos, whole.det_pos)
    kept = np.where(whole.outlier, -1, plain.labels)
    alive = np.bincount(kept[kept >= 0], minlength=len(pos)) > 0  # outliers may empty one
    assert np.array_equal(refined.fused.east, whole.obj_pos[alive, 0])
    assert np.array_equal(refined.fused.north, whole.obj_pos[alive, 1])


@pytest.mark.usefixtures("one_torch_thread")
def test_with_tiles_the_map_is_refined_tile_by_tile(noisy_street, tmp_path) -> None:
    from map_fixtures import TruthRun

    from geograph_cli.mapping.tiled_refine import map_tiles

    run = TruthRun(noisy_street, views=4)
    tiling = {"tile_size_m": 40.0, "tile_margin_m": 40.0}
    plain, pos, settings = _unrefined(run, tmp_path, **tiling)
    refined = run.run(tmp_path / "refined", min_views=1, **tiling)
    from geograph_cli.mapping.options import MapOptions

    tiles, cam_pos, margin = map_tiles(plain.images, plain.ok_image, plain.frame,
                                       MapOptions(**tiling))
    assert len(tiles) > 2
    results = refine_tiles(tiles, margin, plain.labels, pos, plain.table, plain.places,
                           plain.images, cam_pos, settings)
    tiled = assemble_tiles(results, pos, plain.places, len(plain.images), 2.0)
    assert np.array_equal(refined.camera_shift_m, tiled.camera_shift_m)
    assert np.array_equal(refined.places.pos, tiled.det_pos)
    assert refined.stats.camera_shift_m > 0.3  # the noisy cameras moved
    whole = refine_map(plain.labels, pos, plain.table, plain.places, plain.images, settings)
    assert not np.array_equal(tiled.camera_shift_m, whole.camera_shift_m)


def test_ranks_refining_their_tiles_give_the_one_process_refinement(city) -> None:
    """Two ranks, in one process: rank 0's labels out, each rank's tiles over its own rows
    (cores + margins), the results back (pickled, as gloo carries them), assembled; then
    each rank's refined places for the next association round."""
    import pickle
    from types import SimpleNamespace

    from geograph_cli.geometry import LocalFrame
    from geograph_cli.mapping.distributed import (
        _decode_results,
        _rank_labels,
        _refine_rank_tiles,
        plan_tiles,
    )
    from geograph_cli.mapping.options import MapOptions
    from geograph_cli.mapping.tiled_refine import map_tiles, refine_options

    frame = LocalFrame(34.0, -118.0)
    lat, lon = frame.to_geo(city["gps"][:, 0], city["gps"][:, 1])
    img = city["images"]
    images = MapImages(img.ids, img.paths, lat, lon, img.heading_deg, img.height_m,
                       img.cameras)
    ok = np.ones(len(images), dtype=bool)
    options = MapOptions(tile_size_m=TILE, tile_margin_m=MARGIN)
    tiles, cam_pos, margin = map_tiles(images, ok, frame, options)
    table, places, labels, start = city["table"], city["places"], city["labels"], city["start"]
    one = assemble_tiles(refine_tiles(tiles, margin, labels, start, table, places, images,
                                      cam_pos, refine_options(options)),
                         start, places, len(images), 2.0)
    plan = plan_tiles(cam_pos, TILE, MARGIN, 2)
    fused = SimpleNamespace(east=start[:, 0], north=start[:, 1])
    gathered = []
    for rank in range(2):
        mine = plan.images_of(rank)
        assert len(mine) < len(images)  # a rank holds its tiles' rows, not the city's
        package = pickle.loads(pickle.dumps(_rank_labels(table, labels, fused, mine)))
        rows = np.flatnonzero(np.isin(table.image, mine))
        held = {"local": table.take(rows),
                "places": places.take(rows)}
        results = _refine_rank_tiles(package, held, images, frame, ok, options, plan, rank)
        gathered += _decode_results(pickle.loads(pickle.dumps(results)), table, len(images))
    assert sorted(r.tile for r in gathered) == list(range(len(tiles)))
    ranked = assemble_tiles(gathered, start, places, len(images), 2.0)
    for name in ("camera_shift_m", "heading_shift_deg", "obj_pos", "det_pos", "det_cam",
                 "outlier"):
        np.testing.assert_array_equal(getattr(ranked, name), getattr(one, name), name)

    # Between association rounds: rank 0 sends each rank its rows' refined poses, the rank
    # rebuilds its places; they equal the one-process refined places of those rows.
    from geograph_cli.mapping.distributed import _refined_places, _round_shifts
    from geograph_cli.mapping.options import MapStats

    merged = {"table": table, "fused": fused}
    shifts = pickle.loads(pickle.dumps(_round_shifts(merged, gathered, plan, MapStats())))
    for rank in range(2):
        rows = np.flatnonzero(np.isin(table.image, plan.images_of(rank)))
        held = {"local": table.take(rows),
                "places": places.take(rows)}
        assert shifts[rank]["shift"].nbytes + shifts[rank]["turn"].nbytes == 24 * len(rows)
        seen = _refined_places(shifts[rank], held, plan, rank)
        np.testing.assert_array_equal(seen.pos, one.det_pos[rows])
        np.testing.assert_array_equal(seen.cam, one.det_cam[rows])
        np.testing.assert_array_equal(seen.bearing_deg, one.det_bearing_deg[rows])
    empty = {"table": table, "fused": SimpleNamespace(east=np.zeros(0), north=np.zeros(0))}
    assert _round_shifts(empty, gathered, plan, MapStats()) is None  # no object: places stay

