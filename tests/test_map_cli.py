"""geograph map from the command line: layers and their schema, bad input, bad options."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import geopandas as gpd
import pyogrio
import pytest
import torch
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.export.vector import read_meta
from geograph_cli.mapping.store import partial_dir

TINY_TRAIN = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
              "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]
# Random weights score about 0.01 everywhere: a low threshold keeps detections to map.
LOW = ["--score-thr", "0.005", "--workers", "0"]
LAYERS = {"objects": {"id", "class", "score", "n_views", "uncertainty_m"},
          "detections": {"image", "class", "xmin", "ymin", "xmax", "ymax", "score",
                         "object_id"},
          "cameras": {"image", "heading"},
          "rays": {"object_id", "image", "bearing_deg"}}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic city of 8 panoramas at 256x128, a random model beside it."""
    root = tmp_path_factory.mktemp("city")
    data = synth_data(root, cameras=8, width=256, height=128, seed=3)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return data


@pytest.fixture(scope="module")
def photos(city: Path) -> Path:
    """The city's images as a plain folder posed by a sidecar CSV."""
    folder = city.parent / "photos"
    folder.mkdir()
    rows = list(csv.DictReader((city.parent / "world" / "truth" / "cameras.csv").open()))
    with (folder / "poses.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["image", "lat", "lon", "heading", "camera"])
        for row in rows:
            name = f"{row['image_id']}.jpg"
            shutil.copy(city.parent / "world" / "Images" / name, folder / name)
            writer.writerow([name, row["lat"], row["lon"], row["heading_deg"],
                             "equirectangular"])
    return folder


def _model(city: Path) -> Path:
    return city.parent / "random.pt"


def _read(path: Path) -> dict[str, gpd.GeoDataFrame]:
    """The map's spatial layers (not its meta and layer_styles tables)."""
    return {name: gpd.read_file(path, layer=name)
            for name, geometry in pyogrio.list_layers(path) if geometry is not None}


def test_map_writes_four_consistent_layers_in_wgs84(cli, city, tmp_path) -> None:
    out = tmp_path / "trees.gpkg"
    res = cli("map", city, "--model", _model(city), "--out", out, *LOW)
    assert res.code == 0, res.stderr
    assert "objects" in res.stdout and "time: detect" in res.stdout
    assert "under the score cut" in res.stdout  # --min-score auto says what it dropped
    layers = _read(out)
    assert set(layers) == set(LAYERS)
    for name, columns in LAYERS.items():
        frame = layers[name]
        assert frame.crs.to_epsg() == 4326, name
        assert columns <= set(frame.columns), name
    objects, dets, cams, rays = (layers[n] for n in ("objects", "detections", "cameras", "rays"))
    assert len(cams) == 8 and len(objects) > 0
    assert objects["id"].tolist() == list(range(len(objects)))
    # A detection belongs to a map object, or to none when its object was seen in fewer
    # than --min-views (2) images; an object's views are its detections' images.
    linked = dets[dets["object_id"] >= 0]
    assert set(linked["object_id"]) == set(objects["id"])
    assert set(dets["object_id"]) <= set(objects["id"]) | {-1}
    views = linked.groupby("object_id")["image"].nunique()
    assert (objects.set_index("id")["n_views"] == views).all()
    assert (objects["n_views"] >= 2).all()
    assert (objects["expected_views"] >= objects["n_views"]).all()
    assert ((objects["score"] >= 0) & (objects["score"] <= 1)).all()
    assert (objects["uncertainty_m"] > 0).all()
    # A ray runs from its image's camera to its object.
    assert len(rays) == len(linked)
    obj_xy = {i: (g.x, g.y) for i, g in zip(objects["id"], objects.geometry, strict=True)}
    cam_xy = {i: (g.x, g.y) for i, g in zip(cams["image"], cams.geometry, strict=True)}
    for oid, image, line in zip(rays["object_id"], rays["image"], rays.geometry, strict=True):
        (x0, y0), (x1, y1) = line.coords
        assert (x1, y1) == pytest.approx(obj_xy[oid], abs=1e-9)
        assert (x0, y0) == pytest.approx(cam_xy[image], abs=1e-9)
    # Partial results are cleaned up after a successful run.
    assert not partial_dir(out).exists()


@pytest.mark.slow
def test_map_with_a_briefly_trained_model_and_viz(cli, city, tmp_path) -> None:
    run_dir = tmp_path / "run"
    res = cli("train", "--data", city, "--out", run_dir, "--max-steps", "2", *TINY_TRAIN)
    assert res.code == 0, res.stderr
    out = tmp_path / "trees.geojson"
    res = cli("map", city, "--model", run_dir, "--out", out, "--viz", tmp_path / "viz",
              "--all-layers", *LOW)
    assert res.code == 0, res.stderr
    files = sorted(p.name for p in tmp_path.glob("trees*.geojson"))
    assert files == [f"trees.{n}.geojson" for n in sorted(LAYERS)]
    objects = gpd.read_file(tmp_path / "trees.objects.geojson")
    assert objects.crs.to_epsg() == 4326
    pictures = list((tmp_path / "viz").glob("*.jpg"))
    assert len(pictures) == 2  # the prepared city's two scenes
    import cv2

    sheet = cv2.imread(str(pictures[0]))
    assert sheet.shape[1] == 256 and sheet.shape[0] == 4 * 128  # four views stacked


def test_folder_input_with_bad_images_goes_on_and_counts_them(cli, city, photos,
                                                              tmp_path) -> None:
    folder = tmp_path / "photos"
    shutil.copytree(photos, folder)
    images = sorted(folder.glob("*.jpg"))
    data = images[0].read_bytes()
    images[0].write_bytes(data[: len(data) - 400])  # truncated
    shutil.copy(images[1], folder / "stray.jpg")  # no pose: not in the CSV, no EXIF
    lines = (folder / "poses.csv").read_text().splitlines()
    # A far-away camera: its scene has one image.
    far = lines[3].split(",")
    far[1] = str(float(far[1]) + 0.01)
    lines[3] = ",".join(far)
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "m.gpkg"
    res = cli("map", folder, "--model", _model(city), "--out", out, "--views", "3", *LOW)
    assert res.code == 0, res.stderr
    assert f"{images[0].name}: not a readable image" in res.stderr
    assert "stray.jpg" in res.stderr and "no pose" in res.stderr
    assert "has one image" in res.stderr
    assert "skipped: unreadable image" in res.stdout and "skipped: no pose" in res.stdout
    assert "scenes of one image" in res.stdout
    layers = _read(out)
    assert len(layers["cameras"]) == 7  # 9 files: one truncated, one without a pose
    assert images[0].stem not in set(layers["detections"]["image"])


def test_zero_detections_write_empty_layers(cli, city, tmp_path) -> None:
    out = tmp_path / "none.gpkg"
    res = cli("map", city, "--model", _model(city), "--out", out, "--score-thr", "1",
              "--workers", "0", "--limit", "5")
    assert res.code == 0, res.stderr
    assert "no detections" in res.stderr
    layers = _read(out)
    assert len(layers["objects"]) == 0 and len(layers["cameras"]) == 5


def test_class_filter_and_limit(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "a.gpkg", "--class",
              "sign", *LOW)
    assert res.code == 2 and "--class 'sign'" in res.stderr and "tree" in res.stderr
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "b.gpkg", "--class",
              "tree", "--limit", "4", "--views", "2", *LOW)
    assert res.code == 0, res.stderr
    layers = _read(tmp_path / "b.gpkg")
    assert len(layers["cameras"]) == 4 and set(layers["objects"]["class"]) <= {"tree"}


def test_incompatible_checkpoints_stop_before_any_work(cli, city, tmp_path) -> None:
    out = tmp_path / "m.gpkg"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"nothing")
    res = cli("map", city, "--model", junk, "--out", out)
    assert res.code == 1 and "junk.pt" in res.stderr
    # Weights of another shape than the config says.
    ckpt = torch.load(_model(city), weights_only=True)
    ckpt["model_config"]["gnn_hidden"] = 32
    torch.save(ckpt, tmp_path / "wrong.pt")
    res = cli("map", city, "--model", tmp_path / "wrong.pt", "--out", out)
    assert res.code == 1 and "wrong.pt" in res.stderr and "does not fit" in res.stderr
    ckpt["model_config"]["future_option"] = 1
    torch.save(ckpt, tmp_path / "newer.pt")
    res = cli("map", city, "--model", tmp_path / "newer.pt", "--out", out)
    assert res.code == 1 and "newer.pt" in res.stderr
    for r in (res,):
        assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and not partial_dir(out).exists()


def test_existing_out_without_overwrite_exits_2_before_work(cli, city, tmp_path) -> None:
    out = tmp_path / "m.gpkg"
    out.write_text("keep me")
    res = cli("map", city, "--model", tmp_path / "missing.pt", "--out", out)
    assert res.code == 2 and "--overwrite" in res.stderr
    assert out.read_text() == "keep me"
    res = cli("map", city, "--model", _model(city), "--out", out, "--overwrite", "--limit", "2",
              *LOW)
    assert res.code == 0, res.stderr
    assert len(_read(out)["cameras"]) == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--batch-size", "0"], "--batch-size"),
        (["--workers", "-1"], "--workers"),
        (["--score-thr", "1.5"], "--score-thr"),
        (["--edge-thr", "1"], "--edge-thr"),
        (["--radius", "-3"], "--radius"),
        (["--views", "0"], "--views"),
        (["--limit", "0"], "--limit"),
        (["--merge-radius", "-1"], "--merge-radius"),
        (["--join-radius", "-0.5"], "--join-radius"),
        (["--association-rounds", "0"], "--association-rounds"),
        (["--min-score", "high"], "--min-score"),
        (["--gps-sigma", "far"], "--gps-sigma"),
        (["--gps-sigma", "0"], "--gps-sigma"),
        (["--min-score", "1.2"], "--min-score"),
        (["--cluster", "kmeans"], "--cluster"),
        (["--device", "tpu"], "--device"),
        (["--out", "map.shp"], ".shp"),
        (["--out", "map.txt"], ".gpkg, .geojson, .fgb, .csv, .kml"),
        (["--resume"], "--resume"),
    ],
)
def test_bad_options_exit_2_with_one_line(cli, city, tmp_path, args, message) -> None:
    out = ["--out", str(tmp_path / "m.gpkg")] if "--out" not in args else []
    res = cli("map", city, "--model", _model(city), *out, *args)
    assert res.code == 2, res.stderr
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_missing_source_exits_2(cli, city, tmp_path) -> None:
    res = cli("map", tmp_path / "nowhere", "--model", _model(city), "--out", tmp_path / "m.gpkg")
    assert res.code == 2 and "nowhere" in res.stderr


def test_rounds_that_cannot_run_are_said(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "m.gpkg",
              "--association-rounds", "3", "--edges", "gnn", *LOW)
    assert res.code == 0, res.stderr
    assert "--association-rounds 3: one round runs with --edges gnn" in res.stderr


def test_register_runs_and_says_what_it_did(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "m.gpkg",
              "--register", "--gps-sigma", "3", "--heading-sigma", "3", *LOW)
    assert res.code == 0, res.stderr
    assert "camera(s) registered first" in res.stderr
    assert "register: cameras registered" in res.stdout
    meta = read_meta(tmp_path / "m.gpkg")
    assert '"register": true' in " ".join(meta.values()), meta
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "g.gpkg",
              "--register", "--edges", "gnn", *LOW)
    assert res.code == 0, res.stderr
    assert "--register: no effect with --edges gnn" in res.stderr


def test_track_smoothing_moves_the_cameras_and_keeps_the_fixes(cli, city, tmp_path) -> None:
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.geometry import LocalFrame

    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "m.gpkg",
              "--no-refine", *LOW)
    assert res.code == 0, res.stderr
    assert "camera(s) smoothed along their track" in res.stderr
    assert "track: cameras smoothed" in res.stdout
    cams = gpd.read_file(tmp_path / "m.gpkg", layer="cameras")
    fixes = {c.image_id: c for c in PreparedDataset.open(city).cameras.values()}
    lat = [fixes[i].lat for i in cams["image"]]
    lon = [fixes[i].lon for i in cams["image"]]
    # The layer keeps the fixes as read; the camera points are the smoothed positions.
    assert cams["gps_lat"].tolist() == pytest.approx(lat, abs=1e-9)
    assert cams["gps_lon"].tolist() == pytest.approx(lon, abs=1e-9)
    frame = LocalFrame.around(cams["gps_lat"].to_numpy(), cams["gps_lon"].to_numpy())
    e0, n0 = frame.to_local(cams["gps_lat"].to_numpy(), cams["gps_lon"].to_numpy())
    e1, n1 = frame.to_local(cams.geometry.y.to_numpy(), cams.geometry.x.to_numpy())
    moved = ((e1 - e0) ** 2 + (n1 - n0) ** 2) ** 0.5
    assert cams["shift_m"].to_numpy() == pytest.approx(moved, abs=1e-3)
    assert moved.max() > 0.01
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "raw.gpkg",
              "--no-refine", "--no-smooth-track", *LOW)
    assert res.code == 0, res.stderr
    assert "smoothed" not in res.stderr
    raw = gpd.read_file(tmp_path / "raw.gpkg", layer="cameras")
    assert raw.geometry.y.tolist() == pytest.approx(lat, abs=1e-9)
    assert '"smooth_track": false' in " ".join(read_meta(tmp_path / "raw.gpkg").values())


def test_a_model_of_other_classes_than_the_data_is_warned_of(cli, city, tmp_path) -> None:
    # A sign model on a city annotated with trees maps nothing the data holds: said once,
    # naming both, and the map is still written (the user may want it all the same).
    signs = tmp_path / "signs.pt"
    save_tiny_checkpoint(signs, tiny_model(), ["sign"])
    res = cli("map", city, "--model", signs, "--out", tmp_path / "s.gpkg", "--limit", "2",
              *LOW)
    assert res.code == 0, res.stderr
    lines = [line for line in res.stderr.splitlines() if "annotations are of class" in line]
    assert len(lines) == 1 and "tree" in lines[0] and "sign" in lines[0]
    assert "geograph train --data" in lines[0]
    assert (tmp_path / "s.gpkg").is_file()
    res = cli("map", city, "--model", _model(city), "--out", tmp_path / "t.gpkg", "--limit",
              "2", *LOW)
    assert res.code == 0 and "annotations are of class" not in res.stderr
