"""``geograph train`` as a library: a prepared dataset -> a run folder of checkpoints.

``train_run(job, ctx, progress, note, warn)`` builds the stage's task (the detector alone,
or GeoGraph end to end, optionally from a detector-stage run), or rebuilds a run's own
task to resume it (only the budgets may change), makes the train (augmented) and val scene
datasets, writes OUT/config.json on the main rank and fits. It seeds every generator and
joins the torchrun process group (left again on return). DataError without train scenes;
RunError for a checkpoint that does not fit (resuming a run on a dataset of other class
names included). An image that cannot be read when its scene loads (deleted after
prepare, unreadable, over ``max_pixels``) is left out and counted in the result's
``skipped_images``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.errors import DataError, RunError
from geograph_cli.model.checkpoint import LAST_NAME, load_checkpoint, resolve_checkpoint
from geograph_cli.model.geograph import GeoGraphConfig
from geograph_cli.runtime import (
    DistributedContext,
    amp_dtype,
    amp_note,
    close_distributed,
    init_distributed,
    pick_device,
)
from geograph_cli.training.loop import TrainConfig, Trainer, TrainResult, seed_everything
from geograph_cli.training.samples import AugmentConfig, SceneDataset
from geograph_cli.training.tasks import (
    ASSOCIATION_STAGE,
    AssociationTask,
    DetectorTask,
    GeoGraphTask,
    build_task,
)

if TYPE_CHECKING:
    from geograph_cli.data.index import PreparedDataset

Say = Callable[[str], None]


@dataclass
class TrainJob:
    """One training run: the dataset (opened, and the folder it came from), the run folder,
    the model (its .detector alone for stage 'detector'), how to train, and where from."""

    data: tuple[Path, ...]  # the prepared folders that dataset was read from
    dataset: PreparedDataset
    out: Path
    model: GeoGraphConfig
    train: TrainConfig
    device: str = "auto"
    weights: str | None = None  # backbone weights file (None: the packaged ones)
    init_detector: Path | None = None  # a detector-stage run for stage 'all' / 'association'
    resume: bool = False  # continue OUT/last.pt with its own configs
    max_pixels: int | None = DEFAULT_MAX_PIXELS  # larger images are skipped and counted
    amp: bool = False  # mixed precision on CUDA (runtime.amp_dtype); ignored elsewhere


def scene_datasets(dataset: PreparedDataset, cfg: TrainConfig, input_hw: tuple[int, int],
                   warn: Say, max_pixels: int | None = DEFAULT_MAX_PIXELS
                   ) -> tuple[SceneDataset, SceneDataset]:
    """Train (augmented) and validation scene datasets; DataError without train scenes.

    An image that cannot be read (deleted after prepare, unreadable, over max_pixels) is
    left out of its scene and counted by the Trainer, not fatal.
    """
    train_scenes = dataset.scenes_in(cfg.train_split)
    if not train_scenes:
        raise DataError(f"no scenes in split '{cfg.train_split}' "
                        "(run geograph group to make scenes)", path=dataset.root)
    val_scenes = dataset.scenes_in(cfg.val_split)
    if not val_scenes:
        warn(f"no scenes in split '{cfg.val_split}': no validation, the last epoch is kept "
             "as best")

    def make(scenes: list, augment: AugmentConfig) -> SceneDataset:
        return SceneDataset(scenes, dataset.cameras, dataset.annotations, dataset.image_path,
                            dataset.classes, input_hw, augment, cfg.seed, cfg.max_views,
                            max_pixels=max_pixels, skip_unreadable=True)

    return make(train_scenes, cfg.augment), make(val_scenes, AugmentConfig.off())


def train_run(job: TrainJob, ctx: DistributedContext, progress: Any = None,
              note: Say = print, warn: Say = print) -> TrainResult:
    """See the module notes; progress is Trainer's (None: no bars)."""
    cfg = job.train
    classes = list(job.dataset.classes)
    det_cfg = job.model.detector
    seed_everything(cfg.seed)
    init_distributed(ctx)
    try:
        dev = pick_device(job.device, ctx)
        if amp_note(dev, job.amp):
            note(f"note: {amp_note(dev, job.amp)}")
        task: DetectorTask | GeoGraphTask
        if job.resume:
            # The run's own configs rebuild its model; only the budgets may change.
            ckpt = load_checkpoint(job.out / LAST_NAME)
            if ckpt.classes and list(ckpt.classes) != classes:
                # Labels are class indices: other names (or another order) would silently
                # train the checkpoint's class k on the dataset's class k.
                given = ", ".join(map(str, job.data))
                raise RunError(f"--resume: {job.out / LAST_NAME} was trained on classes "
                               f"{', '.join(ckpt.classes)}; --data {given} has "
                               f"{', '.join(classes)} (resume with the run's own data)")
            saved = TrainConfig.from_dict(ckpt.train_config)
            cfg = replace(saved, epochs=cfg.epochs, max_steps=cfg.max_steps,
                          time_budget_s=cfg.time_budget_s, workers=cfg.workers)
            task = build_task(ckpt.model_kind, ckpt.model_config, ckpt.classes,
                              load_weights=False, seed=saved.seed, stage=saved.stage,
                              cache_outputs=not saved.augment.any(),
                              calibrate_edges=saved.calibrate_edges)
            det_cfg = (task.config if isinstance(task, DetectorTask) else task.config.detector)
        elif cfg.stage == "detector":
            task = DetectorTask(det_cfg, classes, job.weights)
        else:
            if cfg.stage == ASSOCIATION_STAGE and job.init_detector is None:
                raise RunError("stage 'association' trains on a frozen detector: give "
                               "--init-detector RUN (a `geograph train --stage detector` run)")
            if cfg.stage == ASSOCIATION_STAGE:
                # Unaugmented images give the same detector output every epoch: keep it.
                task = AssociationTask(job.model, classes, job.weights, seed=cfg.seed,
                                       cache_outputs=not cfg.augment.any(),
                                       calibrate_edges=cfg.calibrate_edges)
            else:
                task = GeoGraphTask(job.model, classes, job.weights, seed=cfg.seed,
                                    calibrate_edges=cfg.calibrate_edges)
        if not job.resume and job.init_detector is not None:
            source = resolve_checkpoint(job.init_detector)
            shared = task.init_detector(load_checkpoint(source), str(source))
            fresh = [c for c in classes if c not in shared]
            note(f"detector initialised from {source}"
                 + (f" (new classes, from scratch: {', '.join(fresh)})" if fresh else ""))
        train_set, val_set = scene_datasets(job.dataset, cfg, det_cfg.image_size, warn,
                                            job.max_pixels)
        trainer = Trainer(task, cfg, train_set, val_set, job.out, dev, ctx,
                          progress=progress if ctx.is_main else None,
                          extra={"classes": classes}, amp=amp_dtype(dev, job.amp))
        if job.resume:
            trainer.resume_from(job.out / LAST_NAME)
            note(f"resuming from epoch {trainer.epoch}, step {trainer.step}")
        if ctx.is_main:
            (job.out / "config.json").write_text(json.dumps(
                {"model_kind": task.model_kind, "model": task.model_config(),
                 "train": cfg.to_dict(), "classes": classes,
                 "data": [str(d) for d in job.data]}, indent=2))
        note(f"training stage '{job.train.stage}' on {len(train_set)} scenes "
             f"({len(val_set)} for validation) on {dev}")
        result = trainer.fit()
        if ctx.is_main:
            write_curves(trainer.log.rows(), job.out / CURVES_NAME, warn)
        return result
    finally:
        close_distributed()


CURVES_NAME = "curves.png"


def write_curves(rows: list[dict[str, Any]], path: Path, warn: Say = print) -> Path | None:
    """RUN/curves.png from the run's log rows (export.plots.training_curves); a figure
    that cannot be drawn or written is a warning, never a failed run. None: not written."""
    from geograph_cli.export.plots import training_curves

    if not rows:
        return None
    try:
        return training_curves(rows, path, f"Training curves of {path.parent.name}")
    except (RunError, ValueError) as exc:
        warn(f"{path}: training curves not drawn: {exc}")
        return None
