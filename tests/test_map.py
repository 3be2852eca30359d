"""geograph map at the engine level: city-scale merge on a synthetic street with a truth
detector and an oracle GNN, and the cached-feature path against the model's own inference."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from map_fixtures import TruthRun, synth_data, tiny_model

from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame, haversine_m
from geograph_cli.mapping.associate import ModelEdgeScorer, associate_scene, scene_detections
from geograph_cli.mapping.detect import (
    BatchDetector,
    DetectionTable,
    MapImages,
    detect_images,
    read_model_input,
)
from geograph_cli.mapping.evidence import MIN_SCORE_SHARE, class_score_cuts, score_cut
from geograph_cli.mapping.localize import localise_detections
from geograph_cli.mapping.run import map_frame

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_data(tmp_path_factory.mktemp("street"), cameras=16, width=512, height=256,
                      seed=5)


def test_overlapping_scenes_merge_into_one_object_per_true_tree(street, tmp_path) -> None:
    run = TruthRun(street, views=4)
    # The scenes overlap: most images are in several of them.
    appearances = np.bincount(np.concatenate(run.scenes))
    assert appearances.max() >= 3 and len(run.scenes) > 1
    result = run.run(tmp_path / "partial", association="scenes", min_views=1, refine=False)

    seen = np.unique(run.instance)
    assert len(result.fused.east) == len(seen)
    for k in range(len(result.fused.east)):
        assert len(np.unique(run.instance[result.labels == k])) == 1
    # Each scene found each of its trees once, so without the merge there would be
    # duplicates: the scene objects outnumber the map objects.
    per_scene = scene_detections(run.scenes, run.table.image)
    scene_objects = sum(len(np.unique(run.instance[d])) for d in per_scene)
    assert scene_objects > 2 * len(seen)

    lat, lon = result.frame.to_geo(result.fused.east, result.fused.north)
    errors = np.array([haversine_m(lat[k], lon[k],
                                   *run.truth[run.instance[result.labels == k][0]])
                       for k in range(len(lat))])
    assert np.median(errors) < 0.5
    assert errors.max() < 3.0
    well_seen = result.fused.n_views >= 4
    assert well_seen.sum() >= len(seen) // 2 and errors[well_seen].max() < 1.5
    # The stated uncertainty covers the error for nearly all objects.
    assert np.mean(errors <= 2.5 * result.fused.uncertainty_m) >= 0.9
    assert result.stats.objects == len(seen) and result.stats.scenes == len(run.scenes)


@pytest.mark.parametrize("min_views", [1, 2])
def test_window_association_maps_each_true_tree_once(street, tmp_path, min_views) -> None:
    run = TruthRun(street, views=4)
    result = run.run(tmp_path / "partial", min_views=min_views, refine=False)
    views = {i: len(np.unique(run.table.image[run.instance == i]))
             for i in np.unique(run.instance)}
    expected = [i for i, v in views.items() if v >= min_views]
    assert min(views.values()) == 1  # the street has trees seen once: min_views matters
    assert len(result.fused.east) == len(expected)
    for k in range(len(result.fused.east)):
        members = run.instance[result.labels == k]
        assert len(np.unique(members)) == 1
        assert len(members) == np.sum(run.instance == members[0])
    assert np.all(result.labels[np.isin(run.instance, expected)] >= 0)
    assert result.fused.expected_views is not None
    assert np.all(result.fused.expected_views >= result.fused.n_views)
    assert np.all(result.fused.score <= result.fused.detection_score + 1e-12)


def test_score_cut_drops_exactly_the_objects_under_a_share_of_the_median(street,
                                                                          tmp_path) -> None:
    run = TruthRun(street, views=4)
    spread = np.random.default_rng(0).uniform(0.1, 1.0, len(run.table.score))
    run.table = replace(run.table, score=spread.astype(np.float32))
    everything = run.run(tmp_path / "all", min_views=1, min_score=0.0, refine=False)
    scores = everything.fused.score
    assert everything.stats.low_score_dropped == 0 and everything.stats.score_cut == {"tree": 0.0}
    cut = MIN_SCORE_SHARE * float(np.median(scores))
    assert (scores < cut).any()  # the street has objects under the cut: it matters
    auto = run.run(tmp_path / "auto", min_views=1, refine=False)
    assert auto.stats.score_cut == {"tree": pytest.approx(cut)}
    assert auto.stats.low_score_dropped == int((scores < cut).sum())
    kept = everything.fused.take(scores >= cut)
    assert np.allclose(np.sort(auto.fused.east), np.sort(kept.east))
    assert np.all(auto.fused.score >= cut)
    # A fixed cut is taken as given.
    fixed = run.run(tmp_path / "fixed", min_views=1, min_score=0.5, refine=False)
    assert len(fixed.fused.east) == int((scores >= 0.5).sum())


def test_auto_score_cut_follows_the_detectors_score_level(street, tmp_path) -> None:
    # A detector whose scores all run at half the level drops the same objects.
    run = TruthRun(street, views=4)
    spread = np.random.default_rng(1).uniform(0.1, 1.0, len(run.table.score))
    run.table = replace(run.table, score=spread.astype(np.float32))
    full = run.run(tmp_path / "full", min_views=1, refine=False)
    assert full.stats.low_score_dropped > 0
    run.table = replace(run.table, score=run.table.score * 0.5)
    half = run.run(tmp_path / "half", min_views=1, refine=False)
    assert half.stats.score_cut["tree"] == pytest.approx(0.5 * full.stats.score_cut["tree"])
    assert np.allclose(np.sort(half.fused.east), np.sort(full.fused.east))


def test_score_cut_of_no_object_is_zero() -> None:
    assert score_cut(np.zeros(0), None) == 0.0
    assert score_cut(np.array([0.2, 0.8, 0.9]), None, share=0.5) == pytest.approx(0.4)
    assert score_cut(np.array([0.2, 0.8]), 0.3) == 0.3


def test_each_class_is_cut_against_its_own_median() -> None:
    # Signs the detector scores lower than trees are not cut against the trees' level.
    score = np.array([0.9, 0.8, 0.95, 0.4, 0.3, 0.35])
    cls = np.array([0, 0, 0, 1, 1, 1])
    cuts = class_score_cuts(score, cls, None, share=0.5)
    assert cuts == {0: pytest.approx(0.45), 1: pytest.approx(0.175)}
    assert class_score_cuts(score, cls, 0.3) == {0: 0.3, 1: 0.3}


def test_associate_scene_never_joins_two_detections_of_one_image() -> None:
    dets = np.array([3, 4, 5])
    det_image = np.array([0, 0, 0, 7, 7, 8])
    scores = np.ones((3, 3))
    groups, group_score = associate_scene(scores, dets, det_image, np.linspace(0, 1, 6),
                                          "cannot_link", 0.5)
    for g in groups:
        assert len(np.unique(det_image[g])) == len(g)
    assert sorted(np.concatenate(groups).tolist()) == [3, 4, 5]
    assert len(group_score) == len(groups)
    assert associate_scene(np.zeros((0, 0)), np.zeros(0, int), det_image, np.zeros(6),
                           "cc", 0.5) == ([], pytest.approx(np.zeros(0)))


def test_scene_detections_lists_each_scene_images_detections() -> None:
    det_image = np.array([2, 0, 2, 1])
    per_scene = scene_detections([[0, 2], [1], [3]], det_image)
    assert per_scene[0].tolist() == [1, 0, 2]
    assert per_scene[1].tolist() == [3]
    assert per_scene[2].tolist() == []


def test_cached_features_reproduce_the_models_own_scene_inference(street) -> None:
    """Stage A + B on cached float16 features give the edge scores and positions that
    infer_scenes computes from the whole detector output."""
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.model.geograph import infer_scenes
    from geograph_cli.training.samples import AugmentConfig, SceneDataset, collate_scenes

    data = PreparedDataset.open(street)
    scene = data.scenes[0]
    model = tiny_model(image_hw=(128, 256))
    dataset = SceneDataset([scene], data.cameras, data.annotations, data.image_path,
                           data.classes, (128, 256), AugmentConfig.off())
    batch = collate_scenes([dataset[0]])
    thr = 0.005  # random weights score about 0.01 everywhere: keep some detections
    reference = infer_scenes(model, batch, score_thr=thr)[0]
    assert len(reference.scores) > 10

    cams = [data.cameras[i] for i in scene.image_ids]
    images = MapImages.from_records(cams, [data.image_path(i) for i in scene.image_ids],
                                    (128, 256))
    detector = BatchDetector(model, thr, 0.5)
    chunks = list(detect_images(detector, images, list(range(len(cams))), 2, 0, 100))
    table = DetectionTable.concat([c.table for c in chunks], 16)
    assert len(table) == len(reference.scores)
    np.testing.assert_allclose(table.boxes_model, reference.boxes, atol=0.05)
    frame = map_frame(images)
    probs = ModelEdgeScorer(model, images, table, frame)([np.arange(len(table))])[0]
    np.testing.assert_allclose(probs, reference.edge_scores, atol=5e-3)

    places = localise_detections(model, images, table, frame)
    ref_frame = LocalFrame(*batch.scene_origin[0].tolist())
    lat_ref, lon_ref = ref_frame.to_geo(reference.east, reference.north)
    lat, lon = frame.to_geo(places.pos[:, 0], places.pos[:, 1])
    assert haversine_m(lat, lon, lat_ref, lon_ref).max() < 0.05
    # Original-image boxes are the model-input boxes scaled to the file's pixel size.
    sx = cams[0].width / 256
    np.testing.assert_allclose(table.boxes_image[:, 2], table.boxes_model[:, 2] * sx, rtol=1e-5)


def test_read_model_input_refuses_truncated_and_unreadable_images(street, tmp_path) -> None:
    from geograph_cli.data.index import PreparedDataset

    data = PreparedDataset.open(street)
    source = data.image_path(next(iter(data.cameras)))
    tensor, width, height = read_model_input(source, (128, 256))
    assert tensor.shape == (3, 128, 256) and (width, height) == (512, 256)
    # Cut deep, OpenCV gives up; cut near the end, it would return a grey-filled picture.
    for keep in (source.stat().st_size // 2, source.stat().st_size - 300):
        cut = tmp_path / f"cut{keep}.jpg"
        cut.write_bytes(source.read_bytes()[:keep])
        with pytest.raises(DataError, match="truncated|not a readable") as info:
            read_model_input(cut, (128, 256))
        assert str(cut) in str(info.value)
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"not a picture")
    with pytest.raises(DataError, match="junk.jpg"):
        read_model_input(junk, (128, 256))


@pytest.fixture(scope="module")
def noisy_street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_data(tmp_path_factory.mktemp("noisy"), cameras=16, width=512, height=256,
                      seed=5, gps_noise=2.0, heading_noise=2.0)


def _object_errors(result, run) -> np.ndarray:  # noqa: ANN001
    lat, lon = result.frame.to_geo(result.fused.east, result.fused.north)
    return np.array([haversine_m(lat[k], lon[k],
                                 *run.truth[np.bincount(run.instance[result.labels == k]
                                                        ).argmax()])
                     for k in range(len(np.atleast_1d(lat)))])


def test_refinement_moves_noisy_cameras_and_places_trees_closer(noisy_street, tmp_path):
    run = TruthRun(noisy_street, views=4)
    plain = run.run(tmp_path / "a", refine=False)
    refined = run.run(tmp_path / "b", refine=True)
    assert refined.camera_shift_m is not None and plain.camera_shift_m is None
    # The cameras moved (GPS noise 2 m): the mean shift is a sizeable part of the noise.
    assert 0.3 < refined.stats.camera_shift_m < 6.0
    before, after = _object_errors(plain, run), _object_errors(refined, run)
    assert len(after) >= len(before) - 2
    assert np.mean(after) < np.mean(before)


def test_nested_duplicates_drop_a_box_inside_a_stronger_box_of_its_class_and_image() -> None:
    from geograph_cli.mapping.detect import nested_duplicates

    boxes = np.array([[0, 0, 100, 200],    # a tree
                      [30, 120, 60, 200],  # its trunk, inside it, weaker: dropped
                      [150, 0, 250, 200],  # another tree
                      [30, 120, 60, 200],  # the trunk box again, other class: kept
                      [30, 120, 60, 200],  # and in another image: kept
                      [80, 0, 180, 200]],  # overlaps both trees by 20 %: kept
                     dtype=np.float32)
    table = DetectionTable(np.array([0, 0, 0, 0, 1, 0]), boxes, boxes.copy(),
                           np.array([0.9, 0.5, 0.8, 0.4, 0.4, 0.3], np.float32),
                           np.array([0, 0, 0, 1, 0, 0]), np.zeros((6, 4), np.float16))
    assert nested_duplicates(table, 0.7).tolist() == [True, False, True, True, True, True]
    assert nested_duplicates(table, 1.0).all()
    # A stronger box inside a weaker one removes the weaker (the kept box is the stronger).
    table.score[:] = [0.5, 0.9, 0.8, 0.4, 0.4, 0.3]
    assert nested_duplicates(table, 0.7).tolist() == [False, True, True, True, True, True]


@pytest.mark.parametrize("association", ["windows", "scenes"])
def test_windows_and_scenes_are_capped_at_max_nodes(street, tmp_path, association) -> None:
    run = TruthRun(street, views=4)
    sizes: list[int] = []
    oracle = run.scorer_for

    def recording(table, frame):  # noqa: ANN001, ANN202
        score = oracle(table, frame)

        def wrapped(scenes):  # noqa: ANN001, ANN202
            sizes.extend(len(s) for s in scenes)
            return score(scenes)
        return wrapped

    run.scorer_for = recording  # type: ignore[method-assign]
    result = run.run(tmp_path / "p", association=association, max_nodes=30, refine=False)
    assert sizes and max(sizes) <= 30
    assert result.stats.capped > 0  # the street's windows / scenes hold more than 30 boxes


def test_a_failed_adjustment_keeps_the_gps_poses_and_says_so(noisy_street, tmp_path,
                                                              monkeypatch) -> None:
    import geograph_cli.mapping.refine as refine_module

    def fail(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise np.linalg.LinAlgError("reduced camera matrix is not positive definite")

    monkeypatch.setattr(refine_module, "refine_cameras", fail)
    run = TruthRun(noisy_street, views=4)
    plain = run.run(tmp_path / "a", refine=False)
    from map_fixtures import FEATURES

    from geograph_cli.mapping.options import MapOptions
    from geograph_cli.mapping.run import run_map
    from geograph_cli.mapping.store import PartialStore

    messages: list[str] = []
    store = PartialStore(tmp_path / "b")
    store.open({"test": 1}, False)
    result = run_map(run.images, run.scenes, ["tree"], run.detect, run.scorer_for,
                     run.localise, store, MapOptions(nested_overlap=1.0, edges="gnn"), FEATURES,
                     issue=messages.append)
    assert any("refine:" in m and "GPS poses" in m for m in messages)
    assert result.camera_shift_m is not None and not result.camera_shift_m.any()
    np.testing.assert_allclose(result.fused.east, plain.fused.east)


def test_a_tree_association_split_in_two_is_joined_again(street, tmp_path) -> None:
    run = TruthRun(street, views=4)
    ids, views = np.unique(run.instance, return_counts=True)
    tree = int(ids[np.argmax(views)])
    rows = np.flatnonzero(run.instance == tree)
    assert len(rows) >= 4
    # The oracle scorer now sees the tree's later views as another object.
    run.instance = run.instance.copy()
    run.instance[rows[len(rows) // 2:]] = run.instance.max() + 1
    split = run.run(tmp_path / "split", min_views=1, min_score=0.0, join_radius_m=0.0)
    joined = run.run(tmp_path / "joined", min_views=1, min_score=0.0)
    assert len(split.fused.east) == len(ids) + 1
    assert len(joined.fused.east) == len(ids)
    assert joined.stats.joined_objects == 1 and joined.stats.join_released == 0
    owner = joined.labels[rows]
    assert np.all(owner == owner[0]) and owner[0] >= 0
    assert joined.fused.n_views[owner[0]] == len(rows)
