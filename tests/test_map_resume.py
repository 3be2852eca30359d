"""An interrupted map run resumes from its partial results and gives the same map."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
from map_fixtures import TruthRun, save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.errors import UsageError
from geograph_cli.mapping import associate, options
from geograph_cli.mapping.store import PartialStore, partial_dir

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("resume")
    data = synth_data(root, cameras=10, width=256, height=128, seed=11)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return data


def test_interrupted_association_resumes_to_the_same_map(street, tmp_path) -> None:
    whole = TruthRun(street, views=3).run(tmp_path / "whole", scene_batch=2,
                                          association="scenes")

    run = TruthRun(street, views=3)
    run.fail_after = 2  # two scene batches are stored, then the run dies
    with pytest.raises(KeyboardInterrupt):
        run.run(tmp_path / "part", scene_batch=2, association="scenes")
    store = PartialStore(tmp_path / "part")
    done, groups, _ = store.load_scenes()
    assert 0 < len(done) < len(run.scenes) and done == [0, 1, 2, 3]
    assert len(store.load_detections()) == 1

    run.fail_after = None
    run.detect_calls = 0
    resumed = run.run(tmp_path / "part", resume=True, scene_batch=2, association="scenes")
    assert run.detect_calls == 0  # every image's detections came from disk
    np.testing.assert_array_equal(resumed.labels, whole.labels)
    np.testing.assert_allclose(resumed.fused.east, whole.fused.east)
    np.testing.assert_allclose(resumed.fused.north, whole.fused.north)
    np.testing.assert_allclose(resumed.fused.uncertainty_m, whole.fused.uncertainty_m)


def test_interrupted_window_association_resumes_tile_by_tile(street, tmp_path) -> None:
    tiles = {"tile_size_m": 30.0, "tile_margin_m": 60.0, "window_radius_m": 20.0}
    whole = TruthRun(street).run(tmp_path / "whole", **tiles)

    run = TruthRun(street)
    run.fail_after = 3  # a few windows batches (one per tile here), then the run dies
    with pytest.raises(KeyboardInterrupt):
        run.run(tmp_path / "part", scene_batch=2, **tiles)
    stored = PartialStore(tmp_path / "part").load_scene_groups()
    assert 0 < len(stored) <= 3

    run.fail_after = None
    run.scorer_calls = 0
    resumed = run.run(tmp_path / "part", resume=True, **tiles)
    assert run.scorer_calls > 0
    np.testing.assert_array_equal(resumed.labels, whole.labels)
    np.testing.assert_allclose(resumed.fused.east, whole.fused.east)
    np.testing.assert_allclose(resumed.fused.score, whole.fused.score)


def test_resume_refuses_a_store_from_another_run(tmp_path) -> None:
    store = PartialStore(tmp_path / "p")
    store.open({"options": {"score_thr": 0.3}}, resume=False)
    with pytest.raises(UsageError, match="options"):
        store.open({"options": {"score_thr": 0.5}}, resume=True)
    with pytest.raises(UsageError, match="no interrupted run"):
        PartialStore(tmp_path / "q").open({}, resume=True)


def test_cli_resume_after_a_crash_matches_an_uninterrupted_run(cli, street, tmp_path,
                                                              monkeypatch) -> None:
    model = street.parent / "random.pt"
    common = ["--model", str(model), "--score-thr", "0.005", "--workers", "0", "--views", "3",
              "--limit", "6", "--association", "scenes"]
    whole = tmp_path / "whole.gpkg"
    assert cli("map", street, "--out", whole, *common).code == 0

    out = tmp_path / "m.gpkg"
    real = associate.associate_scene
    calls = {"n": 0}

    def crash_after_three(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("disk on fire")
        return real(*args, **kwargs)

    monkeypatch.setattr(associate, "associate_scene", crash_after_three)
    # One scene per stored chunk, so the crash leaves three finished scenes on disk.
    monkeypatch.setattr(options, "MapOptions", functools.partial(options.MapOptions,
                                                                 scene_batch=1))
    with pytest.raises(RuntimeError, match="disk on fire"):
        cli("map", street, "--out", out, *common)
    assert not out.exists()
    partial = partial_dir(out)
    assert len(list((partial / "scenes").glob("*.npz"))) == 3
    assert json.loads((partial / "manifest.json").read_text())["options"]["score_thr"] == 0.005

    # Without --resume the partial results are not silently thrown away.
    res = cli("map", street, "--out", out, *common)
    assert res.code == 2 and "--resume" in res.stderr
    # Other options than the interrupted run's: refused.
    res = cli("map", street, "--out", out, "--resume", *common, "--merge-radius", "3")
    assert res.code == 2 and "options" in res.stderr

    monkeypatch.setattr(associate, "associate_scene", real)
    res = cli("map", street, "--out", out, "--resume", *common)
    assert res.code == 0, res.stderr
    assert not partial.exists()
    for layer in ("objects", "detections", "rays"):
        a = gpd.read_file(whole, layer=layer)
        b = gpd.read_file(out, layer=layer)
        assert len(a) == len(b) and a.geom_equals_exact(b, tolerance=1e-9).all(), layer
