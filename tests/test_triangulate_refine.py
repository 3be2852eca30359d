"""``geograph triangulate --refine``: cameras adjusted jointly with the objects they see."""

from __future__ import annotations

import json
from pathlib import Path

import geopandas as gpd
import numpy as np

from geograph_cli.bearings.refine import BearingRefineParams, refine_bearing_map
from geograph_cli.bearings.triangulate import BearingParams, Observations, map_bearings
from geograph_cli.geometry import LocalFrame


def street(seed: int = 0) -> dict:
    """16 cameras every 10 m with GPS errors (1 m per axis) and bearing offsets (1.5 deg);
    objects on both kerbs; exact bearings and depths (the true ranges, so that the rays
    group into the right objects) from the true poses, up to 25 m."""
    rng = np.random.default_rng(seed)
    cams = np.column_stack([np.arange(16) * 10.0, np.zeros(16)])
    xs = np.arange(-4.0, 156.0, 9.0)
    objs = np.concatenate([np.column_stack([xs, np.full_like(xs, 7.0)]),
                           np.column_stack([xs + 4.5, np.full_like(xs, -7.0)])])
    gps = cams + rng.normal(0.0, 1.0, cams.shape)
    offset = rng.normal(0.0, 1.5, len(cams))
    cam, obj = np.nonzero(np.linalg.norm(cams[:, None] - objs[None], axis=2) < 25.0)
    d = objs[obj] - cams[cam]
    bearing = (np.degrees(np.arctan2(d[:, 0], d[:, 1])) - offset[cam]) % 360.0
    return {"cams": cams, "objs": objs, "gps": gps, "cam": cam, "obj": obj,
            "bearing": bearing, "offset": offset, "depth": np.hypot(d[:, 0], d[:, 1])}


def nearest_error(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(found[:, None] - truth[None], axis=2), axis=1)


def test_refinement_moves_cameras_and_objects_towards_the_truth() -> None:
    s = street()
    obs = Observations.from_arrays(s["gps"][s["cam"], 0], s["gps"][s["cam"], 1], s["bearing"],
                                   s["depth"], s["cam"])
    params = BearingParams(bearing_sigma_deg=3.0)
    base = map_bearings(obs, params)
    ref = refine_bearing_map(obs, base, params, BearingRefineParams(gps_sigma_m=1.0,
                                                                    heading_sigma_deg=1.5))
    before = nearest_error(np.column_stack([base.east, base.north]), s["objs"])
    after = nearest_error(np.column_stack([ref.result.east, ref.result.north]), s["objs"])
    assert len(ref.result.east) == len(base.east) >= 20
    # A single straight street pins little beyond the priors (bending modes, the common
    # shift): measured median 1.05 -> 0.83 m, cameras 1.03 -> 0.85 m.
    assert np.median(after) < 0.9 * np.median(before)
    cam_before = np.linalg.norm(s["gps"] - s["cams"], axis=1).mean()
    cam_after = np.linalg.norm(np.column_stack([ref.east, ref.north]) - s["cams"][s["cam"]],
                               axis=1).mean()
    assert cam_after < 0.9 * cam_before
    assert np.all(np.isfinite(ref.result.uncertainty_m)) and np.all(ref.result.uncertainty_m > 0)
    assert ref.refinement.camera_constrained.all()


def test_a_camera_that_shares_no_object_stays_put() -> None:
    s = street()
    lone = np.array([[500.0, 500.0]])
    east = np.r_[s["gps"][s["cam"], 0], lone[0, 0], lone[0, 0]]
    north = np.r_[s["gps"][s["cam"], 1], lone[0, 1], lone[0, 1]]
    obs = Observations.from_arrays(east, north, np.r_[s["bearing"], 10.0, 80.0],
                                   np.r_[s["depth"], 8.0, 9.0],
                                   np.r_[s["cam"], 99, 99])
    params = BearingParams(bearing_sigma_deg=3.0, single_view=True)
    base = map_bearings(obs, params)
    ref = refine_bearing_map(obs, base, params)
    assert np.all(ref.shift_m[-2:] == 0.0) and np.all(ref.heading_shift_deg[-2:] == 0.0)
    assert ref.east[-1] == 500.0 and ref.north[-1] == 500.0
    assert ref.summary()["n_cameras_refined"] == 16


def write_csv(folder: Path, s: dict) -> Path:
    frame = LocalFrame(51.5, -0.14)
    lat, lon = frame.to_geo(s["gps"][s["cam"], 0], s["gps"][s["cam"], 1])
    rows = ["lat,lon,bearing,depth,camera"] + [
        f"{a:.9f},{b:.9f},{c:.4f},{r:.3f},cam{k}"
        for a, b, c, r, k in zip(lat, lon, s["bearing"], s["depth"], s["cam"], strict=True)]
    path = folder / "bearings.csv"
    path.write_text("\n".join(rows) + "\n")
    tlat, tlon = frame.to_geo(s["objs"][:, 0], s["objs"][:, 1])
    (folder / "truth.csv").write_text("lat,lon\n" + "\n".join(
        f"{a:.9f},{b:.9f}" for a, b in zip(tlat, tlon, strict=True)) + "\n")
    return path


def test_cli_refine_writes_refined_layers_and_beats_the_plain_run(cli, tmp_path: Path) -> None:
    s = street()
    csv = write_csv(tmp_path, s)
    figures = {}
    for name, extra in (("plain", []), ("refined", ["--refine", "--gps-sigma", "1",
                                                     "--heading-sigma", "1.5"])):
        out, report = tmp_path / f"{name}.gpkg", tmp_path / f"{name}.json"
        res = cli("triangulate", csv, "--out", out, "--bearing-sigma", "3", "--truth",
                  tmp_path / "truth.csv", "--json", report, *extra)
        assert res.code == 0, res.stderr
        figures[name] = json.loads(report.read_text())
    refined = figures["refined"]
    assert refined["refine"]["n_cameras_refined"] == 16
    assert refined["refine"]["gps_sigma_m"] == 1.0
    assert "refined 16 of 16 camera(s)" in " ".join(res.stderr.split())
    err = {k: v["metrics"]["error"]["mean_m"] for k, v in figures.items()}
    assert err["refined"] < err["plain"]
    obs = gpd.read_file(tmp_path / "refined.gpkg", layer="observations")
    for column in ("gps_lat", "gps_lon", "shift_m", "heading_shift_deg", "residual_sigma",
                   "outlier"):
        assert column in obs.columns
    assert (obs["shift_m"] > 0).all()
    moved = np.hypot(obs.geometry.y - obs["gps_lat"], obs.geometry.x - obs["gps_lon"])
    assert (moved > 0).all()
    objects = gpd.read_file(tmp_path / "refined.gpkg", layer="objects")
    assert np.isfinite(objects["uncertainty_m"]).all()


def test_cli_refine_sigmas_must_be_positive(cli, tmp_path: Path) -> None:
    csv = write_csv(tmp_path, street())
    for args in (["--gps-sigma", "0"], ["--heading-sigma", "-1"]):
        res = cli("triangulate", csv, "--out", tmp_path / "m.gpkg", "--refine", *args)
        assert res.code == 2, args
        assert len(res.stderr.strip().splitlines()) == 1
