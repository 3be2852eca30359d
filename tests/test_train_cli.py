"""geograph train end to end on a tiny synthetic city: both stages, resume, bad arguments."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from geograph_cli.model.checkpoint import BEST_NAME, LAST_NAME, load_checkpoint
from geograph_cli.training.tasks import build_task

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from geograph_cli.cli.main import run

    root = tmp_path_factory.mktemp("tiny")
    for args in (["synth", root / "world", "--cameras", "16", "--width", "256", "--height", "128",
                  "--seed", "3", "--val-fraction", "0.25", "--test-fraction", "0"],
                 ["prepare", root / "world", "--out", root / "data"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    return root / "data"


def test_end_to_end_training_writes_a_self_contained_checkpoint(cli, tiny_data, tmp_path) -> None:
    run_dir = tmp_path / "run"
    res = cli("train", "--data", tiny_data, "--out", run_dir, "--epochs", "2", "--seed", "1",
              *TINY)
    assert res.code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["epochs"] == 2 and summary["steps"] >= 2
    for key in ("val_det_map", "val_reid_map", "train_reid", "train_geo", "train_det"):
        assert key in summary["last"], key
    rows = [json.loads(r) for r in (run_dir / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    ckpt = load_checkpoint(run_dir / BEST_NAME)
    assert ckpt.model_kind == "geograph" and ckpt.classes == ["tree"]
    # The checkpoint alone rebuilds the model and loads every tensor.
    task = build_task(ckpt.model_kind, ckpt.model_config, ckpt.classes, load_weights=False)
    task.model.load_state_dict(ckpt.model_state)
    assert (run_dir / LAST_NAME).is_file() and (run_dir / "config.json").is_file()
    # The curves of the log: loss, detection/grouping and geo panels side by side.
    import cv2

    curves = cv2.imread(str(run_dir / "curves.png"))
    assert curves is not None and curves.shape[1] > 2 * curves.shape[0]

    # Resume continues the same run to more epochs.
    res = cli("train", "--data", tiny_data, "--out", run_dir, "--epochs", "3", "--resume",
              *TINY)
    assert res.code == 0, res.stderr
    assert json.loads(res.stdout)["epochs"] == 3
    assert len((run_dir / "log.jsonl").read_text().splitlines()) == 3


def test_detector_stage_then_init_detector(cli, tiny_data, tmp_path) -> None:
    det_run = tmp_path / "det"
    res = cli("train", "--stage", "detector", "--data", tiny_data, "--out", det_run,
              "--max-steps", "2", *TINY)
    assert res.code == 0, res.stderr
    det = load_checkpoint(det_run / LAST_NAME)
    assert det.model_kind == "detector" and det.step == 2
    res = cli("train", "--data", tiny_data, "--out", tmp_path / "all", "--max-steps", "1",
              "--init-detector", det_run, *TINY)
    assert res.code == 0, res.stderr
    joint = load_checkpoint(tmp_path / "all" / LAST_NAME)
    # Training moved the weights, but the joint run began from the detector run.
    assert joint.step == 1
    name = next(k for k in det.model_state if k.endswith("weight"))
    assert not torch.equal(joint.model_state[f"detector.{name}"], torch.zeros(1))


def test_association_stage_trains_the_gnn_on_a_frozen_detector(cli, tiny_data, tmp_path
                                                                 ) -> None:
    det_run = tmp_path / "det"
    res = cli("train", "--stage", "detector", "--data", tiny_data, "--out", det_run,
              "--max-steps", "2", *TINY)
    assert res.code == 0, res.stderr
    det = load_checkpoint(det_run / LAST_NAME)
    res = cli("train", "--stage", "association", "--data", tiny_data, "--out",
              tmp_path / "assoc", "--max-steps", "2", "--init-detector", det_run,
              "--calibrate-edges", *TINY)
    assert res.code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert {"train_reid", "train_geo", "val_cluster_f1", "val_edge_logit_scale"} <= set(
        summary["last"])
    assert "train_det" not in summary["last"]  # no detection loss is optimised
    ckpt = load_checkpoint(tmp_path / "assoc" / LAST_NAME)
    assert ckpt.model_kind == "geograph" and ckpt.step == 2
    # The detector's weights and BatchNorm statistics are the detector run's, unchanged;
    # the GNN's moved.
    for name, tensor in det.model_state.items():
        assert torch.equal(ckpt.model_state[f"detector.{name}"], tensor), name
    fresh = build_task("geograph", ckpt.model_config, ckpt.classes, load_weights=False,
                       seed=0, stage="association")
    fresh.model.load_state_dict(ckpt.model_state)
    assert type(fresh).__name__ == "AssociationTask"
    # Resume rebuilds the same stage from the checkpoint alone.
    res = cli("train", "--data", tiny_data, "--out", tmp_path / "assoc", "--max-steps", "3",
              "--resume", *TINY)
    assert res.code == 0, res.stderr
    resumed = load_checkpoint(tmp_path / "assoc" / LAST_NAME)
    assert resumed.step == 3
    for name, tensor in det.model_state.items():
        assert torch.equal(resumed.model_state[f"detector.{name}"], tensor), name


def test_cached_detector_outputs_give_the_same_losses(tiny_data) -> None:
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.model.config import DetectorConfig
    from geograph_cli.model.geograph import GeoGraphConfig
    from geograph_cli.training.samples import AugmentConfig, SceneDataset, collate_scenes
    from geograph_cli.training.tasks import AssociationTask

    dataset = PreparedDataset.open(tiny_data)
    det = DetectorConfig(num_classes=1, image_size=(128, 256), fpn_channels=16, fpn_cells=1,
                         head_repeats=1, pretrained=False)
    config = GeoGraphConfig(detector=det, gnn_hidden=16)
    scenes = SceneDataset(dataset.scenes_in("train")[:2], dataset.cameras, dataset.annotations,
                          dataset.image_path, dataset.classes, det.image_size,
                          AugmentConfig.off())
    batch = collate_scenes([scenes[0], scenes[1]])
    losses = []
    for cache in (False, True, True):
        torch.manual_seed(0)
        task = AssociationTask(config, ["tree"], load_weights=False, cache_outputs=cache)
        module = task.loss_module()
        module.train()
        first = module(batch)
        again = module(batch)  # the second call of a cached module reads the cache
        losses.append((float(first["total"].detach()), float(again["total"].detach())))
        if cache:
            assert len(module.cache) == batch.num_views
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    assert losses[1] == pytest.approx(losses[2], rel=1e-6)


def test_association_stage_needs_a_detector(cli, tiny_data, tmp_path) -> None:
    res = cli("train", "--stage", "association", "--data", tiny_data, "--out", tmp_path / "a",
              *TINY)
    assert res.code == 2 and "--init-detector" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "a").exists()


def test_cli_stage_names_are_the_librarys() -> None:
    from typing import get_args

    from geograph_cli.cli.options import Stage
    from geograph_cli.training.tasks import TRAIN_STAGES

    assert get_args(Stage) == TRAIN_STAGES


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--stage", "gnn"], "--stage"),
        (["--epochs", "0"], "--epochs"),
        (["--image-size", "300x128"], "--image-size"),
        (["--image-size", "wide"], "--image-size"),
        (["--preset", "d9"], "--preset"),
        (["--metadata", "gps"], "--metadata"),
        (["--edge-head", "mlp"], "--edge-head"),
        (["--resume"], "--resume"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(cli, tiny_data, tmp_path, args, message) -> None:
    res = cli("train", "--data", tiny_data, "--out", tmp_path / "r", *args)
    assert res.code == 2
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r" / LAST_NAME).exists()


def test_non_empty_out_and_missing_data(cli, tiny_data, tmp_path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = cli("train", "--data", tiny_data, "--out", out)
    assert res.code == 2 and "--overwrite" in res.stderr
    assert (out / "keep.txt").read_text() == "mine"
    res = cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "r")
    assert res.code == 2 and "nowhere" in res.stderr
