"""geograph map with a detector-only run (train --stage detector): geometry alone associates
and places the objects, the note and the map's meta say so, --edges gnn is refused."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pyogrio
import pytest
from map_fixtures import TruthRun, synth_data, tiny_model

from geograph_cli.errors import UsageError
from geograph_cli.export.vector import read_meta
from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.associate import ModelEdgeScorer
from geograph_cli.mapping.detect import DetectorOnlyModel, is_detector_only
from geograph_cli.mapping.localize import localise_detections
from geograph_cli.mapping.options import DETECTOR_ONLY_NOTE, MapOptions
from geograph_cli.mapping.store import partial_dir
from geograph_cli.model.checkpoint import LAST_NAME, load_checkpoint

TINY_TRAIN = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
              "--head-repeats", "1", "--workers", "0", "--no-pretrained"]
# A detector trained for one step scores about 0.01 everywhere: a low threshold keeps
# detections to map.
LOW = ["--score-thr", "0.005", "--workers", "0"]
OBJECT_COLUMNS = {"id", "class", "score", "n_views", "uncertainty_m"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic city of 8 panoramas at 256x128."""
    return synth_data(tmp_path_factory.mktemp("detcity"), cameras=8, width=256, height=128,
                      seed=3)


@pytest.fixture(scope="module")
def detector_run(city: Path) -> Path:
    """A detector-only run trained for one step on the city."""
    from geograph_cli.cli.main import run

    out = city.parent / "det"
    with pytest.raises(SystemExit) as exit_info:
        run(["train", "--stage", "detector", "--data", str(city), "--out", str(out),
             "--max-steps", "1", *TINY_TRAIN])
    assert exit_info.value.code in (0, None)
    assert load_checkpoint(out / LAST_NAME).model_kind == "detector"
    return out


def _layers(path: Path) -> dict[str, gpd.GeoDataFrame]:
    return {name: gpd.read_file(path, layer=name)
            for name, geometry in pyogrio.list_layers(path) if geometry is not None}


def _notes(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if DETECTOR_ONLY_NOTE in line]


def test_detector_only_run_maps_by_geometry_and_says_so(cli, city, detector_run,
                                                        tmp_path) -> None:
    out = tmp_path / "det.gpkg"
    res = cli("map", city, "--model", detector_run, "--out", out, "--backend", "torch", *LOW)
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    # One note, which also says that the default --edges mean came to geometry.
    notes = _notes(res.stderr)
    assert len(notes) == 1 and "--edges mean taken as geometry" in notes[0], res.stderr
    layers = _layers(out)
    assert {"objects", "detections", "cameras", "rays"} <= set(layers)
    assert set(layers["objects"].columns) >= OBJECT_COLUMNS
    assert len(layers["detections"]) > 0 and len(layers["cameras"]) == 8
    meta = read_meta(out)
    assert json.loads(meta["options"])["edges"] == "geometry"
    assert meta["model"].endswith("best.pt") and Path(meta["model"]).parent == \
        detector_run.resolve()
    assert not partial_dir(out).exists()


def test_edges_geometry_with_a_detector_only_run_needs_no_fallback(cli, city, detector_run,
                                                                   tmp_path) -> None:
    out = tmp_path / "geo.csv"
    res = cli("map", city, "--model", detector_run, "--out", out, "--edges", "geometry",
              "--association", "scenes", "--backend", "torch", *LOW)
    assert res.code == 0, res.stderr
    notes = _notes(res.stderr)
    assert len(notes) == 1 and "taken as" not in notes[0]
    assert out.is_file()


def test_edges_gnn_with_a_detector_only_run_is_refused_in_one_line(cli, city, detector_run,
                                                                   tmp_path) -> None:
    out = tmp_path / "gnn.gpkg"
    res = cli("map", city, "--model", detector_run, "--out", out, "--edges", "gnn", *LOW)
    assert res.code == 2
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert "--edges gnn" in lines[0] and "detector-only" in lines[0]
    assert str(detector_run) in lines[0] and "--edges geometry" in lines[0]
    assert not out.exists() and not partial_dir(out).exists()


# Scores well above the untrained detector's float noise, so every runtime keeps the same
# boxes; every object kept, so the layers compare.
BACKEND_ARGS = ["--score-thr", "0.009", "--workers", "0", "--min-views", "1",
                "--min-score", "0"]


@pytest.fixture(scope="module")
def torch_map(city: Path, detector_run: Path) -> Path:
    """The detector-only run's map with the torch backend, under BACKEND_ARGS."""
    from geograph_cli.cli.main import run

    out = city.parent / "torch.gpkg"
    with pytest.raises(SystemExit) as exit_info:
        run(["map", str(city), "--model", str(detector_run), "--out", str(out), "--backend",
             "torch", *BACKEND_ARGS])
    assert exit_info.value.code in (0, None)
    return out


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_backend_maps_a_detector_only_run_like_torch(cli, city, detector_run, torch_map,
                                                     tmp_path, backend) -> None:
    if importlib.util.find_spec(backend) is None or importlib.util.find_spec("onnx") is None:
        pytest.skip(f"{backend} is not installed")
    out = tmp_path / f"{backend}.gpkg"
    res = cli("map", city, "--model", detector_run, "--out", out, "--backend", backend,
              *BACKEND_ARGS)
    assert res.code == 0, res.stderr
    assert len(_notes(res.stderr)) == 1
    assert list(detector_run.glob("*.onnx")), "the export is cached beside the checkpoint"
    assert json.loads(read_meta(out)["options"])["edges"] == "geometry"
    a, b = _layers(torch_map)["detections"], _layers(out)["detections"]
    assert len(a) > 0 and abs(len(a) - len(b)) <= 1
    assert set(_layers(out)["objects"].columns) >= OBJECT_COLUMNS


@pytest.fixture(scope="module")
def truth(city: Path) -> TruthRun:
    return TruthRun(city)


def test_detector_only_places_are_the_flat_ground_projections(truth) -> None:
    # tiny_model's geo net starts at zero: its places are the flat-ground projections,
    # which a detector-only model gives without one.
    model = tiny_model(image_hw=(128, 256))
    only = DetectorOnlyModel(model.detector).eval()
    frame = LocalFrame.around(truth.images.lat, truth.images.lon)
    flat = localise_detections(only, truth.images, truth.table, frame)
    full = localise_detections(model, truth.images, truth.table, frame)
    assert len(flat.pos) == len(truth.table) > 0
    np.testing.assert_allclose(flat.pos, full.pos, atol=1e-3)
    np.testing.assert_allclose(flat.cam, full.cam, atol=1e-6)
    np.testing.assert_allclose(flat.bearing_deg, full.bearing_deg, atol=1e-6)
    assert is_detector_only(only) and not is_detector_only(model)


def test_a_detector_only_model_has_no_gnn_scores(truth) -> None:
    only = DetectorOnlyModel(tiny_model(image_hw=(128, 256)).detector).eval()
    frame = LocalFrame.around(truth.images.lat, truth.images.lon)
    scorer = ModelEdgeScorer(only, truth.images, truth.table, frame)
    assert scorer([]) == []
    with pytest.raises(ValueError, match="geometry"):
        scorer([np.arange(3)])


@pytest.mark.parametrize("edges", ["mean", "max", "geometry"])
def test_for_detector_only_takes_geometry_edges(edges) -> None:
    options, note = MapOptions(edges=edges).for_detector_only(Path("run/best.pt"))
    assert options.edges == "geometry" and note.startswith(DETECTOR_ONLY_NOTE)
    assert (f"--edges {edges} taken as geometry" in note) == (edges != "geometry")
    assert options.rounds() == 2  # geometry keeps the later association rounds


def test_for_detector_only_refuses_gnn_edges() -> None:
    with pytest.raises(UsageError, match="--edges gnn: run/best.pt is a detector-only run"):
        MapOptions(edges="gnn").for_detector_only(Path("run/best.pt"))
