"""What geograph map writes besides the layers: provenance, QGIS styles, image paths, and
every output format by suffix."""

from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import geopandas as gpd
import pyogrio
import pytest
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli import __version__
from geograph_cli.export.qgis import STYLE_COLUMNS
from geograph_cli.export.vector import read_layer

LOW = ["--score-thr", "0.005", "--workers", "0"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic city of 6 panoramas at 256x128, a random model beside it."""
    root = tmp_path_factory.mktemp("city")
    data = synth_data(root, cameras=6, width=256, height=128, seed=5)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return data


@pytest.fixture(scope="module")
def mapped(city: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One map of the city (.gpkg), written through the CLI."""
    from geograph_cli.cli.main import run

    out = tmp_path_factory.mktemp("map") / "trees.gpkg"
    with pytest.raises(SystemExit) as exit_info:
        run(["map", str(city), "--model", str(city.parent / "random.pt"), "--out", str(out),
             *LOW])
    assert exit_info.value.code in (0, None)
    return out


def test_meta_table_records_version_model_options_and_command(mapped: Path, city: Path) -> None:
    table = pyogrio.read_dataframe(mapped, layer="meta")
    meta = dict(zip(table["key"], table["value"], strict=True))
    model = city.parent / "random.pt"
    assert meta["geograph_version"] == __version__
    assert meta["created_by"] == f"geograph {__version__}"
    assert meta["model"] == str(model.resolve())
    assert meta["model_sha256"] == hashlib.sha256(model.read_bytes()).hexdigest()
    assert json.loads(meta["classes"]) == ["tree"]
    options = json.loads(meta["options"])
    assert options["score_thr"] == 0.005 and options["min_views"] == 2
    assert options["edge_thr"] == 0.25  # resolved: the window threshold
    assert options["association_rounds"] == 2  # the rounds that ran
    assert options["min_score"] is None and 0.0 <= options["score_cut"]["tree"] <= 1.0
    assert options["join_radius_m"] == 2.0
    assert options["gps_sigma_m"] == 2.0  # auto, resolved: 6 cameras are too few to read it
    assert meta["source"] == str(city.resolve())
    assert meta["created"][:2] == "20" and "T" in meta["created"]
    assert meta["command_line"].startswith("geograph map ")  # as given, not pytest's argv
    assert "--score-thr 0.005" in meta["command_line"]


def test_layer_styles_follow_the_qgis_convention(mapped: Path) -> None:
    styles = pyogrio.read_dataframe(mapped, layer="layer_styles")
    assert tuple(styles.columns) == STYLE_COLUMNS
    assert set(styles["f_table_name"]) == {"objects", "detections", "cameras", "rays"}
    assert set(styles["f_geometry_column"]) == {pyogrio.read_info(mapped, layer="objects")[
        "geometry_name"]}
    defaults = styles[styles["useAsDefault"].astype(bool)]
    assert sorted(defaults["f_table_name"]) == ["cameras", "detections", "objects", "rays"]
    for qml in styles["styleQML"]:
        root = ET.fromstring(qml.split("\n", 1)[1])  # the document after its DOCTYPE line
        assert root.tag == "qgis" and root.find("renderer-v2") is not None
    objects = defaults[defaults["f_table_name"] == "objects"]["styleQML"].iloc[0]
    renderer = ET.fromstring(objects.split("\n", 1)[1]).find("renderer-v2")
    assert renderer.get("type") == "graduatedSymbol" and renderer.get("attr") == "score"
    assert len(renderer.find("ranges")) == 5
    dets = defaults[defaults["f_table_name"] == "detections"]["styleQML"].iloc[0]
    renderer = ET.fromstring(dets.split("\n", 1)[1]).find("renderer-v2")
    assert renderer.get("attr") == "class"
    assert [c.get("value") for c in renderer.find("categories")] == ["tree"]
    # The styles and meta are tables, not layers: the four spatial layers stay as they were.
    spatial = [name for name, geometry in pyogrio.list_layers(mapped) if geometry is not None]
    assert sorted(spatial) == ["cameras", "detections", "objects", "rays"]


def test_detections_carry_an_image_path_qgis_can_open(mapped: Path, city: Path) -> None:
    dets = gpd.read_file(mapped, layer="detections")
    assert len(dets) > 0
    for image, path in zip(dets["image"], dets["image_path"], strict=True):
        assert Path(path).is_absolute() and Path(path).is_file()
        assert Path(path).stem.startswith(str(image).split("/")[-1].split(".")[0])


@pytest.mark.parametrize("suffix", [".kml"])  # .csv below; every format in test_export
def test_map_writes_each_format_by_suffix(cli, city: Path, mapped: Path, tmp_path: Path,
                                          suffix: str) -> None:
    out = tmp_path / f"trees{suffix}"
    res = cli("map", city, "--model", city.parent / "random.pt", "--out", out, "--all-layers",
              *LOW)
    assert res.code == 0, res.stderr
    reference = {name: gpd.read_file(mapped, layer=name)
                 for name in ("objects", "detections", "cameras", "rays")}
    for name, want in reference.items():
        got = read_layer(tmp_path / f"trees.{name}{suffix}")
        assert len(got) == len(want), name
        assert set(want.columns) <= set(got.columns) | {"geometry", "geom"}, name
        if name == "objects" and len(want):
            assert got["score"].round(9).tolist() == want["score"].round(9).tolist()
            assert got.geometry.x.round(9).tolist() == want.geometry.x.round(9).tolist()
    assert not (tmp_path / f"trees{suffix}").exists()  # --all-layers: per-layer files only


def test_csv_objects_have_lat_lon_columns_and_eval_reads_them(cli, city: Path, tmp_path: Path
                                                              ) -> None:
    out = tmp_path / "trees.csv"
    res = cli("map", city, "--model", city.parent / "random.pt", "--out", out, *LOW)
    assert res.code == 0, res.stderr
    assert out.read_text().splitlines()[0].startswith("lat,lon,id,class,score")
    res = cli("eval", "--haversine", out, "--truth", city, "--split", "all")
    assert res.code == 0, res.stderr
