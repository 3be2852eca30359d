"""A map that keeps no object: every stage after association takes it, and it is written,
read back and scored as an empty map (exit 0, a warning saying why it is empty)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pyogrio
import pytest
from hostile_fixtures import tiny_city_with_random_model

import geograph_cli.mapping.run as map_run
from geograph_cli.mapping.evidence import class_score_cuts, drop_objects, score_by_evidence
from geograph_cli.mapping.merge import fuse_objects, join_and_refit
from geograph_cli.mapping.store import partial_dir

LOW = ["--score-thr", "0.005", "--workers", "0", "--limit", "4"]

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared city of 8 panoramas with a random model beside it."""
    return tiny_city_with_random_model(tmp_path_factory.mktemp("empty-maps"))


def _map(cli, data: Path, out: Path, *extra: str):
    return cli("map", data, "--model", data.parent / "random.pt", "--out", out, *LOW, *extra)


@pytest.fixture
def every_detection_an_outlier(monkeypatch: pytest.MonkeyPatch) -> None:
    """Refinement that gates out every detection (as float16 scores, or GPS far worse than
    --gps-sigma, do on a tiny city)."""
    real = map_run.refine_map

    def all_outliers(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        refined = real(*args, **kwargs)
        return replace(refined, outlier=np.ones_like(refined.outlier))

    monkeypatch.setattr(map_run, "refine_map", all_outliers)


def _warnings(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warning:")]


# --- the stages, on no objects ------------------------------------------------------------
def test_dropping_objects_renumbers_and_takes_an_empty_object_list() -> None:
    labels = np.array([0, 2, -1, 1, 2])
    assert drop_objects(labels, np.array([True, False, True])).tolist() == [0, 1, -1, -1, 1]
    assert drop_objects(np.array([-1, -1]), np.zeros(0, bool)).tolist() == [-1, -1]
    assert drop_objects(np.zeros(0, np.int64), np.zeros(0, bool)).tolist() == []
    assert drop_objects(labels, np.zeros(3, bool)).tolist() == [-1] * 5


def test_fuse_join_and_score_take_detections_of_no_object() -> None:
    rng = np.random.default_rng(0)
    labels = np.full(3, -1)
    pos, cam = rng.random((3, 2)), rng.random((3, 2))
    bearing, score = np.zeros(3), np.ones(3)
    cls, image = np.zeros(3, int), np.arange(3)
    fused = fuse_objects(labels, pos, cam, bearing, score, cls, image)
    assert len(fused.east) == 0
    joined = join_and_refit(labels, fused, pos, cam, bearing, score, cls, image, 2.0)
    assert joined.labels.tolist() == [-1, -1, -1] and joined.released == 0
    scored = score_by_evidence(labels, np.zeros((0, 2)), fused.score, fused.n_views, image,
                               cam, bearing, rng.random((4, 2)), np.zeros(4), np.full(4, 360.0))
    assert [len(a) for a in scored] == [0, 0, 0]
    assert class_score_cuts(np.zeros(0), np.zeros(0, int), None) == {}
    assert len(fused.take(np.zeros(0, bool)).east) == 0


# --- the command -------------------------------------------------------------------------
@pytest.mark.usefixtures("every_detection_an_outlier")
def test_a_map_whose_detections_all_leave_their_objects_is_written_empty(
        city, tmp_path, cli) -> None:
    out = tmp_path / "m.gpkg"
    res = _map(cli, city, out, "--all-layers")
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    (why,) = [w for w in _warnings(res.stderr) if "no objects" in w]
    assert "refinement" in why and "--gps-sigma" in why and "written empty" in why
    assert out.is_file() and not partial_dir(out).exists()
    layers = dict(pyogrio.list_layers(out))
    assert {"objects", "cameras", "detections", "rays"} <= set(layers)
    objects = pyogrio.read_dataframe(out, layer="objects")
    assert len(objects) == 0 and {"score", "class", "n_views"} <= set(objects.columns)
    detections = pyogrio.read_dataframe(out, layer="detections")
    assert len(detections) > 0  # the detections stay, in no object
    scored = cli("eval", "--haversine", out, "--truth", city)
    assert scored.code == 0, scored.stderr
    assert "0 predicted" in scored.stdout + scored.stderr


@pytest.mark.usefixtures("every_detection_an_outlier")
def test_a_resumed_run_that_ends_empty_is_written(city, tmp_path, cli, monkeypatch) -> None:
    out = tmp_path / "m.gpkg"
    real = map_run.evidence_stage

    def ctrl_c(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise KeyboardInterrupt

    monkeypatch.setattr(map_run, "evidence_stage", ctrl_c)
    assert _map(cli, city, out).code == 130
    assert partial_dir(out).is_dir() and not out.exists()
    monkeypatch.setattr(map_run, "evidence_stage", real)
    res = _map(cli, city, out, "--resume")
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert any("no objects" in w for w in _warnings(res.stderr))
    assert len(pyogrio.read_dataframe(out, layer="objects")) == 0
    assert not partial_dir(out).exists()


def test_a_map_emptied_by_min_views_says_so_and_reads_back_as_csv(city, tmp_path, cli) -> None:
    out = tmp_path / "m.csv"
    res = _map(cli, city, out, "--min-views", "50")
    assert res.code == 0, res.stderr
    (why,) = [w for w in _warnings(res.stderr) if "no objects" in w]
    assert "--min-views 50" in why
    header = out.read_text().splitlines()
    assert len(header) == 1 and "score" in header[0]  # the columns of an empty layer stay
    scored = cli("eval", "--haversine", out, "--truth", city, "--split", "all")
    assert scored.code == 0, scored.stderr
    assert "0 predicted" in scored.stdout + scored.stderr
