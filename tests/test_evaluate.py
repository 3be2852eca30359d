"""Evaluation engine: truth objects of a split, reading maps, map scores, scene scores."""

from __future__ import annotations

from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import shapely
from test_baselines import ORIGIN, street

from geograph_cli.data.index import PreparedDataset
from geograph_cli.data.records import AnnotationRecord, CameraRecord, SceneRecord
from geograph_cli.errors import DataError
from geograph_cli.evaluation.map import (
    PredictedObjects,
    TruthObjects,
    evaluate_map,
    read_map_objects,
    truth_objects,
    with_ignored,
)
from geograph_cli.evaluation.scene import SceneEvaluator, split_scenes
from geograph_cli.export import objects_layer, write_layers
from geograph_cli.geometry import LocalFrame

FRAME = LocalFrame(*ORIGIN)


def _latlon(east: float, north: float) -> tuple[float, float]:
    lat, lon = FRAME.to_geo(east, north)
    return float(lat), float(lon)


def _camera(image_id: str, split: str) -> CameraRecord:
    return CameraRecord(image_id=image_id, image_path=f"{image_id}.jpg", lat=ORIGIN[0],
                        lon=ORIGIN[1], heading_deg=0.0, camera={"kind": "equirectangular",
                                                                "width": 64, "height": 32},
                        height_m=3.0, split=split)


def _ann(image_id: str, inst: int, en: tuple[float, float] | None, difficult: bool = False
         ) -> AnnotationRecord:
    lat, lon = _latlon(*en) if en else (float("nan"), float("nan"))
    return AnnotationRecord(image_id=image_id, box=(0, 0, 4, 4), class_name="tree",
                            instance_id=inst, difficult=difficult, obj_lat=lat, obj_lon=lon)


def small_dataset(tmp_path: Path) -> PreparedDataset:
    cams = {i: _camera(i, s) for i, s in (("a", "test"), ("b", "test"), ("c", "train"))}
    anns = {
        "a": [_ann("a", 1, (0, 10)), _ann("a", 2, (10, 0), difficult=True),
              _ann("a", 3, (-10, 0), difficult=True), _ann("a", -1, (5, 5)),
              _ann("a", 4, None)],
        "b": [_ann("b", 1, (0, 10)), _ann("b", 3, (-10, 0), difficult=False)],
        "c": [_ann("c", 9, (50, 50))],
    }
    scenes = [SceneRecord("s1", ["a", "b"], "test"), SceneRecord("s2", ["c"], "train")]
    return PreparedDataset(tmp_path, cams, anns, scenes, ["tree"])


def test_truth_objects_unique_known_ids_of_the_split(tmp_path) -> None:
    truth = truth_objects(small_dataset(tmp_path), "test")
    # 1 (two views), 2 (difficult in its only view), 3 (difficult in one view of two);
    # not -1 (no instance), 4 (no position) or 9 (train split).
    assert truth.instance_id.tolist() == [1, 2, 3]
    assert truth.difficult.tolist() == [False, True, False]
    assert np.allclose([truth.lat[0], truth.lon[0]], _latlon(0, 10))
    assert len(truth_objects(small_dataset(tmp_path), None)) == 4


def test_truth_objects_of_an_empty_split_is_a_data_error(tmp_path) -> None:
    with pytest.raises(DataError, match="no images in split 'val'"):
        truth_objects(small_dataset(tmp_path), "val")
    with pytest.raises(DataError, match="no scenes in split 'val'"):
        split_scenes(small_dataset(tmp_path), "val")


def _truth(points: list[tuple[float, float]], difficult: list[bool] | None = None
           ) -> TruthObjects:
    lat, lon = (np.array(v) for v in zip(*[_latlon(*p) for p in points], strict=True))
    return TruthObjects(lat, lon, np.array(difficult or [False] * len(points)),
                        np.arange(len(points)), ["tree"] * len(points))


def _pred(points: list[tuple[float, float]], scores: list[float]) -> PredictedObjects:
    if not points:
        return PredictedObjects(np.zeros(0), np.zeros(0), np.zeros(0), Path("p.gpkg"))
    lat, lon = (np.array(v) for v in zip(*[_latlon(*p) for p in points], strict=True))
    return PredictedObjects(lat, lon, np.array(scores, float), Path("p.gpkg"))


def test_map_scores_at_each_threshold_known_answer() -> None:
    truth = _truth([(0, 0), (100, 0), (200, 0)])
    pred = _pred([(1, 0), (103, 0), (206, 0), (500, 0)], [0.9, 0.8, 0.7, 0.6])
    ev = evaluate_map(pred, truth)
    by = {t.max_dist_m: t for t in ev.metrics.thresholds}
    assert (by[2.0].n_tp, by[2.0].n_fp, by[2.0].n_fn) == (1, 3, 2)
    assert (by[4.0].n_tp, by[4.0].n_fp, by[4.0].n_fn) == (2, 2, 1)
    assert (by[8.0].n_tp, by[8.0].n_fp, by[8.0].n_fn) == (3, 1, 0)
    assert by[8.0].precision == pytest.approx(0.75) and by[8.0].recall == pytest.approx(1.0)
    # Geo error over the matches within 4 m: 1 m and 3 m.
    assert ev.metrics.error.n == 2
    assert ev.metrics.error.mean_m == pytest.approx(2.0, abs=0.01)
    assert set(ev.curves) == {2.0, 4.0, 8.0}
    assert ev.curves[8.0].recall[-1] == pytest.approx(1.0)


def test_tied_scores_keep_input_order_and_one_prediction_per_object() -> None:
    truth = _truth([(0, 0)])
    pred = _pred([(3, 0), (1, 0)], [0.5, 0.5])
    ev = evaluate_map(pred, truth)
    # Equal scores: the first listed prediction takes the object even though it is farther.
    assert ev.matching.pred_true.tolist() == [0, -1]
    assert ev.metrics.at(4.0).n_tp == 1 and ev.metrics.at(4.0).n_fp == 1
    assert ev.metrics.error.mean_m == pytest.approx(3.0, abs=0.01)


def test_difficult_objects_are_ignored() -> None:
    truth = _truth([(0, 0), (50, 0)], difficult=[False, True])
    pred = _pred([(0.5, 0), (50.5, 0)], [0.9, 0.8])
    t = evaluate_map(pred, truth).metrics.at(4.0)
    assert (t.n_tp, t.n_fp, t.n_fn, t.precision, t.recall) == (1, 0, 0, 1.0, 1.0)


def test_empty_prediction_scores_zero_recall() -> None:
    ev = evaluate_map(_pred([], []), _truth([(0, 0), (9, 9)]))
    t = ev.metrics.at(4.0)
    assert (t.n_tp, t.n_fp, t.n_fn, t.recall, t.precision) == (0, 0, 2, 0.0, 0.0)
    assert ev.metrics.error.n == 0 and np.isnan(ev.metrics.error.mean_m)


def _classed(truth: TruthObjects, names: list[str]) -> TruthObjects:
    return TruthObjects(truth.lat, truth.lon, truth.difficult, truth.instance_id, names)


def test_a_map_with_classes_is_matched_within_each_class() -> None:
    truth = _classed(_truth([(0, 0), (30, 0), (60, 0)]), ["tree", "tree", "pole"])
    # A pole 1 m from tree 0, a tree 1 m from tree 1, a pole 1 m from the pole.
    pred = _pred([(1, 0), (31, 0), (61, 0)], [0.9, 0.8, 0.7])
    pred = PredictedObjects(pred.lat, pred.lon, pred.score, pred.path, ["pole", "tree", "pole"])
    ev = evaluate_map(pred, truth)
    assert ev.by_class
    t = ev.metrics.at(4.0)
    assert (t.n_tp, t.n_fp, t.n_fn) == (2, 1, 1)
    assert set(ev.per_class) == {"pole", "tree"}
    pole, tree = ev.per_class["pole"], ev.per_class["tree"]
    assert (pole.n_pred, pole.n_true, pole.at(4.0).n_tp, pole.at(4.0).n_fp) == (2, 1, 1, 1)
    assert (tree.n_pred, tree.n_true, tree.at(4.0).n_tp, tree.at(4.0).n_fn) == (1, 2, 1, 1)
    # Regardless of class every prediction takes the object 1 m away.
    blind = evaluate_map(pred, truth, any_class=True)
    assert not blind.by_class and not blind.per_class
    assert blind.metrics.at(4.0).n_tp == 3


def test_an_ignored_place_takes_a_prediction_of_any_class() -> None:
    truth = with_ignored(_classed(_truth([(0, 0)]), ["tree"]), *_latlon_arrays([(20, 0)]))
    pred = _pred([(0.5, 0), (20.5, 0)], [0.9, 0.8])
    pred = PredictedObjects(pred.lat, pred.lon, pred.score, pred.path, ["tree", "pole"])
    ev = evaluate_map(pred, truth)
    t = ev.metrics.at(4.0)
    assert (t.n_tp, t.n_fp, t.n_fn) == (1, 0, 0)
    assert ev.metrics.n_true == 1 and ev.metrics.n_difficult == 0
    # The map's pole class the truth lacks: its figures say it matched nothing.
    assert ev.per_class["pole"].n_true == 0 and ev.per_class["pole"].at(4.0).n_fp == 0


def test_map_classes_sharing_none_of_the_truths_is_a_data_error() -> None:
    truth = _truth([(0, 0)])
    pred = _pred([(0.5, 0)], [0.9])
    pred = PredictedObjects(pred.lat, pred.lon, pred.score, pred.path, ["trees"])
    with pytest.raises(DataError, match=r"map's classes \(trees\) share none of the "
                                        r"truth's \(tree\).*--any-class"):
        evaluate_map(pred, truth)
    assert evaluate_map(pred, truth, any_class=True).metrics.at(4.0).n_tp == 1


def _latlon_arrays(points: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    lat, lon = zip(*[_latlon(*p) for p in points], strict=True)
    return np.array(lat), np.array(lon)


# --- reading map files ----------------------------------------------------------------------


def _objects(n: int = 3) -> gpd.GeoDataFrame:
    lat, lon = (np.array(v) for v in zip(*[_latlon(10 * k, 0) for k in range(n)], strict=True))
    return objects_layer(lat, lon, np.linspace(0.9, 0.5, n), np.full(n, 2), np.ones(n))


def test_reads_gpkg_and_geojson_and_reprojects(tmp_path) -> None:
    layer = _objects()
    write_layers(tmp_path / "m.gpkg", {"objects": layer})
    write_layers(tmp_path / "m.geojson", {"objects": layer})
    web = layer.to_crs("EPSG:3857")
    write_layers(tmp_path / "w.gpkg", {"objects": web})  # written back in 4326 by export
    web.to_file(tmp_path / "raw3857.gpkg", layer="objects", driver="GPKG", engine="pyogrio")
    for name in ("m.gpkg", "m.geojson", "w.gpkg", "raw3857.gpkg"):
        got = read_map_objects(tmp_path / name)
        assert np.allclose(got.lat, layer.geometry.y, atol=1e-9), name
        assert np.allclose(got.lon, layer.geometry.x, atol=1e-9), name
        assert np.allclose(got.score, layer["score"]), name
        assert got.class_name == ["object"] * 3, name


@pytest.mark.filterwarnings("ignore:'crs' was not provided")
def test_bad_map_files_are_one_line_data_errors(tmp_path) -> None:
    layer = _objects()
    write_layers(tmp_path / "other.gpkg", {"trees": layer})
    with pytest.raises(DataError, match="no layer 'objects'.*trees"):
        read_map_objects(tmp_path / "other.gpkg")
    layer.drop(columns=["score"]).to_file(tmp_path / "noscore.gpkg", layer="objects",
                                          driver="GPKG", engine="pyogrio")
    with pytest.raises(DataError, match="no 'score' column"):
        read_map_objects(tmp_path / "noscore.gpkg")
    gpd.GeoDataFrame({"score": [0.5]}, geometry=[shapely.Point(1, 2)]).to_file(
        tmp_path / "nocrs.gpkg", layer="objects", driver="GPKG", engine="pyogrio")
    with pytest.raises(DataError, match="no coordinate reference system"):
        read_map_objects(tmp_path / "nocrs.gpkg")
    gpd.GeoDataFrame({"score": [0.5]}, geometry=[shapely.LineString([(0, 0), (1, 1)])],
                     crs="EPSG:4326").to_file(tmp_path / "lines.gpkg", layer="objects",
                                              driver="GPKG", engine="pyogrio")
    with pytest.raises(DataError, match="LineString geometry, not points"):
        read_map_objects(tmp_path / "lines.gpkg")
    (tmp_path / "junk.gpkg").write_text("not a geopackage")
    with pytest.raises(DataError, match="not a readable map"):
        read_map_objects(tmp_path / "junk.gpkg")
    with pytest.raises(DataError, match="not found") as info:
        read_map_objects(tmp_path / "absent.gpkg")
    assert "absent.gpkg" in str(info.value) and "\n" not in str(info.value)


# --- scene evaluation -----------------------------------------------------------------------


def _evaluate_scene(edge_scores: np.ndarray, object_id: np.ndarray,
                    shift_m: float = 0.0) -> tuple[SceneEvaluator, np.ndarray]:
    batch, view, boxes, ids, truth = street()
    ev = SceneEvaluator(1, ["tree"])
    scores = np.linspace(0.9, 0.5, len(ids))
    ev.add_detections(batch, [0, 1, 2], view, boxes, scores, np.zeros(len(ids), int))
    k = int(object_id.max()) + 1
    obj_truth = [truth[int(ids[object_id == j][0])] for j in range(k)]
    lat = np.array([t[0] for t in obj_truth])
    lon = np.array([t[1] for t in obj_truth])
    lat = lat + shift_m / 111_195.0  # about shift_m metres north
    ev.add_association(batch, 0, [0, 1, 2], view, boxes, scores, edge_scores, object_id, lat,
                       lon)
    return ev, ids


def test_perfect_association_scores_one_and_the_geo_error_is_the_shift() -> None:
    _, _, _, ids, _ = street()
    same = (ids[:, None] == ids[None, :]).astype(float)
    _, object_id = np.unique(ids, return_inverse=True)
    ev, _ = _evaluate_scene(same, object_id, shift_m=2.0)
    s = ev.summary()
    assert s["det_map"] == pytest.approx(1.0)
    assert s["reid_map"] == pytest.approx(1.0)
    assert s["edge_f1"] == pytest.approx(1.0)
    assert s["cluster_f1"] == pytest.approx(1.0) and s["objects_per_true"] == 1.0
    # Three objects (one seen in a single view), each 2 m off.
    assert s["geo_matched"] == 3
    assert s["geo_mae_m"] == pytest.approx(2.0, abs=0.02)
    assert len(ev.geo_pairs) == 3
    precision, recall = ev.edge_curve()
    assert precision[-1] <= 1.0 and recall[-1] == pytest.approx(1.0)


def test_one_wrong_edge_contaminates_both_objects() -> None:
    _, _, _, ids, _ = street()
    same = (ids[:, None] == ids[None, :]).astype(float)
    a, b = np.flatnonzero(ids == 1)[0], np.flatnonzero(ids == 2)[-1]
    scores = same.copy()
    scores[a, b] = scores[b, a] = 0.9
    _, object_id = np.unique(ids, return_inverse=True)
    ev, _ = _evaluate_scene(scores, object_id)
    s = ev.summary()
    assert s["reid_map"] < 1.0
    # Edge P/R/F1 has no contamination rule: one false edge among the predicted ones.
    assert s["edge_recall"] == pytest.approx(1.0)
    assert s["edge_precision"] < 1.0


def test_clustering_scores_split_and_merged_objects() -> None:
    _, _, _, ids, _ = street()
    same = (ids[:, None] == ids[None, :]).astype(float)
    singletons = np.arange(len(ids))
    s = _evaluate_scene(same, singletons)[0].summary()
    # Every detection its own object: no cross-view pair grouped, recall 0.
    assert s["cluster_recall"] == 0.0 and s["cluster_f1"] == 0.0
    assert s["objects_per_true"] == pytest.approx(len(ids) / len(np.unique(ids)))
    one_object = np.zeros(len(ids), dtype=int)
    s = _evaluate_scene(same, one_object)[0].summary()
    # Everything merged: every same-object pair grouped, but so is every other pair.
    assert s["cluster_recall"] == pytest.approx(1.0) and s["cluster_precision"] < 1.0
    assert s["objects_per_true"] == pytest.approx(1.0 / len(np.unique(ids)))
    # The edge scores are the same in all three runs: edge metrics do not see clustering.
    assert s["edge_f1"] == pytest.approx(1.0)


def test_an_object_without_a_class_is_a_data_error_unless_any_class() -> None:
    truth = _truth([(0, 0), (30, 0)])
    pred = _pred([(0.5, 0), (30.5, 0)], [0.9, 0.8])
    pred = PredictedObjects(pred.lat, pred.lon, pred.score, pred.path, ["tree", None])
    with pytest.raises(DataError, match=r"1 object\(s\) have an empty 'class'.*--any-class"):
        evaluate_map(pred, truth)
    assert evaluate_map(pred, truth, any_class=True).metrics.at(4.0).n_tp == 2


def test_empty_class_cells_read_as_none(tmp_path) -> None:
    layer = _objects(3)
    layer["class"] = ["tree", None, " "]
    write_layers(tmp_path / "m.geojson", {"objects": layer})
    assert read_map_objects(tmp_path / "m.geojson").class_name == ["tree", None, None]
