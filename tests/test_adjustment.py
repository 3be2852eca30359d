"""Joint refinement of cameras and objects (geograph_cli.geometry.adjustment).

The synthetic scene is a "ladder": two parallel streets 40 m apart joined by three cross
streets, a camera every 10 m, objects along both kerbs of the long streets, each seen by
the cameras within 25 m. Bearings alone fix cameras and objects only up to a similarity
(common translation, rotation, scale), which only the priors pin; the known-answer tests
therefore draw camera offsets with no component along those four directions and heading
offsets with zero mean, so the true scene is the exact minimum of the cost.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize._numdiff import approx_derivative

from geograph_cli.geometry import adjustment
from geograph_cli.geometry.adjustment import (
    UNC_CAMERA_FIXED,
    UNC_DENSE,
    UNC_SAMPLED,
    RefineSettings,
    _Block,
    bearing_deg,
    refine_cameras,
)


def ladder(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True cameras (C, 2), objects (K, 2) and the observation pairs (camera, object)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.0, 100.1, 10.0)
    ys = np.arange(10.0, 39.9, 10.0)
    cams = np.concatenate([np.stack([xs, np.full_like(xs, y)], 1) for y in (0.0, 40.0)]
                          + [np.stack([np.full_like(ys, x), ys], 1) for x in (0.0, 50.0, 100.0)])
    ox = np.arange(-5.0, 105.0, 6.0)
    objs = np.concatenate([np.stack([ox, np.full_like(ox, y + s)], 1)
                           for y in (0.0, 40.0) for s in (-6.0, 6.0)])
    objs = objs + rng.uniform(-1.0, 1.0, objs.shape)
    dist = np.linalg.norm(cams[:, None] - objs[None], axis=2)
    cam_i, obj_i = np.nonzero(dist < 25.0)
    return cams, objs, cam_i, obj_i


def gauge_free(offsets: np.ndarray, cams: np.ndarray) -> np.ndarray:
    """Offsets (C, 2) with their translation, rotation and scale components removed."""
    m = cams - cams.mean(0)
    g = np.zeros((2 * len(cams), 4))
    g[0::2, 0] = 1.0
    g[1::2, 1] = 1.0
    g[0::2, 2], g[1::2, 2] = m[:, 1], -m[:, 0]
    g[0::2, 3], g[1::2, 3] = m[:, 0], m[:, 1]
    o = offsets.ravel()
    return (o - g @ np.linalg.lstsq(g, o, rcond=None)[0]).reshape(-1, 2)


@pytest.fixture(scope="module")
def scene() -> dict:
    cams, objs, cam_i, obj_i = ladder()
    rng = np.random.default_rng(1)
    offsets = gauge_free(rng.normal(0.0, 1.5, cams.shape), cams)
    heading = rng.normal(0.0, 1.5, len(cams))
    heading -= heading.mean()
    # Bearings measured with the GPS heading: true bearing = measured + heading offset.
    bearings = bearing_deg(cams[cam_i], objs[obj_i]) - heading[cam_i]
    return {"cams": cams, "objs": objs, "cam": cam_i, "obj": obj_i, "offsets": offsets,
            "heading": heading, "gps": cams - offsets, "bearings": bearings,
            "init": objs + rng.normal(0.0, 1.0, objs.shape)}


def solve(s: dict, bearings: np.ndarray | None = None, sigma: float = 0.3,
          keep: np.ndarray | None = None, gps: np.ndarray | None = None,
          init: np.ndarray | None = None, **kw):
    keep = np.ones(len(s["cam"]), bool) if keep is None else keep
    b = s["bearings"] if bearings is None else bearings
    return refine_cameras(s["gps"] if gps is None else gps, s["cam"][keep], s["obj"][keep],
                          b[keep], np.full(int(keep.sum()), sigma),
                          s["init"] if init is None else init, settings=RefineSettings(**kw))


def test_recovers_known_camera_offsets_with_exact_bearings(scene):
    # Exact bearings weighted at 0.3 deg: the true scene is the minimum (see the module
    # docstring), and the solver finds it from GPS poses 1.5 m off and objects 1 m off.
    res = solve(scene)
    err = np.linalg.norm(res.camera_positions - scene["cams"], axis=1)
    assert err.max() < 0.1
    assert np.abs(res.camera_shift_m - scene["offsets"]).max() < 0.1
    assert np.linalg.norm(res.object_positions - scene["objs"], axis=1).max() < 0.1
    assert res.camera_constrained.all() and not res.outlier.any()
    assert np.abs(res.residual_sigma).max() < 0.5
    assert res.n_blocks == 1


def test_recovers_heading_offsets(scene):
    res = solve(scene)
    assert np.abs(res.heading_shift_deg - scene["heading"]).max() < 0.1
    # ... and it is the refinement doing it: before, the heading errors are ~1.5 deg.
    assert np.abs(scene["heading"]).max() > 1.0


def test_realistic_bearing_sigma_still_beats_the_gps(scene):
    # With the bearings weighted at 1 deg the priors pull harder (weak bending modes of
    # the ladder), yet every camera ends much nearer the truth than its GPS.
    res = solve(scene, sigma=1.0)
    before = np.linalg.norm(scene["gps"] - scene["cams"], axis=1)
    after = np.linalg.norm(res.camera_positions - scene["cams"], axis=1)
    assert after.mean() < 0.25 * before.mean()


def test_no_shared_objects_cameras_stay_at_gps():
    # Each camera sees its own two objects: nothing ties the cameras together.
    gps = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 5.0]])
    objs = np.array([[5.0, 8.0], [-4.0, 9.0], [35.0, 8.0], [26.0, -9.0], [64.0, 12.0],
                     [57.0, -3.0]])
    cam = np.repeat(np.arange(3), 2)
    obj = np.arange(6)
    bearings = bearing_deg(gps[cam], objs[obj]) + np.array([1.0, -2.0, 0.5, 3.0, -1.0, 2.0])
    ranges = np.linalg.norm(objs[obj] - gps[cam], axis=1)
    res = refine_cameras(gps, cam, obj, bearings, np.ones(6), objs, ranges)
    assert not res.camera_constrained.any()
    assert res.n_blocks == 0
    assert np.all(res.camera_shift_m == 0.0) and np.all(res.heading_shift_deg == 0.0)
    np.testing.assert_allclose(res.object_positions, objs, atol=1e-9)
    assert (res.uncertainty_method == UNC_CAMERA_FIXED).all()
    assert np.all(res.uncertainty_m >= 2.0 * np.sqrt(2.0) * 0.999)  # includes the GPS prior


def test_isolated_camera_beside_a_refined_street_stays_put(scene):
    gps = np.vstack([scene["gps"], [[500.0, 500.0]]])
    init = np.vstack([scene["init"], [[510.0, 500.0]]])
    cam = np.r_[scene["cam"], len(gps) - 1]
    obj = np.r_[scene["obj"], len(init) - 1]
    bearings = np.r_[scene["bearings"], 93.0]
    res = refine_cameras(gps, cam, obj, bearings, np.full(len(cam), 0.3), init)
    assert res.camera_constrained[:-1].all() and not res.camera_constrained[-1]
    assert np.all(res.camera_shift_m[-1] == 0.0) and res.heading_shift_deg[-1] == 0.0
    np.testing.assert_allclose(res.object_positions[-1], [510.0, 500.0])
    assert res.uncertainty_m[-1] == np.inf  # one bearing, no range: undetermined


def test_one_outlier_is_flagged_and_does_not_move_its_camera(scene):
    i = int(np.flatnonzero(scene["cam"] == 5)[2])
    bad = scene["bearings"].copy()
    bad[i] += 30.0
    keep = np.ones(len(bad), bool)
    keep[i] = False
    sigma = 1.0
    inlier = solve(scene, keep=keep, sigma=sigma)
    res = solve(scene, bearings=bad, sigma=sigma)
    assert res.outlier[i] and res.outlier.sum() == 1
    assert abs(res.residual_sigma[i]) > 20.0
    shift = np.linalg.norm(res.camera_positions - inlier.camera_positions, axis=1)
    assert shift.max() < 1e-3  # the second solve drops it: the inlier solution exactly
    # Without the second solve the Huber loss alone bounds its pull to a few centimetres.
    first = solve(scene, bearings=bad, sigma=sigma, second_solve=False)
    assert first.outlier[i]
    shift1 = np.linalg.norm(first.camera_positions - inlier.camera_positions, axis=1)
    assert shift1[5] < 0.08  # measured 0.048 m (Cauchy: 0.002 m, linear: 0.44 m)
    linear = solve(scene, bearings=bad, sigma=sigma, second_solve=False, loss="linear")
    shift_lin = np.linalg.norm(linear.camera_positions - inlier.camera_positions, axis=1)
    assert shift_lin[5] > 3.0 * shift1[5]  # a plain least-squares fit is dragged further


def test_rigid_shift_of_the_inputs_shifts_the_result(scene):
    base = solve(scene, sigma=1.0)
    t = np.array([1234.5, -678.25])
    moved = solve(scene, sigma=1.0, gps=scene["gps"] + t, init=scene["init"] + t)
    np.testing.assert_allclose(moved.camera_shift_m, base.camera_shift_m, atol=1e-6)
    np.testing.assert_allclose(moved.heading_shift_deg, base.heading_shift_deg, atol=1e-6)
    np.testing.assert_allclose(moved.object_positions, base.object_positions + t, atol=1e-6)
    np.testing.assert_allclose(moved.uncertainty_m, base.uncertainty_m, rtol=1e-6)


def test_analytic_jacobian_matches_finite_differences(scene):
    s = scene
    rng_m = np.linalg.norm(s["objs"][s["obj"]] - s["cams"][s["cam"]], axis=1)
    rng_m[::3] = np.nan
    block = _Block(s["gps"], s["cam"], s["obj"], s["bearings"], np.full(len(s["cam"]), 1.5),
                   rng_m, len(s["cams"]), len(s["objs"]), RefineSettings())
    x = np.concatenate([np.random.default_rng(3).normal(0, 1, 3 * len(s["cams"])),
                        s["init"].ravel()])
    numeric = approx_derivative(block.residuals, x, method="3-point")
    np.testing.assert_allclose(block.jacobian(x).toarray(), numeric, rtol=1e-5, atol=1e-5)


def test_finite_difference_solve_agrees_with_analytic(scene):
    analytic = solve(scene, sigma=1.0)
    numeric = solve(scene, sigma=1.0, jacobian="2-point", max_iterations=200)
    np.testing.assert_allclose(numeric.camera_positions, analytic.camera_positions, atol=1e-3)


def test_uncertainty_is_the_block_of_the_inverse_normal_matrix(scene):
    s = scene
    res = solve(s, sigma=1.0)
    assert (res.uncertainty_method == UNC_DENSE).all()
    block = _Block(s["gps"], s["cam"], s["obj"], s["bearings"], np.ones(len(s["cam"])),
                   np.full(len(s["cam"]), np.nan), len(s["cams"]), len(s["objs"]),
                   RefineSettings())
    x = np.concatenate([np.c_[res.camera_shift_m, res.heading_shift_deg].ravel(),
                        res.object_positions.ravel()])
    jac = block.jacobian(x).toarray()
    cov = np.linalg.inv(jac.T @ jac)
    nc = 3 * len(s["cams"])
    var = np.diag(cov)[nc:].reshape(-1, 2).sum(1)
    np.testing.assert_allclose(res.uncertainty_m, np.sqrt(var), rtol=1e-6)
    # The sampled estimate for big blocks agrees to sampling error.
    sampled = solve(s, sigma=1.0, dense_covariance_max_cameras=0, covariance_samples=400)
    assert (sampled.uncertainty_method == UNC_SAMPLED).all()
    ratio = sampled.uncertainty_m / res.uncertainty_m
    assert abs(np.median(ratio) - 1.0) < 0.05 and ratio.min() > 0.85 and ratio.max() < 1.15


def test_single_view_objects_move_rigidly_with_their_camera(scene):
    s = scene
    gps = s["gps"]
    lone = np.array([[20.0, 15.0]])  # seen by camera 2 only, from its GPS pose
    init = np.vstack([s["init"], lone])
    cam = np.r_[s["cam"], 2]
    obj = np.r_[s["obj"], len(init) - 1]
    bearings = np.r_[s["bearings"], bearing_deg(gps[2], lone[0])]
    res = refine_cameras(gps, cam, obj, bearings, np.full(len(cam), 0.3), init)
    t = np.radians(res.heading_shift_deg[2])
    rel = lone[0] - gps[2]
    rot = np.array([rel[0] * np.cos(t) + rel[1] * np.sin(t),
                    -rel[0] * np.sin(t) + rel[1] * np.cos(t)])
    np.testing.assert_allclose(res.object_positions[-1], res.camera_positions[2] + rot)
    assert abs(res.residual_sigma[-1]) < 1e-6


def test_large_moves_are_counted():
    # Ten cameras on a line, exact bearings weighted at 0.05 deg, one GPS fix 15 m off:
    # the bearings win, and the move beyond 4 sigma_gps is counted.
    cams = np.stack([np.arange(10) * 10.0, np.zeros(10)], 1)
    objs = np.concatenate([np.stack([np.arange(-5, 100, 7.0), np.full(15, y)], 1)
                           for y in (-7.0, 7.0)])
    d = np.linalg.norm(cams[:, None] - objs[None], axis=2)
    cam, obj = np.nonzero(d < 30.0)
    gps = cams.copy()
    gps[4, 1] += 15.0
    res = refine_cameras(gps, cam, obj, bearing_deg(cams[cam], objs[obj]),
                         np.full(len(cam), 0.05), objs)
    assert res.n_moved_beyond_4sigma == 1
    assert np.linalg.norm(res.camera_shift_m[4]) > 8.0
    assert np.linalg.norm(res.camera_positions[4] - cams[4]) < 2.0


@pytest.mark.parametrize("bad", [
    {"obs_object": np.array([0, 1])},
    {"bearing_sigma_deg": np.array([1.0, 0.0, 1.0])},
    {"obs_camera": np.array([0, 5, 1])},
])
def test_bad_input_raises(bad):
    kw = {"gps_m": np.zeros((2, 2)), "obs_camera": np.array([0, 1, 1]),
          "obs_object": np.array([0, 0, 1]), "bearing_deg": np.array([10.0, 20.0, 30.0]),
          "bearing_sigma_deg": np.ones(3), "objects_m": np.ones((2, 2))}
    kw.update(bad)
    with pytest.raises(ValueError):
        refine_cameras(**kw)


def test_settings_are_validated():
    with pytest.raises(ValueError):
        RefineSettings(loss="l1")
    with pytest.raises(ValueError):
        RefineSettings(sigma_gps_m=0.0)


INDEFINITE_BLOCK = Path(__file__).parent / "data" / "indefinite_block.npz"


def test_numerically_indefinite_block_is_damped_not_fatal():
    # Observations from a real map run (`geograph synth --seed 45`, 64 panoramas, mapped
    # with the reference model at --edge-thr 0.3): near-parallel rays left the undamped
    # reduced camera matrix indefinite, the whole map fell back to GPS poses. Now the
    # preconditioner is damped and the cameras move to where their bearings agree.
    d = np.load(INDEFINITE_BLOCK)
    settings = RefineSettings()
    # The old behaviour (no damping, no Gauss-Newton fallback) fails on it.
    with pytest.raises(np.linalg.LinAlgError), pytest.MonkeyPatch.context() as mp:
        mp.setattr(adjustment, "SCHUR_DAMPING", (0.0,))
        refine_cameras(d["gps"], d["cam"], d["obj"], d["bearing"], d["sigma"], d["objects"],
                       d["range"], RefineSettings(warm_start=False))
    res = refine_cameras(d["gps"], d["cam"], d["obj"], d["bearing"], d["sigma"], d["objects"],
                         d["range"], settings)
    moved = np.hypot(*res.camera_shift_m.T)
    assert moved.max() > 0.5 and np.isfinite(res.object_positions).all()
    assert res.cost_final < res.cost_first
    assert not np.isnan(res.uncertainty_m).any() and (res.uncertainty_m > 0).all()


def test_damped_preconditioner_gives_the_same_solution(scene, monkeypatch):
    # M only changes variables: a damped reduced camera matrix must not move the optimum.
    plain = solve(scene, sigma=1.0)
    monkeypatch.setattr(adjustment, "SCHUR_DAMPING", (1e-4,))
    damped = solve(scene, sigma=1.0)
    assert np.abs(damped.camera_shift_m - plain.camera_shift_m).max() < 1e-3
    assert np.abs(damped.object_positions - plain.object_positions).max() < 1e-3


def test_no_preconditioner_keeps_the_gauss_newton_solution(scene, monkeypatch):
    # Where no damping makes S factor, the converged Gauss-Newton passes stand.
    monkeypatch.setattr(adjustment, "SCHUR_DAMPING", ())
    res = solve(scene)
    assert np.abs(res.camera_shift_m - scene["offsets"]).max() < 0.1
    assert np.abs(res.heading_shift_deg - scene["heading"]).max() < 0.1


def test_variance_bound_of_two_perpendicular_rays_from_fixed_cameras() -> None:
    from geograph_cli.geometry.adjustment import object_variance_bound

    # Cameras held by near-exact priors; each ray is 10 m long, so a bearing sigma s
    # leaves 10 m * s (radians) across it and nothing along it: east from the first
    # camera (looking north), north from the second (looking west).
    gps = np.array([[0.0, 0.0], [10.0, 10.0]])
    settings = RefineSettings(sigma_gps_m=1e-6, sigma_heading_deg=1e-6)
    var = object_variance_bound(gps, np.array([0, 1]), np.array([0, 0]),
                                np.array([0.0, 270.0]), np.array([0.5, 0.5]), np.zeros((2, 2)),
                                np.zeros(2), np.array([[0.0, 10.0]]), None, settings)
    across = (10.0 * np.radians(0.5)) ** 2
    assert var.shape == (1, 2)
    assert np.allclose(var[0], [across, across], rtol=1e-4)


def test_variance_bound_of_one_view_adds_the_gps_and_compass_priors() -> None:
    from geograph_cli.geometry.adjustment import object_variance_bound

    # One camera 10 m south of its object: east error from GPS, bearing and compass;
    # north error from GPS and the range prior (sigma 0.2 * 10 m).
    settings = RefineSettings(sigma_gps_m=1.5, sigma_heading_deg=2.0, range_sigma_frac=0.2)
    var = object_variance_bound(np.zeros((1, 2)), np.array([0]), np.array([0]),
                                np.array([0.0]), np.array([1.0]), np.zeros((1, 2)), np.zeros(1),
                                np.array([[0.0, 10.0], [50.0, 50.0]]), np.array([10.0]),
                                settings)
    east = 1.5**2 + (10.0 * np.radians(1.0)) ** 2 + (10.0 * np.radians(2.0)) ** 2
    north = 1.5**2 + 2.0**2
    assert np.allclose(var[0], [east, north], rtol=1e-3)
    assert np.all(np.isinf(var[1]))  # an object no camera sees


def test_the_refinement_reaches_the_variance_bound_on_simulated_noise() -> None:
    from geograph_cli.geometry.adjustment import object_variance_bound

    # Draw GPS, compass and bearing noise at the sigmas the solve is told, many times:
    # the mean squared object error must come out near the bound (the model is nearly
    # linear); a sigma wrong by a factor of 2 would put it off by 4.
    cams, objs, cam_i, obj_i = ladder()
    settings = RefineSettings(sigma_gps_m=1.5, sigma_heading_deg=1.0, second_solve=False)
    sigma_b = np.full(len(cam_i), 0.5)
    rng = np.random.default_rng(7)
    squared = []
    for _ in range(30):
        gps = cams + rng.normal(0.0, 1.5, cams.shape)
        heading = rng.normal(0.0, 1.0, len(cams))
        measured = (bearing_deg(cams[cam_i], objs[obj_i]) - heading[cam_i]
                    + rng.normal(0.0, 0.5, len(cam_i)))
        res = refine_cameras(gps, cam_i, obj_i, measured, sigma_b, objs, None, settings)
        squared.append(np.sum((res.object_positions - objs) ** 2, axis=1))
    gps = cams + rng.normal(0.0, 1.5, cams.shape)
    bound = object_variance_bound(gps, cam_i, obj_i, bearing_deg(cams[cam_i], objs[obj_i]),
                                  sigma_b, cams - gps, np.zeros(len(cams)), objs, None,
                                  settings).sum(axis=1)
    ratio = np.mean(squared) / np.mean(bound)
    assert 0.7 < ratio < 1.4, ratio  # 0.91-1.18 over seeds of 60 draws: gauge modes
