"""The training loop shared by every stage: epochs, Adam, validation, logs, checkpoints.

A stage is a TrainTask: it owns the model, turns a SceneBatch into named losses, and
validates. The loop adds what every stage needs: seeding, (distributed) data loading,
progress, per-epoch validation, a JSON-lines and CSV log, best and last checkpoints,
resume, a step or time budget, and a clean stop on Ctrl-C.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, SequentialSampler

from geograph_cli.errors import RunError
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.checkpoint import (
    BEST_NAME,
    LAST_NAME,
    Checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from geograph_cli.runtime import DistributedContext, autocast
from geograph_cli.training.samples import (
    AugmentConfig,
    CollatedBatch,
    SceneDataset,
    collate_with_skips,
)

log = logging.getLogger(__name__)

LOG_JSONL = "log.jsonl"
LOG_CSV = "log.csv"


@dataclass
class TrainConfig:
    """How to train; saved in every checkpoint beside the model config."""

    stage: str = "all"  # 'detector', 'all' or 'association' (training.tasks.TRAIN_STAGES)
    epochs: int = 10
    max_steps: int | None = None  # stop after this many optimiser steps in all
    time_budget_s: float | None = None  # stop after this much wall time (the demo)
    scenes_per_batch: int = 2
    lr: float = 1e-3  # Adam, as in the paper
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    seed: int = 0
    workers: int = 1
    max_views: int | None = None
    train_split: str = "train"
    val_split: str = "val"
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Refit the GNN's edge calibration on val at every validation (training.calibration).
    calibrate_edges: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["augment"] = AugmentConfig.from_dict(d.get("augment", {}))
        return cls(**d)


class TrainTask(Protocol):
    """One training stage: a model, its losses and its validation."""

    model_kind: str
    best_metric: str  # a key of validate()'s result; larger is better

    @property
    def model(self) -> nn.Module: ...

    def model_config(self) -> dict[str, Any]: ...

    def loss_module(self) -> nn.Module:
        """A module whose forward(batch) returns the named losses, 'total' among them."""
        ...

    def validate(self, batches: Iterator[SceneBatch], device: torch.device) -> dict[str, float]:
        ...


def parameter_fingerprint(model: nn.Module) -> torch.Tensor:
    """A float64 scalar that differs when any weight differs (position-weighted sum)."""
    total = torch.zeros((), dtype=torch.float64)
    for k, p in enumerate(model.parameters()):
        flat = p.detach().double().flatten().cpu()
        weights = torch.arange(1, flat.numel() + 1, dtype=torch.float64) / flat.numel()
        total += (k + 1) * (flat * weights).sum()
    return total


def gathered_fingerprints(model: nn.Module, ctx: DistributedContext, device: torch.device
                          ) -> list[float]:
    """Every rank's parameter fingerprint (rank order); equal when DDP kept them in sync."""
    mine = parameter_fingerprint(model).to(device)
    if ctx.world_size <= 1:
        return [float(mine)]
    everyone = [torch.zeros_like(mine) for _ in range(ctx.world_size)]
    dist.all_gather(everyone, mine)
    return [float(t) for t in everyone]


def seed_everything(seed: int) -> None:
    """Seed Python, numpy and torch so a CPU run repeats exactly."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """The global random states a resumed run restores, as plain data."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": [keys.tolist(), int(pos), int(has_gauss), float(gauss)],
            "python": [version, list(internal), gauss_next]}


def restore_rng_state(state: dict[str, Any]) -> None:
    """Undo rng_state(): torch, numpy and Python's generators continue where they were."""
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "numpy" in state:
        keys, pos, has_gauss, gauss = state["numpy"]
        np.random.set_state(("MT19937", np.array(keys, dtype=np.uint32), pos, has_gauss, gauss))
    if "python" in state:
        version, internal, gauss_next = state["python"]
        random.setstate((version, tuple(internal), gauss_next))


def make_loader(dataset: SceneDataset, cfg: TrainConfig, ctx: DistributedContext, shuffle: bool,
                epoch: int) -> DataLoader:
    """Batches of scenes; a DistributedSampler splits them across ranks under torchrun."""
    if ctx.world_size > 1:
        sampler: Any = DistributedSampler(dataset, num_replicas=ctx.world_size, rank=ctx.rank,
                                          shuffle=shuffle, seed=cfg.seed, drop_last=shuffle)
        sampler.set_epoch(epoch)
    elif shuffle:
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        sampler = RandomSampler(dataset, generator=gen)
    else:
        sampler = SequentialSampler(dataset)
    return DataLoader(dataset, batch_size=cfg.scenes_per_batch, sampler=sampler,
                      num_workers=cfg.workers, collate_fn=collate_with_skips,
                      persistent_workers=False, prefetch_factor=2 if cfg.workers else None)


class EpochLog:
    """One row per epoch in RUN/log.jsonl and RUN/log.csv, each file rewritten whole to a
    temporary file and renamed (a kill or a full disk leaves the previous complete file).

    Reading is tolerant: a line that does not parse (the torn last line an older,
    appending version left after a kill -9) is dropped with a warning, not raised, so
    training and --resume go on.
    """

    def __init__(self, run_dir: Path) -> None:
        self.jsonl = run_dir / LOG_JSONL
        self.csv = run_dir / LOG_CSV

    def rows(self) -> list[dict[str, Any]]:
        if not self.jsonl.is_file():
            return []
        rows = []
        lines = self.jsonl.read_text(encoding="utf-8", errors="replace").splitlines()
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                row = None
            if not isinstance(row, dict):
                log.warning("%s: line %d is not a JSON row (a torn write?): dropped",
                            self.jsonl, n)
                continue
            rows.append(row)
        return rows

    def append(self, row: dict[str, Any]) -> None:
        """Add a row; RunError naming the file if it cannot be written (e.g. disk full)."""
        rows = [*self.rows(), row]
        keys: list[str] = []
        for r in rows:
            keys += [k for k in r if k not in keys]
        try:
            _atomic_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in rows))
            buffer = io.StringIO()
            writer = csv.DictWriter(buffer, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
            _atomic_text(self.csv, buffer.getvalue())
        except OSError as exc:
            raise RunError(f"{self.jsonl}: cannot write the training log ({exc.strerror}); "
                           "the epoch's checkpoint is saved, --resume continues") from exc


def _atomic_text(path: Path, text: str) -> None:
    """Write text to a temporary file beside path, then rename it over path."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@dataclass
class TrainResult:
    """How a run ended: epochs and steps done, the last validation, where it was saved."""

    epochs: int
    steps: int
    metrics: dict[str, float]
    best: dict[str, float]
    run_dir: Path
    interrupted: bool = False
    seconds: float = 0.0
    rank_fingerprints: list[float] = field(default_factory=list)
    skipped_images: dict[str, int] = field(default_factory=dict)  # reason -> distinct images


# progress(total, description) -> a bar with update(losses: dict) once per step and
# close(metrics: dict | None = None) at the end; made for every epoch ('epoch N') and every
# validation ('validate N', closed with the VALIDATION_SHOWN metrics).
ProgressFactory = Callable[[int, str], Any]
VALIDATION_SHOWN = ("det_map", "cluster_f1", "geo_mae_m", "det_cluster_mean")


class Trainer:
    """Runs a TrainTask over train/val datasets and writes RUN/."""

    def __init__(self, task: TrainTask, cfg: TrainConfig, train_set: SceneDataset,
                 val_set: SceneDataset | None, run_dir: Path, device: torch.device,
                 ctx: DistributedContext | None = None, progress: ProgressFactory | None = None,
                 extra: dict[str, Any] | None = None, amp: torch.dtype | None = None) -> None:
        self.task = task
        self.cfg = cfg
        self.train_set = train_set
        self.val_set = val_set
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.device = device
        self.ctx = ctx or DistributedContext()
        self.progress = progress
        self.extra = extra or {}
        # Mixed precision (runtime.amp_dtype: CUDA only); float16 needs its loss scaled so
        # small gradients do not underflow, bfloat16 has float32's range and does not.
        self.amp = amp
        self.scaler = (torch.amp.GradScaler(device.type) if amp == torch.float16 else None)
        self.model = task.model.to(device)
        self.loss_module = task.loss_module().to(device)
        if self.ctx.world_size > 1:
            ids = [device.index] if device.type == "cuda" else None
            self.loss_module = nn.parallel.DistributedDataParallel(
                self.loss_module, device_ids=ids, find_unused_parameters=True)
        self.optimizer = torch.optim.Adam(
            [p for p in self.model.parameters() if p.requires_grad],
            lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.epoch = 0
        self.step = 0
        self.best: dict[str, float] = {}
        self.log = EpochLog(run_dir)
        self.skipped: dict[str, str] = {}  # image id -> reason, each reported once

    def _batches(self, loader: DataLoader) -> Iterator[SceneBatch]:
        """The loader's batches; views whose image could not be read (deleted after
        prepare, unreadable, over the pixel cap) are left out, warned about once each
        and counted by reason."""
        collated: CollatedBatch
        for collated in loader:
            for view in collated.skipped:
                if view.image_id not in self.skipped:
                    self.skipped[view.image_id] = view.reason
                    if self.ctx.is_main:
                        log.warning("skipped %s", view.message)
            if collated.batch is not None:
                yield collated.batch

    def skipped_counts(self) -> dict[str, int]:
        """Distinct images skipped so far, by reason."""
        counts: dict[str, int] = {}
        for reason in self.skipped.values():
            counts[reason] = counts.get(reason, 0) + 1
        return dict(sorted(counts.items()))

    # --- checkpoints -------------------------------------------------------------------
    def checkpoint(self, metrics: dict[str, float]) -> Checkpoint:
        return Checkpoint(
            model_kind=self.task.model_kind, model_config=self.task.model_config(),
            model_state={k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            optimizer_state=self.optimizer.state_dict(), epoch=self.epoch, step=self.step,
            train_config=self.cfg.to_dict(), metrics=dict(metrics), rng_state=rng_state(),
            classes=list(self.extra.get("classes", [])),
        )

    def resume_from(self, path: Path) -> None:
        """Continue from a checkpoint of the same task: weights, optimiser, counters, RNG."""
        ckpt = load_checkpoint(path)
        if ckpt.model_kind != self.task.model_kind or ckpt.model_config != self.task.model_config():
            raise RunError(f"{path}: the checkpoint's model differs from this run's; "
                           "resume with the same settings")
        self.model.load_state_dict(ckpt.model_state)
        if ckpt.optimizer_state:
            self.optimizer.load_state_dict(ckpt.optimizer_state)
        self.epoch, self.step = ckpt.epoch, ckpt.step
        best_path = self.run_dir / BEST_NAME
        self.best = load_checkpoint(best_path).metrics if best_path.is_file() else {}
        restore_rng_state(ckpt.rng_state)

    def _save(self, metrics: dict[str, float], is_best: bool) -> None:
        if not self.ctx.is_main:
            return
        ckpt = self.checkpoint(metrics)
        save_checkpoint(self.run_dir / LAST_NAME, ckpt)
        if is_best:
            save_checkpoint(self.run_dir / BEST_NAME, ckpt)

    # --- the loop ----------------------------------------------------------------------
    def _budget_left(self, started: float) -> bool:
        """Whether to take another step; under torchrun all ranks agree (or DDP would hang)."""
        over_steps = self.cfg.max_steps is not None and self.step >= self.cfg.max_steps
        over_time = (self.cfg.time_budget_s is not None
                     and time.monotonic() - started >= self.cfg.time_budget_s)
        stop = over_steps or over_time
        if self.ctx.world_size > 1 and self.cfg.time_budget_s is not None:
            flag = torch.tensor([1.0 if stop else 0.0], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop = bool(flag.item() > 0)
        return not stop

    def _train_epoch(self, started: float) -> dict[str, float]:
        self.model.train()
        self.train_set.set_epoch(self.epoch)
        loader = make_loader(self.train_set, self.cfg, self.ctx, shuffle=True, epoch=self.epoch)
        sums: dict[str, float] = {}
        count = 0
        bar = self.progress(len(loader), f"epoch {self.epoch + 1}") if self.progress else None
        for batch in self._batches(loader):
            if not self._budget_left(started):
                break
            with autocast(self.device, self.amp):
                losses = self.loss_module(batch.to(self.device))
            total = losses["total"]
            if not torch.isfinite(total):
                raise RunError(f"training diverged at step {self.step}: loss is {total.item()}")
            self.optimizer.zero_grad(set_to_none=True)
            if self.scaler is not None:
                self.scaler.scale(total).backward()
                self.scaler.unscale_(self.optimizer)  # clip the true gradients
            else:
                total.backward()
            if self.cfg.grad_clip:
                nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
            if self.scaler is not None:
                self.scaler.step(self.optimizer)
                self.scaler.update()
            else:
                self.optimizer.step()
            self.step += 1
            count += 1
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if bar is not None:
                bar.update({k: v / count for k, v in sums.items()})
        if bar is not None:
            bar.close()
        return {f"train_{k}": v / max(count, 1) for k, v in sums.items()}

    def _validate(self) -> dict[str, float]:
        if self.val_set is None or len(self.val_set) == 0 or not self.ctx.is_main:
            return {}
        self.model.eval()
        loader = make_loader(self.val_set, self.cfg, DistributedContext(), shuffle=False, epoch=0)
        bar = self.progress(len(loader), f"validate {self.epoch}") if self.progress else None

        def counted(batches: Iterator[SceneBatch]) -> Iterator[SceneBatch]:
            for batch in batches:
                yield batch
                if bar is not None:
                    bar.update({})

        with torch.no_grad():
            metrics = self.task.validate(counted(self._batches(loader)), self.device)
        if bar is not None:
            bar.close({k: v for k, v in metrics.items() if k in VALIDATION_SHOWN})
        return {f"val_{k}": v for k, v in metrics.items()}

    def fit(self) -> TrainResult:
        """Train until the epochs, steps or time run out, or Ctrl-C; returns how it ended."""
        started = time.monotonic()
        metrics: dict[str, float] = {}
        interrupted = False
        key = f"val_{self.task.best_metric}"
        try:
            while self.epoch < self.cfg.epochs and self._budget_left(started):
                epoch_started = time.monotonic()
                row = self._train_epoch(started)
                self.epoch += 1
                row.update(self._validate())
                row.update(epoch=self.epoch, step=self.step,
                           seconds=round(time.monotonic() - epoch_started, 2),
                           skipped_images=len(self.skipped))
                metrics = {k: v for k, v in row.items() if isinstance(v, float)}
                score = row.get(key)
                is_best = score is not None and not math.isnan(score) and (
                    not self.best or score > self.best.get(key, -math.inf))
                if score is None:
                    is_best = True  # no validation data: the latest is the best we know
                if is_best:
                    self.best = dict(metrics)
                # The checkpoint first: a log that cannot be written must not cost the epoch.
                self._save(metrics, is_best)
                if self.ctx.is_main:
                    self.log.append(row)
        except KeyboardInterrupt:
            interrupted = True
            self._save(metrics, is_best=not (self.run_dir / BEST_NAME).exists())
        fingerprints = [] if interrupted else gathered_fingerprints(self.model, self.ctx,
                                                                     self.device)
        if len(set(fingerprints)) > 1:
            raise RunError(f"distributed ranks ended with different weights: {fingerprints}")
        return TrainResult(self.epoch, self.step, metrics, self.best, self.run_dir,
                           interrupted, time.monotonic() - started, fingerprints,
                           self.skipped_counts())
