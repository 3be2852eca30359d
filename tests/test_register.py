"""Camera registration before association (mapping.register): known answers on a street,
invariance, cameras with nothing to register on, and the map option."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.errors import UsageError
from geograph_cli.mapping.distributed import check_distributed_options
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.refine import gps_sigma_hint
from geograph_cli.mapping.register import RegisterOptions, register_cameras

SIGMA_M, SIGMA_DEG = 3.0, 3.0


def _street(seed: int = 0, cameras: int = 16, gps_m: float = SIGMA_M,
            heading_deg: float = SIGMA_DEG, range_frac: float = 0.03):
    """Cameras every 10 m along y = 0, trees on both kerbs (y = +-7 m) at irregular
    spacing; every tree within 25 m is seen. Returns the places on the noisy poses, the
    detections' camera, the true camera positions and the noisy ones (M, 2)."""
    rng = np.random.default_rng(seed)
    true_cam = np.stack([np.arange(cameras) * 10.0, np.zeros(cameras)], axis=1)
    xs = np.cumsum(rng.uniform(5.0, 13.0, size=40)) - 20.0
    trees = np.concatenate([np.stack([xs, np.full_like(xs, 7.0)], 1),
                            np.stack([xs[::-1] + rng.uniform(-3, 3, len(xs)),
                                      np.full_like(xs, -7.0)], 1)])
    gps = true_cam + rng.normal(0.0, gps_m, size=true_cam.shape)
    turn = rng.normal(0.0, heading_deg, size=cameras)
    pos, cam, image = [], [], []
    for c in range(cameras):
        v = trees - true_cam[c]
        seen = np.linalg.norm(v, axis=1) < 25.0
        v = v[seen] * (1.0 + rng.normal(0.0, range_frac, size=(int(seen.sum()), 1)))
        a = np.radians(turn[c])  # the compass error turns every view of the camera
        v = np.stack([v[:, 0] * np.cos(a) + v[:, 1] * np.sin(a),
                      -v[:, 0] * np.sin(a) + v[:, 1] * np.cos(a)], axis=1)
        pos.append(gps[c] + v)
        cam.append(np.repeat(gps[c][None], len(v), axis=0))
        image.append(np.full(len(v), c))
    pos, cam, image = np.concatenate(pos), np.concatenate(cam), np.concatenate(image)
    bearing = np.degrees(np.arctan2(pos[:, 0] - cam[:, 0], pos[:, 1] - cam[:, 1]))
    return DetectionPlaces(pos, cam, bearing), image, true_cam, gps


def _neighbour_error(cam: np.ndarray, true_cam: np.ndarray) -> float:
    """Mean |error_i - error_{i+1}| of consecutive cameras, metres."""
    err = cam - true_cam
    return float(np.linalg.norm(err[1:] - err[:-1], axis=1).mean())


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_registration_brings_neighbours_together(seed) -> None:
    places, image, true_cam, gps = _street(seed)
    reg = register_cameras(places, image, np.zeros(len(image), np.int64), len(gps),
                           SIGMA_M, SIGMA_DEG)
    before = _neighbour_error(gps, true_cam)
    after = _neighbour_error(gps + reg.shift_m, true_cam)
    assert reg.registered.all()
    assert after < 0.6 * before, (before, after)  # 0.24-0.58 of it over seeds 0-9


def test_a_rigid_shift_of_everything_changes_nothing() -> None:
    places, image, _, gps = _street(4)
    label = np.zeros(len(image), np.int64)
    reg = register_cameras(places, image, label, len(gps), SIGMA_M, SIGMA_DEG)
    offset = np.array([1234.5, -678.25])
    moved = DetectionPlaces(places.pos + offset, places.cam + offset, places.bearing_deg)
    again = register_cameras(moved, image, label, len(gps), SIGMA_M, SIGMA_DEG)
    np.testing.assert_allclose(again.shift_m, reg.shift_m, atol=1e-9)
    np.testing.assert_allclose(again.turn_deg, reg.turn_deg, atol=1e-9)


def test_the_map_as_a_whole_does_not_move() -> None:
    places, image, _, gps = _street(5)
    reg = register_cameras(places, image, np.zeros(len(image), np.int64), len(gps),
                           SIGMA_M, SIGMA_DEG)
    np.testing.assert_allclose(reg.shift_m.mean(axis=0), 0.0, atol=1e-9)
    assert abs(reg.turn_deg.mean()) < 1e-9
    # The search stays within its window (3 GPS sigmas, 2 compass sigmas), less the gauge.
    assert np.abs(reg.shift_m).max() <= 2 * 3.0 * SIGMA_M
    assert np.abs(reg.turn_deg).max() <= 2 * 2.0 * SIGMA_DEG


def test_cameras_with_nothing_to_register_on_keep_their_gps() -> None:
    places, image, _, gps = _street(6, cameras=4)
    # A fifth camera far away with its own views; a sixth with none.
    far = DetectionPlaces(np.array([[5000.0, 7.0], [5010.0, -7.0]]),
                          np.array([[5000.0, 0.0], [5000.0, 0.0]]), np.array([0.0, 180.0]))
    both = DetectionPlaces(np.concatenate([places.pos, far.pos]),
                           np.concatenate([places.cam, far.cam]),
                           np.concatenate([places.bearing_deg, far.bearing_deg]))
    img = np.concatenate([image, [4, 4]])
    reg = register_cameras(both, img, np.zeros(len(img), np.int64), 6, SIGMA_M, SIGMA_DEG)
    assert not reg.registered[4] and not reg.registered[5]
    np.testing.assert_array_equal(reg.shift_m[4:], 0.0)
    np.testing.assert_array_equal(reg.turn_deg[4:], 0.0)
    empty = register_cameras(DetectionPlaces(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)),
                             np.zeros(0, np.int64), np.zeros(0, np.int64), 3, SIGMA_M,
                             SIGMA_DEG)
    assert empty.shift_m.shape == (3, 2) and not empty.registered.any()


def test_views_only_meet_their_own_class() -> None:
    places, image, _, gps = _street(7)
    # Camera 3 sees only another class than its neighbours: it cannot pull them, so the
    # others register as if its views were not there (one sweep; shifts compared up to
    # the common gauge correction), and it scores its priors alone (no shift before it).
    label = np.zeros(len(image), np.int64)
    label[image == 3] = 1
    one = RegisterOptions(sweeps=1)
    mixed = register_cameras(places, image, label, len(gps), SIGMA_M, SIGMA_DEG, one)
    keep = image != 3
    without = register_cameras(places.take(keep), image[keep], label[keep], len(gps),
                               SIGMA_M, SIGMA_DEG, one)
    others = np.delete(np.arange(len(gps)), 3)
    for got, want in ((mixed.shift_m, without.shift_m), (mixed.turn_deg, without.turn_deg)):
        np.testing.assert_allclose(got[others] - got[others[0]],
                                   want[others] - want[others[0]], atol=1e-9)
    assert mixed.registered[3] and not without.registered[3]


def test_the_map_options_say_when_registration_is_unused() -> None:
    assert MapOptions(register=True).register_unused_reason() is None
    assert MapOptions(register=True, edges="gnn").register_unused_reason() == "--edges gnn"
    assert MapOptions(register=True, association="scenes").register_unused_reason() \
        == "scenes association"
    assert "register" in MapOptions(register=True).fingerprint()
    with pytest.raises(UsageError, match="--register"):
        check_distributed_options(MapOptions(tile_size_m=50.0, register=True))


def test_registers_says_what_the_run_does() -> None:
    assert not MapOptions().registers()
    assert not MapOptions(gps_sigma_m=5.0).registers()  # the sigma alone turns nothing on
    assert MapOptions(register=True).registers()
    assert not MapOptions(register=True, edges="gnn").registers()
    assert not MapOptions(register=True, association="scenes").registers()
    # The map's record (and --resume's check) holds what ran, not what was asked.
    assert MapOptions(register=True, edges="gnn").fingerprint()["register"] is False
    assert MapOptions(register=True).fingerprint()["register"] is True


def test_the_gps_hint_speaks_only_when_cameras_move_as_far_as_the_prior_allows() -> None:
    rng = np.random.default_rng(3)
    shift = rng.normal(0.0, 1.0, size=(40, 2))
    shift /= np.sqrt(np.mean(shift ** 2))  # 1 m RMS per axis
    assert gps_sigma_hint(shift * 1.2, 2.0) is None  # well inside the prior
    line = gps_sigma_hint(shift * 2.2, 2.0)
    assert line is not None and "2.2 m RMS" in line and "--gps-sigma 2" in line
    # Cameras that did not move (nothing to refine on) are not counted.
    still = np.vstack([shift * 2.2, np.zeros((400, 2))])
    assert gps_sigma_hint(still, 2.0) is not None
    assert gps_sigma_hint(np.zeros((5, 2)), 2.0) is None
