"""Camera geometry, flat-ground projection, geodesy and triangulation: properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geograph_cli.geometry import (
    Equirectangular,
    LocalFrame,
    Pinhole,
    camera_from_dict,
    haversine_m,
    local_to_pixel,
    pixel_to_local,
    triangulate_rays,
)
from geograph_cli.geometry.cameras import wrap_degrees

PANO = Equirectangular(1664, 832)
ORIGIN = (34.1478, -118.1445)


def test_column_half_width_looks_along_heading() -> None:
    for heading in (0.0, 45.0, 179.5, 359.0):
        rel, tilt = PANO.pixel_to_direction(PANO.width / 2, PANO.height / 2)
        assert rel == pytest.approx(0.0) and tilt == pytest.approx(0.0)
        east, north, az, _ = pixel_to_local(PANO, heading, PANO.width / 2, PANO.height * 0.75)
        assert az == pytest.approx(heading)
        assert math.degrees(math.atan2(east, north)) % 360 == pytest.approx(heading, abs=1e-9)


def test_column_zero_looks_behind() -> None:
    rel, _ = PANO.pixel_to_direction(0.0, 0.0)
    assert rel == pytest.approx(-180.0)
    _, _, az, _ = pixel_to_local(PANO, 30.0, 0.0, 600.0)
    assert az == pytest.approx(210.0)


def test_row_tilt_convention() -> None:
    _, tilt_top = PANO.pixel_to_direction(0.0, 0.0)
    _, tilt_bottom = PANO.pixel_to_direction(0.0, PANO.height)
    assert tilt_top == pytest.approx(90.0) and tilt_bottom == pytest.approx(-90.0)


def test_ground_distance_at_45_degrees_equals_camera_height() -> None:
    y = PANO.height / 2 + PANO.height / 4  # tilt -45 degrees
    _, _, _, rng = pixel_to_local(PANO, 0.0, 100.0, y, height_m=3.0)
    assert rng == pytest.approx(3.0)


def test_pixels_above_horizon_have_no_ground_point() -> None:
    east, north, _, rng = pixel_to_local(PANO, 0.0, 10.0, PANO.height / 2 - 1)
    assert np.isnan(rng) and np.isnan(east) and np.isnan(north)


@settings(max_examples=200, deadline=None)
@given(
    heading=st.floats(0.0, 360.0, exclude_max=True),
    bearing=st.floats(-720.0, 720.0),
    distance=st.floats(2.0, 50.0),
    cam_e=st.floats(-500.0, 500.0),
    cam_n=st.floats(-500.0, 500.0),
)
def test_geo_pixel_geo_round_trip_panorama(heading, bearing, distance, cam_e, cam_n) -> None:
    """lat/lon -> pixel -> lat/lon within 1 cm for objects 2-50 m away, any heading."""
    frame = LocalFrame(*ORIGIN)
    cam_lat, cam_lon = frame.to_geo(cam_e, cam_n)
    b = math.radians(bearing)
    obj_lat, obj_lon = frame.to_geo(cam_e + distance * math.sin(b), cam_n + distance * math.cos(b))
    # Everything per camera happens in a frame centred on the camera.
    cam_frame = LocalFrame(float(cam_lat), float(cam_lon))
    oe, on = cam_frame.to_local(obj_lat, obj_lon)
    x, y = local_to_pixel(PANO, heading, oe, on)
    assert 0.0 <= x < PANO.width and PANO.height / 2 < y <= PANO.height
    ge, gn, _, _ = pixel_to_local(PANO, heading, x, y)
    back_lat, back_lon = cam_frame.to_geo(ge, gn)
    assert haversine_m(obj_lat, obj_lon, back_lat, back_lon) < 0.01


@settings(max_examples=200, deadline=None)
@given(
    heading=st.floats(0.0, 360.0, exclude_max=True),
    rel_bearing=st.floats(-40.0, 40.0),
    distance=st.floats(2.0, 50.0),
    hfov=st.floats(40.0, 120.0),
)
def test_geo_pixel_geo_round_trip_pinhole(heading, rel_bearing, distance, hfov) -> None:
    cam = Pinhole(1280, 720, hfov)
    b = math.radians(heading + rel_bearing)
    east, north = distance * math.sin(b), distance * math.cos(b)
    x, y = local_to_pixel(cam, heading, east, north)
    if not (0 <= x < cam.width and 0 <= y <= cam.height):
        return  # outside this camera's view: nothing to round-trip
    ge, gn, _, _ = pixel_to_local(cam, heading, x, y)
    assert math.hypot(ge - east, gn - north) < 0.01


def test_heading_wrap_is_seamless() -> None:
    """Headings 359.9 and -0.1 (and 0.1 vs 360.1) describe the same camera."""
    for e, n in [(3.0, 10.0), (-7.0, 2.0), (0.5, -12.0)]:
        a = local_to_pixel(PANO, 359.9, e, n)
        b = local_to_pixel(PANO, -0.1, e, n)
        c = local_to_pixel(PANO, 720 - 0.1, e, n)
        np.testing.assert_allclose(a, b, atol=1e-9)
        np.testing.assert_allclose(a, c, atol=1e-9)
    # An object just east of north, seen by a camera heading just west of north: right of centre.
    x, _ = local_to_pixel(PANO, 359.0, math.sin(math.radians(1.0)) * 10, 10.0)
    assert x == pytest.approx(PANO.width / 2 + 2.0 / 360.0 * PANO.width)


def test_wrap_degrees_range() -> None:
    angles = np.linspace(-1000, 1000, 2001)
    w = wrap_degrees(angles)
    assert np.all(w >= -180) and np.all(w < 180)
    np.testing.assert_allclose(np.cos(np.radians(w)), np.cos(np.radians(angles)), atol=1e-9)


def test_pinhole_behind_camera_is_nan_and_centre_is_heading() -> None:
    cam = Pinhole(640, 480, 90.0)
    x, y = cam.direction_to_pixel(180.0, 0.0)
    assert np.isnan(x) and np.isnan(y)
    assert cam.direction_to_pixel(0.0, 0.0) == pytest.approx((320.0, 240.0))
    # 45 degrees right at 90 degrees field of view is the right image edge.
    x, _ = cam.direction_to_pixel(45.0, 0.0)
    assert x == pytest.approx(640.0)


def test_pinhole_from_35mm_focal() -> None:
    # 36 mm film width at 18 mm focal length gives a 90 degree field of view on the long side.
    cam = Pinhole.from_focal_35mm(4000, 3000, 18.0)
    assert cam.hfov_deg == pytest.approx(90.0)
    portrait = Pinhole.from_focal_35mm(3000, 4000, 18.0)
    assert portrait.hfov_deg < 90.0


def test_camera_dict_round_trip_and_bad_sizes() -> None:
    for cam in (Equirectangular(2048, 1024), Pinhole(1280, 720, 75.0)):
        assert camera_from_dict(cam.to_dict()) == cam
    with pytest.raises(ValueError):
        Equirectangular(0, 10)
    with pytest.raises(ValueError):
        Pinhole(10, 10, 190.0)
    with pytest.raises(ValueError):
        camera_from_dict({"kind": "fisheye", "width": 1, "height": 1})


def test_haversine_known_values() -> None:
    # One degree of latitude on the R = 6,371 km sphere.
    assert haversine_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(2 * math.pi * 6_371_000 / 360)
    assert haversine_m(10.0, 20.0, 10.0, 20.0) == 0.0
    # Symmetric and across the antimeridian.
    east_to_west = haversine_m(0.0, 179.9, 0.0, -179.9)
    assert east_to_west == pytest.approx(haversine_m(0.0, -179.9, 0.0, 179.9))
    assert haversine_m(0.0, 179.9, 0.0, -179.9) == pytest.approx(0.2 * 111_194.93, rel=1e-4)


def test_local_frame_round_trip_and_scale() -> None:
    frame = LocalFrame(*ORIGIN)
    e = np.array([0.0, 10.0, -250.0, 1000.0])
    n = np.array([0.0, -5.0, 40.0, 700.0])
    lat, lon = frame.to_geo(e, n)
    e2, n2 = frame.to_local(lat, lon)
    np.testing.assert_allclose(e2, e, atol=1e-6)
    np.testing.assert_allclose(n2, n, atol=1e-6)
    # Local distances agree with haversine to the sphere-vs-ellipsoid difference (< 0.5 %).
    d_local = np.hypot(e, n)
    d_hav = haversine_m(ORIGIN[0], ORIGIN[1], lat, lon)
    np.testing.assert_allclose(d_hav, d_local, rtol=5e-3, atol=1e-6)
    with pytest.raises(ValueError):
        LocalFrame(95.0, 0.0)


def _rays_to(target: np.ndarray, origins: np.ndarray, noise_deg: float, rng: np.random.Generator
             ) -> np.ndarray:
    d = target[None] - origins
    az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    return az + rng.normal(0.0, noise_deg, size=len(az))


def test_triangulation_exact_rays() -> None:
    origins = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    target = np.array([12.0, 9.0])
    t = triangulate_rays(origins, _rays_to(target, origins, 0.0, np.random.default_rng(0)))
    assert t.ok and t.n_rays == 4
    assert t.east == pytest.approx(12.0) and t.north == pytest.approx(9.0)
    assert t.rms_residual_m == pytest.approx(0.0, abs=1e-9)


def test_triangulation_noisy_error_matches_uncertainty() -> None:
    """Over many trials the RMS error is close to the predicted uncertainty."""
    rng = np.random.default_rng(42)
    origins = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    target = np.array([14.0, 11.0])
    sigma = 1.0
    errors, predicted = [], []
    for _ in range(500):
        az = _rays_to(target, origins, sigma, rng)
        t = triangulate_rays(origins, az, bearing_sigma_deg=sigma)
        assert t.ok
        errors.append(math.hypot(t.east - target[0], t.north - target[1]))
        predicted.append(t.uncertainty_m)
    rms = float(np.sqrt(np.mean(np.square(errors))))
    # Target within the expected error, and the predicted uncertainty honest within 30 %.
    assert rms < 0.6
    assert 0.7 < np.median(predicted) / rms < 1.5


def test_triangulation_degenerate_cases() -> None:
    # One ray: nothing to intersect.
    assert not triangulate_rays(np.array([[0.0, 0.0]]), np.array([10.0])).ok
    # Parallel rays.
    assert not triangulate_rays(np.array([[0.0, 0.0], [5.0, 0.0]]), np.array([0.0, 0.0])).ok
    # Rays that meet behind the cameras.
    origins = np.array([[0.0, 0.0], [10.0, 0.0]])
    az = _rays_to(np.array([5.0, 10.0]), origins, 0.0, np.random.default_rng(0)) + 180.0
    assert not triangulate_rays(origins, az).ok
    with pytest.raises(ValueError):
        triangulate_rays(np.zeros((3, 2)), np.zeros(2))
