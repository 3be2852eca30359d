"""Window association in rounds: later rounds score geometry on the refined cameras and
reuse the GNN's window scores (mapping.run.associate_in_rounds, CachedEdgeScorer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from map_fixtures import TruthRun, synth_data

from geograph_cli.mapping import run as map_run_module
from geograph_cli.mapping.associate import CachedEdgeScorer, GeometryEdgeScorer
from geograph_cli.mapping.options import (
    DEFAULT_ASSOCIATION_ROUNDS,
    WINDOW_EDGE_THRESHOLD,
    MapOptions,
)
from geograph_cli.mapping.store import PartialStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return synth_data(tmp_path_factory.mktemp("rounds"), cameras=10, width=256, height=128,
                      seed=5)


def test_rounds_and_threshold_defaults() -> None:
    assert MapOptions().rounds() == DEFAULT_ASSOCIATION_ROUNDS == 2
    assert MapOptions(association_rounds=3).rounds() == 3
    # Nothing for a later round to rescore: scenes, no refinement, GNN edges alone.
    assert MapOptions(association="scenes").rounds() == 1
    assert MapOptions(refine=False).rounds() == 1
    assert MapOptions(edges="gnn").rounds() == 1
    assert MapOptions().for_model().edge_thr == WINDOW_EDGE_THRESHOLD
    assert MapOptions(association="scenes").for_model().edge_thr == 0.5  # the model's
    assert MapOptions(edge_thr=0.7).for_model().edge_thr == 0.7


def test_cached_scorer_asks_once_per_window_and_keeps_the_answers() -> None:
    image = np.array([0, 0, 1, 1, 2])
    calls = []

    def scorer(scenes: list[np.ndarray]) -> list[np.ndarray]:
        calls.append([d.tolist() for d in scenes])
        return [np.full((len(d), len(d)), 0.6) + 0.01 * np.arange(len(d)) for d in scenes]

    cached = CachedEdgeScorer(scorer, image, floor=0.605)
    first = cached([np.array([0, 2, 4]), np.array([1, 3])])
    again = cached([np.array([1, 3]), np.array([0, 2, 4]), np.array([0, 1])])
    assert calls == [[[0, 2, 4], [1, 3]], [[0, 1]]] and cached.calls == 3
    np.testing.assert_array_equal(again[1], first[0])
    np.testing.assert_array_equal(again[0], first[1])
    # Kept: pairs in different images at or above the floor; the rest come back as 0.
    expected = np.array([[0.0, 0.61, 0.62], [0.6, 0.0, 0.62], [0.6, 0.61, 0.0]])
    expected[expected < 0.605] = 0.0
    np.testing.assert_allclose(first[0], expected, atol=1e-6)
    assert not again[2].any()  # detections 0 and 1 share image 0


def _geometry_spy(monkeypatch: pytest.MonkeyPatch) -> list[GeometryEdgeScorer]:
    made: list[GeometryEdgeScorer] = []

    def spy(*args, **kwargs) -> GeometryEdgeScorer:  # noqa: ANN002, ANN003
        made.append(GeometryEdgeScorer(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(map_run_module, "GeometryEdgeScorer", spy)
    return made


def test_second_round_scores_geometry_on_refined_cameras(street, tmp_path,
                                                          monkeypatch) -> None:
    made = _geometry_spy(monkeypatch)
    run = TruthRun(street)
    two = run.run(tmp_path / "two", edges="mean", association_rounds=2)
    calls_two = run.scorer_calls
    assert len(made) == 2
    first, second = made
    # Round 2 sees each detection's camera where round 1's refinement put it ...
    moved = np.linalg.norm(second.pos - first.pos, axis=1)
    assert moved.max() > 0.05 and np.all(moved < 4 * 4 * 2.0)
    assert not np.allclose(second.range, 0.0)
    # ... and the GNN was asked about each window once over both rounds.
    run.scorer_calls = 0
    one = run.run(tmp_path / "one", edges="mean", association_rounds=1)
    assert run.scorer_calls == calls_two
    assert len(two.fused.east) > 0 and len(one.fused.east) > 0


def test_interrupted_last_round_resumes_to_the_same_map(street, tmp_path,
                                                        monkeypatch) -> None:
    tiles = {"tile_size_m": 30.0, "tile_margin_m": 60.0, "window_radius_m": 20.0,
             "edges": "mean", "association_rounds": 2}
    whole = TruthRun(street).run(tmp_path / "whole", **tiles)

    real = PartialStore.save_scenes
    saved = {"n": 0}

    def die_after_one(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if saved["n"] >= 1:
            raise KeyboardInterrupt("injected interruption")
        saved["n"] += 1
        return real(self, *args, **kwargs)

    monkeypatch.setattr(PartialStore, "save_scenes", die_after_one)
    with pytest.raises(KeyboardInterrupt):
        TruthRun(street).run(tmp_path / "part", **tiles)
    monkeypatch.setattr(PartialStore, "save_scenes", real)
    assert len(PartialStore(tmp_path / "part").load_scene_groups()) == 1  # a last-round tile
    resumed = TruthRun(street).run(tmp_path / "part", resume=True, **tiles)
    np.testing.assert_array_equal(resumed.labels, whole.labels)
    np.testing.assert_allclose(resumed.fused.east, whole.fused.east)
    np.testing.assert_allclose(resumed.fused.north, whole.fused.north)


def test_rounds_of_a_tiled_map_refine_in_tiles(street, tmp_path, monkeypatch) -> None:
    real = map_run_module.refine_stage
    tiled_args = []

    def spy(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        tiled_args.append(args[8] if len(args) > 8 else kwargs.get("tiled"))
        return real(*args, **kwargs)

    monkeypatch.setattr(map_run_module, "refine_stage", spy)
    TruthRun(street).run(tmp_path / "t", edges="mean", association_rounds=2,
                         tile_size_m=30.0, tile_margin_m=60.0, window_radius_m=20.0)
    # Between the rounds and at the end: each time with the map's tiles.
    assert len(tiled_args) == 2
    assert all(t is not None and len(t[0]) > 1 for t in tiled_args)
