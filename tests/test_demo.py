"""geograph demo with a tiny budget: every artefact is written and the tables are printed."""

from __future__ import annotations

import json

import cv2
import pyogrio
import pytest

from geograph_cli.model.checkpoint import load_checkpoint, resolve_checkpoint

TINY_DEMO = ["--train", "--cameras", "16", "--image-size", "256x128", "--max-steps", "2",
             "--minutes", "1", "--tiny", "--seed", "3"]


def test_tiny_demo_writes_every_artefact(cli, tmp_path) -> None:
    out = tmp_path / "demo"
    res = cli("demo", "--out", out, *TINY_DEMO)
    assert res.code == 0, res.stderr
    # The stages, in order, on stderr; data tables on stdout.
    for stage in ("synthesising", "training on", "detector stage: 1 steps", "recalibrated",
                  "trained 2 steps", "mapped"):
        assert stage in res.stderr, stage
    for text in ("geometry only", "appearance only", "GeoGraph (ours)", "not given",
                 "map map.gpkg vs the truth", "artefacts", "eval.json"):
        assert text in res.stdout, text

    assert (out / "world" / "synth.json").is_file()
    assert (out / "data" / "index.gpkg").is_file()
    # Two stages share the two steps: the detector alone, then end to end from it.
    first = load_checkpoint(resolve_checkpoint(out / "run" / "detector"))
    assert first.model_kind == "detector" and first.step == 1
    ckpt = load_checkpoint(resolve_checkpoint(out / "run"))
    assert ckpt.model_kind == "geograph" and ckpt.step == 1
    assert json.loads((out / "run" / "config.json").read_text())["init_detector"].endswith(
        "detector")
    layers = set(pyogrio.list_layers(out / "map.gpkg")[:, 0])
    assert "objects" in layers
    payload = json.loads((out / "eval.json").read_text())
    assert payload["train"]["steps"] == 2
    assert payload["train"]["detector_stage"]["steps"] == 1
    assert {"geometry", "appearance", "ours"} <= set(payload["model"]["methods"])
    assert [t["max_dist_m"] for t in payload["haversine"]["thresholds"]] == [2.0, 4.0, 8.0]
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert len(pngs) == 7, pngs
    for name in pngs:
        assert cv2.imread(str(out / "plots" / name)) is not None, name
        assert name in res.stdout
    assert "recalibrated BatchNorm statistics" in res.stderr
    # Nothing half-written is left behind.
    assert not list(out.rglob("*.tmp")) and not list(out.glob("*.partial"))


def test_demo_refuses_a_busy_folder_and_bad_options(cli, tmp_path) -> None:
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    res = cli("demo", "--out", busy, *TINY_DEMO)
    assert res.code == 2 and "--overwrite" in res.stderr
    assert (busy / "keep.txt").read_text() == "mine"
    for args, message in ((["--cameras", "4"], "--cameras"),
                          (["--train", "--minutes", "0"], "--minutes"),
                          (["--train", "--image-size", "300x100"], "--image-size"),
                          (["--minutes", "3"], "only apply with --train"),
                          (["--tiny"], "only apply with --train"),
                          (["--train", "--model", tmp_path], "cannot be combined"),
                          (["--model", tmp_path / "none.pt"], "does not exist")):
        res = cli("demo", "--out", tmp_path / "new", *args)
        assert res.code == 2 and message in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "new").exists()


def test_demo_with_a_given_model_maps_a_fresh_city_beside_the_geometry_map(cli, tmp_path
                                                                          ) -> None:
    from map_fixtures import save_tiny_checkpoint, tiny_model

    model = tmp_path / "tiny.pt"
    save_tiny_checkpoint(model, tiny_model(), ["tree"])
    out = tmp_path / "demo"
    res = cli("demo", "--out", out, "--model", model, "--cameras", "12", "--seed", "5")
    assert res.code == 0, res.stderr
    assert "training on" not in res.stderr  # nothing is trained
    for text in ("GeoGraph vs geometry only", "group F1", "F1@4 m", "map_geometry.gpkg"):
        assert text in res.stdout, text
    payload = json.loads((out / "eval.json").read_text())
    assert set(payload["maps"]) == {"ours", "geometry"}
    assert payload["model_used"] == str(model)
    assert payload["train"] == {}
    for name in ("map.gpkg", "map_geometry.gpkg"):
        assert "objects" in set(pyogrio.list_layers(out / name)[:, 0])
    assert not (out / "run").exists()


def test_batchnorm_recalibration_averages_the_scenes() -> None:
    import numpy as np
    import torch
    from test_baselines import street

    from geograph_cli.demo.run import recalibrate_batchnorm
    from geograph_cli.training.samples import ViewSample, collate_scenes

    batch, *_ = street()
    bn = torch.nn.BatchNorm2d(3, momentum=0.01)
    model = torch.nn.Sequential(bn)
    rng = np.random.default_rng(0)
    scenes = []
    for level in rng.uniform(0, 1, 4):  # four one-view scenes of different brightness
        image = np.full((8, 16, 3), level, dtype=np.float32)
        scenes.append([ViewSample("x", image, np.zeros((0, 4), np.float32), np.zeros(0, np.int64),
                                  np.zeros(0, np.int64), np.zeros(0, bool), np.zeros((0, 2)),
                                  34.0, -118.0, 0.0, 3.0, batch.cameras[0])])
    model.eval()
    used = recalibrate_batchnorm(model, scenes, max_scenes=4, scenes_per_batch=2)
    assert used == 4 and bn.momentum == 0.01 and not model.training
    images = torch.cat([collate_scenes([s]).images for s in scenes])
    # A plain average of the two batch means equals the mean over all four images.
    assert torch.allclose(bn.running_mean, images.mean(dim=(0, 2, 3)), atol=1e-5)


def test_stage_budgets_split_time_and_steps() -> None:
    from geograph_cli.demo.run import DemoConfig

    (det_s, det_steps), (joint_s, joint_steps) = DemoConfig(minutes=10).stage_budgets()
    assert det_s == joint_s == 300.0 and det_steps is None and joint_steps is None
    cfg = DemoConfig(minutes=1, max_steps=10, detector_fraction=0.3)
    (det_s, det_steps), (joint_s, joint_steps) = cfg.stage_budgets()
    assert det_s + joint_s == 60.0 and (det_steps, joint_steps) == (3, 7)
    # Each stage gets at least one step.
    assert [b[1] for b in DemoConfig(max_steps=2).stage_budgets()] == [1, 1]
    assert [b[1] for b in DemoConfig(max_steps=1).stage_budgets()] == [1, 1]
    with pytest.raises(ValueError, match="detector_fraction"):
        DemoConfig(detector_fraction=1.0)
