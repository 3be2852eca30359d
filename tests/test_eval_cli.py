"""geograph eval end to end: a map file against the truth, a tiny trained model, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import geopandas as gpd
import numpy as np
import pytest
import shapely

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.map import map_split, truth_objects
from geograph_cli.export import objects_layer, write_layers
from geograph_cli.export.qgis import meta_table
from geograph_cli.geometry import LocalFrame
from geograph_cli.model.checkpoint import LAST_NAME, Checkpoint, load_checkpoint, save_checkpoint
from geograph_cli.training.tasks import build_task

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]


def _run(*args: object) -> None:
    from geograph_cli.cli.main import run

    with pytest.raises(SystemExit) as exit_info:
        run([str(a) for a in args])
    assert exit_info.value.code in (0, None)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny city with a test split and a 2-step model trained on it."""
    root = tmp_path_factory.mktemp("evalcli")
    _run("synth", root / "world", "--cameras", "16", "--width", "256", "--height", "128",
         "--seed", "5", "--val-fraction", "0.25", "--test-fraction", "0.25")
    _run("prepare", root / "world", "--out", root / "data")
    _run("train", "--data", root / "data", "--out", root / "run", "--max-steps", "2",
         "--seed", "1", *TINY)
    # A detector-only checkpoint, built rather than trained (its weights do not matter).
    joint = load_checkpoint(root / "run" / LAST_NAME)
    det_cfg = joint.model_config["detector"]
    task = build_task("detector", det_cfg, joint.classes, load_weights=False)
    save_checkpoint(root / "det" / LAST_NAME, Checkpoint(
        "detector", det_cfg, task.model.state_dict(), classes=joint.classes))
    return {"root": root, "data": root / "data", "run": root / "run", "det": root / "det"}


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


def _shifted_map(tiny: dict[str, Path], path: Path, shift_m: float, drop: int = 1,
                 crs: str | None = None) -> int:
    """The test split's true objects moved shift_m metres east, minus `drop` of them;
    returns the number of non-difficult true objects."""
    truth = truth_objects(PreparedDataset.open(tiny["data"]), "test")
    frame = LocalFrame.around(truth.lat, truth.lon)
    e, n = frame.to_local(truth.lat, truth.lon)
    lat, lon = frame.to_geo(np.asarray(e) + shift_m, n)
    keep = np.flatnonzero(~truth.difficult)[drop:]
    layer = objects_layer(np.asarray(lat)[keep], np.asarray(lon)[keep],
                          np.linspace(1, 0.5, len(keep)), np.full(len(keep), 2),
                          np.ones(len(keep)), "tree")
    if crs is None:
        write_layers(path, {"objects": layer})
    else:
        layer.to_crs(crs).to_file(path, layer="objects", driver="GPKG", engine="pyogrio")
    return int((~truth.difficult).sum())


def test_haversine_map_against_the_truth(cli, tiny, tmp_path) -> None:
    n_true = _shifted_map(tiny, tmp_path / "m.gpkg", shift_m=3.0)
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
              "--json", tmp_path / "m.json", "--plots", tmp_path / "plots")
    assert res.code == 0, res.stderr
    assert "precision" in res.stdout and "geo error" in res.stdout
    got = json.loads((tmp_path / "m.json").read_text())["haversine"]
    by = {t["max_dist_m"]: t for t in got["thresholds"]}
    # Every prediction is 3 m from its object: none within 2 m, all within 4 and 8 m.
    assert by[2.0]["tp"] == 0 and by[4.0]["tp"] == n_true - 1 and by[8.0]["fp"] == 0
    assert by[4.0]["recall"] == pytest.approx((n_true - 1) / n_true)
    assert got["error"]["mean_m"] == pytest.approx(3.0, abs=0.05)
    for name in ("haversine_error_hist.png", "haversine_pr.png", "haversine_map.png"):
        image = cv2.imread(str(tmp_path / "plots" / name))
        assert image is not None and image.shape[0] > 100 and image.std() > 5, name

    # The same map in Web Mercator is reprojected and scores the same.
    _shifted_map(tiny, tmp_path / "web.gpkg", shift_m=3.0, crs="EPSG:3857")
    res = cli("eval", "--haversine", tmp_path / "web.gpkg", "--truth", tiny["data"],
              "--json", tmp_path / "web.json")
    assert res.code == 0, res.stderr
    assert json.loads((tmp_path / "web.json").read_text())["haversine"]["thresholds"] == \
        got["thresholds"]


def test_model_with_baselines_json_and_plots(cli, tiny, tmp_path) -> None:
    res = cli("eval", "--model", tiny["run"], "--data", tiny["data"], "--baselines",
              "--json", tmp_path / "e.json", "--plots", tmp_path / "p", "--score-thr", "0.05")
    assert res.code == 0, res.stderr
    for row in ("geometry only", "appearance only", "not given", "GeoGraph (ours)"):
        assert row in res.stdout, row
    payload = json.loads((tmp_path / "e.json").read_text())["model"]
    assert payload["methods"]["appearance"] == "not given"
    for method in ("geometry", "ours"):
        figures = payload["methods"][method]
        for key in ("det_map", "det_ap_tree", "reid_map", "edge_precision", "edge_recall",
                    "edge_f1", "geo_mae_m", "geo_median_m", "geo_p90_m"):
            assert key in figures, (method, key)
    # Same detector, same detections: the geometry row differs in association only.
    assert payload["methods"]["geometry"]["det_map"] == payload["methods"]["ours"]["det_map"]
    for name in ("model_error_hist.png", "model_reid_pr.png", "model_map.png",
                 "model_objects_per_true.png"):
        assert cv2.imread(str(tmp_path / "p" / name)) is not None, name


def test_edge_threshold_reaches_the_clustering(cli, tiny, tmp_path) -> None:
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.evaluation.scene import load_eval_model, split_scenes
    from geograph_cli.model.geograph import infer_scenes
    from geograph_cli.training.samples import AugmentConfig, SceneDataset, collate_scenes

    out = tmp_path / "t.json"
    res = cli("eval", "--model", tiny["run"], "--data", tiny["data"], "--score-thr", "0.05",
              "--edge-thr", "0.2", "--json", out)
    assert res.code == 0, res.stderr
    assert json.loads(out.read_text())["model"]["edge_thr"] == 0.2
    loaded = load_eval_model(tiny["run"])
    data = PreparedDataset.open(tiny["data"])
    scenes = SceneDataset(split_scenes(data, "test"), data.cameras, data.annotations,
                          data.image_path, loaded.classes, loaded.config.detector.image_size,
                          AugmentConfig.off())
    batch = collate_scenes([scenes[0]])
    low, high = (infer_scenes(loaded.model, batch, score_thr=0.01, edge_thr=t)[0]
                 for t in (0.01, 0.99))
    assert len(low.view) == len(high.view) > 1
    # Cannot-link merges in the same order whatever the threshold; a lower one merges on.
    assert low.num_objects <= high.num_objects
    assert high.num_objects == len(high.view) or float(high.edge_scores.max()) >= 0.99


def test_views_cut_scenes_and_appearance_model_row(cli, tiny, tmp_path) -> None:
    res = cli("eval", "--model", tiny["run"], "--data", tiny["data"], "--views", "2",
              "--appearance-model", tiny["run"], "--cluster", "cc", "--json", tmp_path / "v.json")
    assert res.code == 0, res.stderr
    # The run used camera metadata, so the appearance-only row warns it is not one.
    assert "--metadata none" in res.stderr
    payload = json.loads((tmp_path / "v.json").read_text())["model"]
    assert payload["views"] == 2 and isinstance(payload["methods"]["appearance"], dict)
    assert "appearance only" in res.stdout


@pytest.mark.filterwarnings("ignore:'crs' was not provided")
def _with_extras(tiny: dict[str, Path], path: Path, extra_east_m: list[float]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The test split's true objects as a map plus one prediction per extra_east_m, that far
    east of the city's northernmost object and 30 m north of it (no true object near);
    returns the extras' (lat, lon)."""
    truth = truth_objects(PreparedDataset.open(tiny["data"]), "test")
    frame = LocalFrame.around(truth.lat, truth.lon)
    e, n = (np.asarray(v) for v in frame.to_local(truth.lat, truth.lon))
    top = int(np.argmax(n))
    x_lat, x_lon = (np.asarray(v) for v in frame.to_geo(e[top] + np.array(extra_east_m),
                                                        np.full(len(extra_east_m),
                                                                n[top] + 30.0)))
    keep = ~truth.difficult
    lat = np.concatenate([truth.lat[keep], x_lat])
    lon = np.concatenate([truth.lon[keep], x_lon])
    k = len(lat)
    write_layers(path, {"objects": objects_layer(lat, lon, np.linspace(1, 0.5, k),
                                                 np.full(k, 2), np.ones(k), "tree")})
    return x_lat, x_lon


def test_map_classes_are_matched_within_each_class(cli, tiny, tmp_path) -> None:
    truth = truth_objects(PreparedDataset.open(tiny["data"]), "test")
    keep = np.flatnonzero(~truth.difficult)
    n = len(keep)
    # Every true tree mapped exactly, the first two as poles.
    names = ["pole", "pole"] + ["tree"] * (n - 2)
    write_layers(tmp_path / "m.gpkg", {"objects": objects_layer(
        truth.lat[keep], truth.lon[keep], np.linspace(1, 0.5, n), np.full(n, 2), np.ones(n),
        names)})
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
              "--json", tmp_path / "m.json")
    assert res.code == 0, res.stderr
    assert "per class" in res.stdout and "pole" in res.stdout
    got = json.loads((tmp_path / "m.json").read_text())["haversine"]
    assert got["by_class"] is True
    by = {t["max_dist_m"]: t for t in got["thresholds"]}
    assert (by[4.0]["tp"], by[4.0]["fp"], by[4.0]["fn"]) == (n - 2, 2, 2)
    assert got["classes"]["pole"]["n_pred"] == 2 and got["classes"]["pole"]["n_true"] == 0
    assert got["classes"]["tree"]["thresholds"][1]["tp"] == n - 2
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
              "--any-class", "--json", tmp_path / "any.json")
    assert res.code == 0, res.stderr
    assert "(any class)" in res.stdout and "per class" not in res.stdout
    got = json.loads((tmp_path / "any.json").read_text())["haversine"]
    assert got["by_class"] is False and "classes" not in got
    assert got["thresholds"][1]["tp"] == n


def test_map_of_other_classes_exits_1_naming_both(cli, tiny, tmp_path) -> None:
    truth = truth_objects(PreparedDataset.open(tiny["data"]), "test")
    write_layers(tmp_path / "signs.gpkg", {"objects": objects_layer(
        truth.lat[:1], truth.lon[:1], np.ones(1), np.full(1, 2), np.ones(1), "sign")})
    res = cli("eval", "--haversine", tmp_path / "signs.gpkg", "--truth", tiny["data"])
    assert res.code == 1
    line = _one_line(res.stderr)
    assert "signs.gpkg" in line and "(sign)" in line and "(tree)" in line
    assert "--any-class" in line


def test_ignore_positions_count_neither_way(cli, tiny, tmp_path) -> None:
    x_lat, x_lon = _with_extras(tiny, tmp_path / "m.gpkg", [0.0, 20.0, 40.0])
    # Two of the three extras stand on unlabelled objects; the third is a false object. A
    # row marked labelled 1 is not a place to ignore.
    (tmp_path / "unlabelled.csv").write_text(
        "instance_id,lat,lon,labelled\n"
        f"-1,{x_lat[0]:.8f},{x_lon[0]:.8f},0\n-1,{x_lat[1]:.8f},{x_lon[1]:.8f},0\n"
        f"7,{x_lat[2]:.8f},{x_lon[2]:.8f},1\n")
    plain = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
                "--json", tmp_path / "plain.json")
    ignored = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
                  "--ignore", tmp_path / "unlabelled.csv", "--json", tmp_path / "ign.json")
    assert plain.code == 0 and ignored.code == 0, (plain.stderr, ignored.stderr)
    assert "2 unlabelled position(s)" in ignored.stdout
    a = json.loads((tmp_path / "plain.json").read_text())["haversine"]
    b = json.loads((tmp_path / "ign.json").read_text())["haversine"]
    by_a = {t["max_dist_m"]: t for t in a["thresholds"]}
    by_b = {t["max_dist_m"]: t for t in b["thresholds"]}
    assert by_a[4.0]["fp"] == 3 and by_b[4.0]["fp"] == 1
    assert by_a[4.0]["tp"] == by_b[4.0]["tp"] and by_a[4.0]["recall"] == by_b[4.0]["recall"]
    # The dataset's own counts are reported, not the ignored places.
    assert (b["n_true"], b["n_difficult"], b["ignored_positions"]) == \
        (a["n_true"], a["n_difficult"], 2)


def test_bad_ignore_files_exit_with_one_line(cli, tiny, tmp_path) -> None:
    _with_extras(tiny, tmp_path / "m.gpkg", [0.0])
    (tmp_path / "nolon.csv").write_text("lat\n34.1\n")
    (tmp_path / "text.csv").write_text("lat,lon\n34.1,east\n")
    (tmp_path / "far.csv").write_text("lat,lon\n134.1,-118.1\n")
    for name, message in (("nolon.csv", "missing: lon"), ("text.csv", "line 2"),
                          ("far.csv", "line 2")):
        res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
                  "--ignore", tmp_path / name)
        assert res.code == 1, (name, res.stderr)
        line = _one_line(res.stderr)
        assert message in line and name in line
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
              "--ignore", tmp_path / "nowhere.csv")
    assert res.code == 2 and "nowhere.csv" in _one_line(res.stderr)
    res = cli("eval", "--data", tiny["data"], "--ignore", tmp_path / "nolon.csv")
    assert res.code == 2 and "--ignore" in _one_line(res.stderr)


@pytest.mark.filterwarnings("ignore:'crs' was not provided")  # nocrs.gpkg is meant so
def test_bad_map_inputs_exit_1_with_one_line(cli, tiny, tmp_path) -> None:
    layer = objects_layer(np.array([34.1]), np.array([-118.1]), np.array([0.5]), np.array([2]),
                          np.array([1.0]))
    write_layers(tmp_path / "trees.gpkg", {"trees": layer})
    layer.drop(columns=["score"]).to_file(tmp_path / "noscore.gpkg", layer="objects",
                                          driver="GPKG", engine="pyogrio")
    gpd.GeoDataFrame({"score": [0.5]}, geometry=[shapely.Point(1, 2)]).to_file(
        tmp_path / "nocrs.gpkg", layer="objects", driver="GPKG", engine="pyogrio")
    cases = [("trees.gpkg", "no layer 'objects'"), ("noscore.gpkg", "no 'score' column"),
             ("nocrs.gpkg", "no coordinate reference system")]
    for name, message in cases:
        res = cli("eval", "--haversine", tmp_path / name, "--truth", tiny["data"])
        assert res.code == 1, (name, res.stderr)
        line = _one_line(res.stderr)
        assert message in line and name in line
    write_layers(tmp_path / "ok.gpkg", {"objects": layer})
    res = cli("eval", "--haversine", tmp_path / "ok.gpkg", "--truth", tiny["data"],
              "--split", "nosuch")
    assert res.code == 1 and "no images in split 'nosuch'" in _one_line(res.stderr)
    res = cli("eval", "--model", tiny["run"], "--data", tiny["data"], "--split", "nosuch")
    assert res.code == 1 and "no scenes in split 'nosuch'" in _one_line(res.stderr)
    # A detector-only run is scored on detection alone, with --baselines left out.
    res = cli("eval", "--model", tiny["det"], "--data", tiny["data"], "--baselines")
    assert res.code == 0 and "--baselines left out" in res.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "--haversine"),
        (["--model", "RUN"], "--data"),
        (["--haversine", "MAP"], "--truth"),
        (["--model", "RUN", "--data", "DATA", "--cluster", "single"], "--cluster"),
        (["--model", "RUN", "--data", "DATA", "--views", "0"], "--views"),
        (["--model", "RUN", "--data", "DATA", "--score-thr", "1.5"], "--score-thr"),
        (["--model", "RUN", "--data", "DATA", "--edge-thr", "1.0"], "--edge-thr"),
        (["--haversine", "MAP", "--truth", "DATA", "--edge-thr", "0.6"], "--edge-thr"),
        (["--haversine", "MAP", "--truth", "DATA", "--max-dist", "-1"], "--max-dist"),
        (["--haversine", "MAP", "--truth", "DATA", "--baselines"], "--baselines"),
        (["--model", "RUN", "--data", "DATA", "--any-class"], "--any-class"),
        (["--model", "nowhere/", "--data", "DATA"], "nowhere"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(cli, tiny, tmp_path, args, message) -> None:
    subst = {"RUN": tiny["run"], "DATA": tiny["data"], "MAP": tmp_path / "m.gpkg"}
    _shifted_map(tiny, tmp_path / "m.gpkg", 1.0)
    res = cli("eval", *[subst.get(a, a) for a in args])
    assert res.code == 2, res.stderr
    assert message in _one_line(res.stderr)


def test_existing_json_needs_overwrite(cli, tiny, tmp_path) -> None:
    _shifted_map(tiny, tmp_path / "m.gpkg", 1.0)
    (tmp_path / "e.json").write_text("mine")
    base = ["eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"], "--json",
            tmp_path / "e.json"]
    res = cli(*base)
    assert res.code == 2 and "--overwrite" in res.stderr
    assert (tmp_path / "e.json").read_text() == "mine"
    res = cli(*base, "--overwrite")
    assert res.code == 0 and "haversine" in json.loads((tmp_path / "e.json").read_text())


def test_shared_images_count_once_for_detection_map(tiny) -> None:
    from dataclasses import replace

    from geograph_cli.evaluation.scene import evaluate_model, load_eval_model

    dataset = PreparedDataset.open(tiny["data"])
    test_scenes = dataset.scenes_in("test")
    # Every test scene twice: scene-level figures double, image-level ones do not.
    doubled = replace(dataset, scenes=list(dataset.scenes) + test_scenes)
    ev = evaluate_model(load_eval_model(tiny["run"]), doubled, "test", views=3,
                        score_thr=0.0, geometry=True)
    n_images = len({i for s in test_scenes for i in s.image_ids[:3]})
    ours = ev.evaluators["ours"]
    assert len(ours.predictions) == n_images == len(ours.truths)
    assert ev.n_scenes == 2 * len(test_scenes) and ev.n_views == 2 * n_images
    assert len(ours.edges) == len(ev.evaluators["geometry"].edges)
    assert ev.evaluators["geometry"].predictions is ours.predictions


def _with_meta(path: Path, layer, split: str | None) -> None:  # noqa: ANN001
    options = json.dumps({"split": split, "score_thr": 0.3})
    write_layers(path, {"objects": layer}, overwrite=True,
                 tables={"meta": meta_table({"geograph_version": "0", "options": options})})


def test_map_split_reads_the_maps_own_split(tmp_path) -> None:
    layer = objects_layer(np.array([34.1]), np.array([-118.1]), np.ones(1), np.full(1, 2),
                          np.ones(1))
    _with_meta(tmp_path / "all.gpkg", layer, None)
    _with_meta(tmp_path / "val.gpkg", layer, "val")
    write_layers(tmp_path / "plain.gpkg", {"objects": layer})
    write_layers(tmp_path / "m.geojson", {"objects": layer})
    assert map_split(tmp_path / "all.gpkg") == "all"
    assert map_split(tmp_path / "val.gpkg") == "val"
    assert map_split(tmp_path / "plain.gpkg") is None  # no meta table: another tool's map
    assert map_split(tmp_path / "m.geojson") is None


def test_eval_scores_the_split_the_map_was_made_from(cli, tiny, tmp_path) -> None:
    # A map of the whole dataset must not be scored against the test split alone.
    _shifted_map(tiny, tmp_path / "m.gpkg", shift_m=0.0, drop=0)
    whole = gpd.read_file(tmp_path / "m.gpkg", layer="objects")
    _with_meta(tmp_path / "m.gpkg", whole, None)
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"])
    assert res.code == 0, res.stderr
    assert "vs split all" in res.stdout and "the one m.gpkg was made from" in res.stderr
    res = cli("eval", "--haversine", tmp_path / "m.gpkg", "--truth", tiny["data"],
              "--split", "test")
    assert res.code == 0 and "vs split test" in res.stdout
    # Without a meta table (another tool's map) the default stays the test split.
    write_layers(tmp_path / "plain.gpkg", {"objects": whole})
    res = cli("eval", "--haversine", tmp_path / "plain.gpkg", "--truth", tiny["data"])
    assert res.code == 0 and "vs split test" in res.stdout
