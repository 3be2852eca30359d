"""Track smoothing of GPS fixes before association (mapping.track): known answers on
straight and bent drives, noise reduction, gaps, images out of drive order, invariance,
and the map option."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import MapImages
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.run import track_smoothed, with_gps_sigma
from geograph_cli.mapping.track import (
    MIN_ESTIMATE_SIGMA_M,
    TrackOptions,
    estimate_gps_sigma,
    gps_drives,
    half_window_for,
    natural_order,
    smooth_tracks,
    smoothed_images,
)

SIGMA_M = 2.0


def _drive(n: int = 40, step_m: float = 10.0) -> np.ndarray:
    """(n, 2) a camera every step_m metres east along y = 0."""
    return np.stack([np.arange(n) * step_m, np.zeros(n)], axis=1)


def _names(n: int) -> list[str]:
    return [f"pano{i}" for i in range(n)]  # natural order, not string order, is the drive


def test_names_sort_as_people_number_files() -> None:
    names = ["img10.jpg", "img2.jpg", "img1.jpg", "a", "img2b.jpg"]
    assert [names[i] for i in natural_order(names)] == [
        "a", "img1.jpg", "img2.jpg", "img2b.jpg", "img10.jpg"]


def test_exact_fixes_on_a_straight_drive_stay_put() -> None:
    pos = _drive()
    track = smooth_tracks(pos, _names(len(pos)), SIGMA_M)
    assert track.smoothed.all()
    np.testing.assert_allclose(track.shift_m, 0.0, atol=1e-9)


def test_a_corner_keeps_its_shape() -> None:
    # East for 12 cameras, then north: each camera has a one-sided window on a straight
    # leg that fits its exact fix, so nothing moves, the corner camera included.
    east = _drive(12)
    north = np.stack([np.full(12, east[-1, 0]), np.arange(1, 13) * 10.0], axis=1)
    pos = np.concatenate([east, north])
    track = smooth_tracks(pos, _names(len(pos)), SIGMA_M)
    np.testing.assert_allclose(track.shift_m, 0.0, atol=1e-9)


def test_noisy_fixes_come_closer_to_the_drive() -> None:
    truth = _drive(200)
    errors = []
    for seed in range(3):
        gps = truth + np.random.default_rng(seed).normal(0.0, SIGMA_M, truth.shape)
        track = smooth_tracks(gps, _names(len(gps)), SIGMA_M)
        before = np.linalg.norm(gps - truth, axis=1).mean()
        after = np.linalg.norm(gps + track.shift_m - truth, axis=1).mean()
        errors.append(after / before)
        assert track.smoothed.mean() > 0.95
        assert np.linalg.norm(track.shift_m, axis=1).max() <= 4 * SIGMA_M
    # Five fixes on a line (the centred window on a straight drive): the error about
    # halves (1 / sqrt(5) for the estimate alone).
    assert max(errors) < 0.6, errors


def test_a_gap_ends_the_track() -> None:
    # Two drives 500 m apart, named one after the other: the last camera of the first
    # must not be pulled towards the second.
    a = _drive(10)
    b = _drive(10) + [500.0, 30.0]
    track = smooth_tracks(np.concatenate([a, b]), _names(20), SIGMA_M)
    np.testing.assert_allclose(track.shift_m, 0.0, atol=1e-9)


def test_images_out_of_drive_order_are_put_in_order_by_their_gps() -> None:
    rng = np.random.default_rng(7)
    truth = _drive(120)
    shuffle = rng.permutation(120)
    gps = (truth + rng.normal(0.0, SIGMA_M, truth.shape))[shuffle]
    track = smooth_tracks(gps, _names(120), SIGMA_M)  # names in no drive order
    assert not track.by_names and track.smoothed.mean() > 0.9
    named = smooth_tracks(gps[np.argsort(shuffle)], _names(120), SIGMA_M)
    assert named.by_names
    after = np.linalg.norm(gps + track.shift_m - truth[shuffle], axis=1).mean()
    before = np.linalg.norm(gps - truth[shuffle], axis=1).mean()
    assert after < 0.7 * before
    # A tight cluster in random order: whatever passes the guards moves little.
    blob = rng.uniform(0.0, 30.0, size=(40, 2))
    shift = smooth_tracks(blob, _names(40), SIGMA_M).shift_m
    assert np.linalg.norm(shift, axis=1).max() <= TrackOptions().max_shift_sigmas * SIGMA_M


def test_drives_from_the_gps_follow_each_street_and_turn_corners() -> None:
    rng = np.random.default_rng(4)
    a = _drive(15)
    b = _drive(15) + [0.0, 40.0]  # a parallel street 40 m away: never joined
    corner = np.concatenate([_drive(8) + [0.0, 200.0],
                             np.stack([np.full(8, 70.0), 210.0 + np.arange(8) * 10.0], 1)])
    pos = np.concatenate([a, b, corner])
    shuffle = rng.permutation(len(pos))
    drives = gps_drives(pos[shuffle], 25.0)
    found = sorted(sorted(shuffle[d].tolist()) for d in drives)
    # The right-angle corner (its camera's neighbours 90 degrees apart, not opposite)
    # ends a path; its two legs are joined again at their ends.
    assert found == [list(range(0, 15)), list(range(15, 30)), list(range(30, 46))]
    for d in drives:  # each walked end to end: consecutive cameras 10 m apart
        steps = np.linalg.norm(np.diff(pos[shuffle[d]], axis=0), axis=1)
        np.testing.assert_allclose(steps, 10.0, atol=1e-9)


def test_a_rigid_shift_of_the_fixes_shifts_nothing_else() -> None:
    gps = _drive(30) + np.random.default_rng(1).normal(0.0, SIGMA_M, (30, 2))
    one = smooth_tracks(gps, _names(30), SIGMA_M)
    other = smooth_tracks(gps + [1234.5, -678.9], _names(30), SIGMA_M)
    np.testing.assert_allclose(one.shift_m, other.shift_m, atol=1e-6)
    np.testing.assert_array_equal(one.smoothed, other.smoothed)


def test_too_few_cameras_are_left_alone() -> None:
    track = smooth_tracks(_drive(3), _names(3), SIGMA_M)
    assert not track.smoothed.any()


def _images(pos: np.ndarray) -> MapImages:
    frame = LocalFrame(34.1478, -118.1445)
    lat, lon = frame.to_geo(pos[:, 0], pos[:, 1])
    m = len(pos)
    return MapImages(_names(m), [None] * m, np.asarray(lat), np.asarray(lon), np.zeros(m),
                     np.full(m, 3.0), [{"kind": "equirectangular", "width": 64,
                                        "height": 32}] * m)


def test_smoothed_images_keep_the_fixes_and_move_by_the_shifts() -> None:
    gps = _drive(30) + np.random.default_rng(2).normal(0.0, SIGMA_M, (30, 2))
    images = _images(gps)
    moved, track = smoothed_images(images, SIGMA_M)
    np.testing.assert_array_equal(moved.gps_lat, images.lat)
    np.testing.assert_array_equal(moved.gps_lon, images.lon)
    frame = LocalFrame.around(images.lat, images.lon)
    before = np.stack(frame.to_local(images.lat, images.lon), axis=1)
    after = np.stack(frame.to_local(moved.lat, moved.lon), axis=1)
    np.testing.assert_allclose(after - before, track.shift_m, atol=1e-3)
    # Smoothing what was smoothed keeps the fixes as first read.
    again, _ = smoothed_images(moved, SIGMA_M)
    np.testing.assert_array_equal(again.gps_lat, images.lat)


def test_the_map_option_turns_it_off_and_is_part_of_the_result() -> None:
    gps = _drive(30) + np.random.default_rng(3).normal(0.0, SIGMA_M, (30, 2))
    images = _images(gps)
    assert track_smoothed(images, MapOptions(smooth_track=False)) is images
    on = track_smoothed(images, MapOptions())
    assert on.gps_lat is not None and not np.array_equal(on.lat, images.lat)
    assert MapOptions().fingerprint()["smooth_track"] is True
    assert MapOptions(smooth_track=False).fingerprint() != MapOptions().fingerprint()


def test_drives_photographed_far_apart_are_still_drives() -> None:
    truth = _drive(60, step_m=30.0)  # a camera every 30 m: steps over the 25 m default
    gps = truth + np.random.default_rng(5).normal(0.0, SIGMA_M, truth.shape)
    track = smooth_tracks(gps, _names(60), SIGMA_M)
    assert track.by_names and track.smoothed.mean() > 0.9
    after = np.linalg.norm(gps + track.shift_m - truth, axis=1).mean()
    assert after < 0.7 * np.linalg.norm(gps - truth, axis=1).mean()
    # Two such drives 500 m apart are still two.
    a, b = _drive(10, 30.0), _drive(10, 30.0) + [2000.0, 500.0]
    both = smooth_tracks(np.concatenate([a, b]), _names(20), SIGMA_M)
    np.testing.assert_allclose(both.shift_m, 0.0, atol=1e-9)


def test_cameras_sharing_one_fix_move_together() -> None:
    # A rig of two cameras (front, back) on one GPS: each fix twice in a row. They are one
    # place on the drive, not two a step apart.
    gps = _drive(30) + np.random.default_rng(6).normal(0.0, SIGMA_M, (30, 2))
    single = smooth_tracks(gps, _names(30), SIGMA_M)
    rig = np.repeat(gps, 2, axis=0)
    names = [f"pano{i // 2}_{'back' if i % 2 else 'front'}" for i in range(60)]
    both = smooth_tracks(rig, names, SIGMA_M)
    np.testing.assert_allclose(both.shift_m[0::2], single.shift_m, atol=1e-9)
    np.testing.assert_allclose(both.shift_m[1::2], single.shift_m, atol=1e-9)


def test_the_window_grows_with_the_gps_sigma() -> None:
    # 5 cameras at the 2 m the default window was chosen at; never shorter for worse GPS.
    assert half_window_for(2.0) == 2
    assert half_window_for(5.0) == 3 and half_window_for(1.0) == 1
    sigmas = np.linspace(0.2, 20.0, 200)
    widths = [half_window_for(s) for s in sigmas]
    assert all(a <= b for a, b in zip(widths, widths[1:], strict=False))
    assert min(widths) >= 1


def test_noisier_fixes_on_a_straight_drive_gain_from_the_longer_window() -> None:
    # At GPS sigma 5 m a straight, evenly driven street is estimated better by the window
    # the sigma picks (7) than by the 5 chosen at 2 m; the default picks it by itself.
    pos = _drive(n=400)
    noisy = pos + np.random.default_rng(3).normal(0.0, 5.0, pos.shape)
    errors = {}
    for name, options in (("auto", None), ("five", TrackOptions(half_window=2)),
                          ("seven", TrackOptions(half_window=3))):
        track = smooth_tracks(noisy, _names(len(pos)), 5.0, options)
        errors[name] = float(np.linalg.norm(noisy + track.shift_m - pos, axis=1).mean())
    assert errors["auto"] == errors["seven"]
    assert errors["seven"] < 0.95 * errors["five"]


def _grid_drive(per_leg: int = 30, step_m: float = 10.0) -> np.ndarray:
    """(3 * per_leg, 2) one drive east, then north, then west: two corners."""
    legs, start = [], np.zeros(2)
    for heading in ([1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]):
        leg = start + np.arange(per_leg)[:, None] * step_m * np.array(heading)
        legs.append(leg)
        start = leg[-1] + step_m * np.array(heading)
    return np.concatenate(legs)


def test_the_gps_sigma_is_read_from_the_drives() -> None:
    # Independent fixes of a known sigma along a drive with two corners: read within 15 %,
    # the same after a rigid shift of every fix; rig cameras on one fix count once.
    truth = _grid_drive()
    for sigma in (0.5, 2.0, 5.0):
        found = []
        for seed in range(5):
            noisy = truth + np.random.default_rng(seed).normal(0.0, sigma, truth.shape)
            estimate = estimate_gps_sigma(noisy, _names(len(noisy)))
            assert estimate is not None and estimate.windows >= 70
            shifted = estimate_gps_sigma(noisy + [350.0, -120.0], _names(len(noisy)))
            assert shifted is not None
            assert abs(shifted.sigma_m - estimate.sigma_m) < 1e-6
            rig = estimate_gps_sigma(np.repeat(noisy, 2, axis=0), _names(2 * len(noisy)))
            assert rig is not None and abs(rig.sigma_m - estimate.sigma_m) < 1e-6
            found.append(estimate.sigma_m)
        assert abs(np.mean(found) / sigma - 1.0) < 0.15, (sigma, found)


def test_exact_fixes_read_as_the_floor_and_scattered_photos_as_unknown() -> None:
    exact = estimate_gps_sigma(_grid_drive(), _names(90))
    assert exact is not None and exact.sigma_m == MIN_ESTIMATE_SIGMA_M
    # Photos 200 m apart and more are no drive: nothing to read.
    scattered = np.random.default_rng(0).uniform(0.0, 5000.0, (40, 2))
    assert estimate_gps_sigma(scattered, _names(40)) is None
    assert estimate_gps_sigma(_drive(n=4), _names(4)) is None


def test_the_map_options_take_the_sigma_read_or_given() -> None:
    noisy = _grid_drive() + np.random.default_rng(1).normal(0.0, 4.0, (90, 2))
    images = _images(noisy)
    given, note = with_gps_sigma(images, MapOptions(gps_sigma_m=3.0))
    assert given.gps_sigma_m == 3.0 and note is None
    read, note = with_gps_sigma(images, MapOptions(gps_sigma_m=None))
    assert read.gps_sigma_m is not None and 3.2 < read.gps_sigma_m < 4.8
    assert note is not None and "read from the drives" in note
    default, note = with_gps_sigma(_images(noisy[:3]), MapOptions(gps_sigma_m=None))
    assert default.gps_sigma_m == 2.0 and note is not None and "--gps-sigma" in note
    with pytest.raises(ValueError, match="with_gps_sigma"):
        track_smoothed(images, MapOptions(gps_sigma_m=None))
