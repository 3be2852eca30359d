"""The training loop on a toy task: loss falls, seeds repeat, resume continues exactly."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from geograph_cli.data.records import AnnotationRecord, CameraRecord, SceneRecord
from geograph_cli.geometry import Equirectangular
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.checkpoint import BEST_NAME, LAST_NAME, load_checkpoint
from geograph_cli.training.loop import TrainConfig, Trainer
from geograph_cli.training.samples import AugmentConfig, SceneDataset


class BoxCountLoss(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        pred = self.net(batch.images).squeeze(1)
        target = torch.tensor([len(b) for b in batch.boxes], dtype=torch.float32)
        mse = ((pred - target) ** 2).mean()
        return {"mse": mse, "total": mse}


class BoxCountTask:
    """Predict the number of boxes in a view: small enough to train in a second."""

    model_kind = "toy-box-count"
    best_metric = "neg_mse"

    def __init__(self) -> None:
        self._net = nn.Sequential(nn.Conv2d(3, 4, 3, stride=4), nn.ReLU(),
                                  nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.1),
                                  nn.Linear(4, 1))
        self._loss = BoxCountLoss(self._net)

    @property
    def model(self) -> nn.Module:
        return self._net

    def model_config(self) -> dict[str, Any]:
        return {"hidden": 4}

    def loss_module(self) -> nn.Module:
        return self._loss

    def validate(self, batches: Iterator[SceneBatch], device: torch.device) -> dict[str, float]:
        errs = [float(self._loss(b)["mse"]) for b in batches]
        return {"neg_mse": -float(np.mean(errs))}


@pytest.fixture
def toy_data(tmp_path: Path) -> tuple[SceneDataset, SceneDataset]:
    rng = np.random.default_rng(0)
    cameras, annotations, scenes = {}, {}, []
    for s in range(6):
        ids = []
        for v in range(2):
            iid = f"s{s}v{v}"
            n = int(rng.integers(0, 4))
            img = np.zeros((32, 64, 3), np.uint8)
            boxes = []
            for k in range(n):
                x = 4 + 14 * k
                img[18:30, x:x + 8] = 255
                boxes.append(AnnotationRecord(iid, (x, 18.0, x + 8.0, 30.0), "tree", k))
            cv2.imwrite(str(tmp_path / f"{iid}.png"), img)
            cameras[iid] = CameraRecord(iid, str(tmp_path / f"{iid}.png"), 34.0, -118.0 + s * 1e-3,
                                        0.0, Equirectangular(64, 32).to_dict())
            annotations[iid] = boxes
            ids.append(iid)
        scenes.append(SceneRecord(f"s{s}", ids))

    def make(sc: list[SceneRecord], aug: AugmentConfig) -> SceneDataset:
        return SceneDataset(sc, cameras, annotations, lambda i: Path(cameras[i].image_path),
                            ["tree"], (32, 64), aug, seed=5)

    return make(scenes[:4], AugmentConfig()), make(scenes[4:], AugmentConfig.off())


def _train(run: Path, data: tuple[SceneDataset, SceneDataset], cfg: TrainConfig,
           resume: bool = False) -> tuple[Trainer, Any]:
    torch.manual_seed(cfg.seed)
    trainer = Trainer(BoxCountTask(), cfg, data[0], data[1], run, torch.device("cpu"))
    if resume:
        trainer.resume_from(run / LAST_NAME)
    return trainer, trainer.fit()


def test_loss_falls_and_logs_are_written(tmp_path: Path, toy_data) -> None:
    cfg = TrainConfig(stage="toy", epochs=8, lr=0.05, workers=0, seed=1)
    trainer, result = _train(tmp_path / "run", toy_data, cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(1, 9))
    assert rows[-1]["train_total"] < rows[0]["train_total"]
    assert (tmp_path / "run" / "log.csv").read_text().startswith("train_mse")
    best = load_checkpoint(tmp_path / "run" / BEST_NAME)
    assert best.metrics["val_neg_mse"] == max(r["val_neg_mse"] for r in rows)
    assert best.model_config == {"hidden": 4} and best.train_config["lr"] == 0.05
    assert result.steps == 16 and not result.interrupted


def test_same_seed_same_weights(tmp_path: Path, toy_data) -> None:
    cfg = TrainConfig(stage="toy", epochs=2, workers=0, seed=3)
    a, _ = _train(tmp_path / "a", toy_data, cfg)
    b, _ = _train(tmp_path / "b", toy_data, cfg)
    for pa, pb in zip(a.model.parameters(), b.model.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_resume_equals_uninterrupted_run(tmp_path: Path, toy_data) -> None:
    whole, _ = _train(tmp_path / "whole", toy_data, TrainConfig(stage="toy", epochs=3, workers=0))
    _train(tmp_path / "split", toy_data, TrainConfig(stage="toy", epochs=1, workers=0))
    resumed, result = _train(tmp_path / "split", toy_data,
                             TrainConfig(stage="toy", epochs=3, workers=0), resume=True)
    assert result.epochs == 3 and result.steps == 6
    for pa, pb in zip(whole.model.parameters(), resumed.model.parameters(), strict=True):
        assert torch.allclose(pa, pb, atol=1e-6)


def test_max_steps_stops_early(tmp_path: Path, toy_data) -> None:
    _, result = _train(tmp_path / "run", toy_data,
                       TrainConfig(stage="toy", epochs=50, max_steps=3, workers=0))
    assert result.steps == 3


def test_checkpoint_errors_name_the_file(tmp_path: Path) -> None:
    from geograph_cli.errors import RunError
    from geograph_cli.model.checkpoint import resolve_checkpoint

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage")
    with pytest.raises(RunError, match="junk.pt"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(RunError, match="not a GeoGraph checkpoint"):
        load_checkpoint(foreign)
    newer = tmp_path / "newer.pt"
    torch.save({"model_kind": "x", "model_state": {}, "format": 99}, newer)
    with pytest.raises(RunError, match="format 99"):
        load_checkpoint(newer)
    with pytest.raises(RunError, match="no best.pt or last.pt"):
        resolve_checkpoint(tmp_path)
    with pytest.raises(RunError, match="no such checkpoint"):
        resolve_checkpoint(tmp_path / "absent")


def test_without_validation_the_last_epoch_is_best(tmp_path: Path, toy_data) -> None:
    train_set, _ = toy_data
    torch.manual_seed(0)
    trainer = Trainer(BoxCountTask(), TrainConfig(stage="toy", epochs=3, workers=0), train_set,
                      None, tmp_path / "run", torch.device("cpu"))
    trainer.fit()
    assert load_checkpoint(tmp_path / "run" / BEST_NAME).epoch == 3


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_mixed_precision_trains(tmp_path: Path, toy_data, dtype) -> None:
    """The --amp path (autocast around the loss; float16 with a gradient scaler), run on
    the CPU, which has both autocast dtypes: the loss still falls and stays finite."""
    cfg = TrainConfig(stage="toy", epochs=8, lr=0.05, workers=0, seed=1)
    torch.manual_seed(cfg.seed)
    trainer = Trainer(BoxCountTask(), cfg, toy_data[0], toy_data[1], tmp_path / "run",
                      torch.device("cpu"), amp=dtype)
    assert (trainer.scaler is not None) == (dtype == torch.float16)
    trainer.fit()
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["train_total"]) for r in rows)
    assert rows[-1]["train_total"] < rows[0]["train_total"]


def test_progress_hears_every_epoch_and_validation(tmp_path: Path, toy_data) -> None:
    seen: list[tuple[str, int, int, dict | None]] = []

    class Bar:
        def __init__(self, total: int, description: str) -> None:
            self.description, self.total, self.steps = description, total, 0

        def update(self, losses: dict[str, float]) -> None:
            self.steps += 1

        def close(self, metrics: dict[str, float] | None = None) -> None:
            seen.append((self.description, self.total, self.steps, metrics))

    cfg = TrainConfig(stage="toy", epochs=2, workers=0, seed=1)
    Trainer(BoxCountTask(), cfg, toy_data[0], toy_data[1], tmp_path / "run",
            torch.device("cpu"), progress=Bar).fit()
    assert [s[0] for s in seen] == ["epoch 1", "validate 1", "epoch 2", "validate 2"]
    assert all(total == steps for _, total, steps, _ in seen)
    assert seen[0][3] is None and seen[1][3] == {}  # the toy task has none of the shown keys
