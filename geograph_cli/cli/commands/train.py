"""``geograph train``: the detector alone, or detector + GNN + geo net end to end."""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from geograph_cli.cli.console import info, set_verbosity, stdout, verbosity, warn
from geograph_cli.cli.options import (
    AmpOption,
    Cluster,
    DeviceOption,
    EdgeHead,
    Metadata,
    Preset,
    Stage,
)
from geograph_cli.cli.validate import existing_path, output_dir, parse_size, positive
from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.errors import DataError, UsageError

if TYPE_CHECKING:  # torch-heavy modules load when the command runs, not for --help
    from geograph_cli.model.config import DetectorConfig

# What a run folder holds: --overwrite removes a non-empty --out only if it has one of them.
RUN_MARKERS = ("config.json", "last.pt", "best.pt", "log.jsonl", "log.csv")


def detector_config(preset: str, classes: list[str], image_size: str | None,
                    backbone: str | None, fpn_channels: int | None, fpn_cells: int | None,
                    head_repeats: int | None, pretrained: bool) -> DetectorConfig:
    """The detector config from a preset and the options that override it."""
    from geograph_cli.model.config import BackboneConfig, detector_preset

    size = parse_size(image_size) if image_size else None
    cfg = detector_preset(preset, num_classes=len(classes), image_size=size)
    changes: dict[str, object] = {"pretrained": pretrained}
    if backbone:
        try:
            changes["backbone"] = BackboneConfig.from_name(backbone)
        except ValueError as exc:
            raise UsageError(f"--backbone: {exc}") from None
    for name, value in (("fpn_channels", fpn_channels), ("fpn_cells", fpn_cells),
                        ("head_repeats", head_repeats)):
        if value is not None:
            positive(f"--{name.replace('_', '-')}", value)
            changes[name] = value
    return replace(cfg, **changes)


def parse_class_list(text: str, known: list[str]) -> list[str]:
    """--classes a,b -> ['a', 'b'] (sorted, as prepare orders classes); UsageError naming
    a class the data does not have."""
    names = sorted({n.strip() for n in text.split(",") if n.strip()})
    if not names:
        raise UsageError("--classes needs at least one class name")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"--classes: {', '.join(unknown)} not in the data's classes "
                         f"({', '.join(known) or 'none'})")
    return names


def train(
    data: list[Path] = typer.Option(..., "--data", metavar="<path>",
                                    help="Prepared folder (geograph prepare); repeat it to "
                                         "train on several together (e.g. your photos and "
                                         "a synthetic city)."),
    only_classes: str = typer.Option(None, "--classes", metavar="NAME[,NAME...]",
                                     help="Train only these of the data's classes (the rest "
                                          "are background), e.g. --classes tree."),
    out: Path = typer.Option(None, "--out", "-o",
                             help="Run folder for checkpoints and logs (default: runs/train, "
                                  "runs/train2, ... under $GEOGRAPH_RUNS or the working "
                                  "folder)."),
    stage: Stage = typer.Option("all", "--stage",
                                help="all (end to end), detector (alone) or association (GNN "
                                     "+ geo net on the frozen detector of --init-detector)."),
    preset: Preset = typer.Option("cpu", "--preset", help="Detector preset."),
    image_size: str = typer.Option(None, "--image-size", metavar="WIDTHxHEIGHT",
                                   help="Model input WIDTHxHEIGHT, multiples of 128 "
                                        "(default: the preset's, 1024x512 for cpu)."),
    epochs: int = typer.Option(10, "--epochs", help="Passes over the training scenes."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many steps."),
    minutes: float = typer.Option(None, "--minutes", help="Stop after this much wall time."),
    scenes_per_batch: int = typer.Option(2, "--scenes-per-batch", help="Scenes per step."),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate."),
    seed: int = typer.Option(0, "--seed", help="Same seed, same result (on CPU)."),
    workers: int = typer.Option(1, "--workers", help="Image-decoding worker processes."),
    device: DeviceOption = "auto",
    amp: AmpOption = False,
    max_views: int = typer.Option(None, "--views", help="Use at most K views of each scene."),
    metadata: Metadata = typer.Option("relative", "--metadata",
                                      help="Camera metadata in the graph."),
    cluster: Cluster = typer.Option("cannot_link", "--cluster", help="Inference clustering."),
    gnn_hidden: int = typer.Option(128, "--gnn-hidden", help="GNN width."),
    edge_head: EdgeHead = typer.Option("distance", "--edge-head", help="Edge classifier."),
    backbone: str = typer.Option(None, "--backbone", metavar="NAME",
                                 help="Override the preset's backbone."),
    fpn_channels: int = typer.Option(None, "--fpn-channels", help="Override BiFPN width."),
    fpn_cells: int = typer.Option(None, "--fpn-cells", help="Override BiFPN cells."),
    head_repeats: int = typer.Option(None, "--head-repeats", help="Override head depth."),
    pretrained: bool = typer.Option(True, "--pretrained/--no-pretrained",
                                    help="Start the backbone from ImageNet weights."),
    weights: Path = typer.Option(None, "--weights",
                                 help="Backbone weights file (lukemelas or timm naming)."),
    init_detector: Path = typer.Option(None, "--init-detector",
                                       help="Start the detector from a trained run (folder or "
                                            ".pt; 'reference': the packaged model); required by "
                                            "--stage association (a detector-stage run)."),
    no_augment: bool = typer.Option(False, "--no-augment", help="Turn augmentation off."),
    calibrate_edges: bool = typer.Option(
        False, "--calibrate-edges",
        help="Refit the GNN's edge probabilities on val (Platt scaling) at every validation; "
             "see docs/train.md: at the 0.5 threshold it can leave no edge."),
    resume: bool = typer.Option(False, "--resume",
                                help="Continue the run in --out with its own settings "
                                     "(--epochs, --max-steps, --minutes, --workers may change)."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace a non-empty --out that is a run folder."),
    max_pixels: int = typer.Option(DEFAULT_MAX_PIXELS, "--max-pixels",
                                   help="Skip (and count) images over this many pixels, "
                                        "judged from the header before decoding (default "
                                        "100,000,000 = 100 Mpx)."),
) -> None:
    """Train on a prepared dataset's train split, validating on val after every epoch."""
    from geograph_cli.cli.progress import loss_bar
    from geograph_cli.data.combined import combine_datasets, keep_classes
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.export.jsonfile import strict_json
    from geograph_cli.model.checkpoint import LAST_NAME
    from geograph_cli.model.geograph import GeoGraphConfig
    from geograph_cli.runtime import DistributedContext
    from geograph_cli.training.loop import TrainConfig
    from geograph_cli.training.run import TrainJob, train_run
    from geograph_cli.training.samples import AugmentConfig

    for folder in data:
        existing_path("--data", folder)
    for name, value in (("--epochs", epochs), ("--scenes-per-batch", scenes_per_batch),
                        ("--lr", lr), ("--gnn-hidden", gnn_hidden), ("--max-pixels", max_pixels)):
        positive(name, value)
    if workers < 0:
        raise UsageError(f"--workers must not be negative (got {workers})")
    for name, value in (("--max-steps", max_steps), ("--minutes", minutes),
                        ("--views", max_views)):
        if value is not None:
            positive(name, value)
    if stage == "association" and init_detector is None and not resume:
        raise UsageError("--stage association trains on a frozen detector: give --init-detector "
                         "RUN (a --stage detector run)")
    if resume and init_detector:
        raise UsageError("--resume and --init-detector cannot be combined")
    ctx = DistributedContext.from_env()
    if out is None:
        if resume:
            raise UsageError("--resume needs --out RUN (the run to continue)")
        if ctx.world_size > 1:  # the ranks could pick different folders
            raise UsageError("under torchrun give --out RUN (every process writes one run)")
        from geograph_cli.model.runs import next_run_dir

        out = next_run_dir()
        info(f"run folder: {out}")
    if resume and not (out / LAST_NAME).is_file():
        raise UsageError(f"--resume: {out / LAST_NAME} does not exist")
    dataset = combine_datasets([PreparedDataset.open(folder) for folder in data])
    if only_classes is not None:
        dataset = keep_classes(dataset, parse_class_list(only_classes, dataset.classes))
    classes = list(dataset.classes)
    if not classes:
        raise DataError("the dataset has no annotated classes to train on", path=data[0])
    det_cfg = detector_config(preset, classes, image_size, backbone, fpn_channels, fpn_cells,
                              head_repeats, pretrained)
    try:
        model_cfg = GeoGraphConfig(detector=det_cfg, metadata=metadata, cluster=cluster,
                                   gnn_hidden=gnn_hidden, edge_head=edge_head)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    cfg = TrainConfig(stage=stage, epochs=epochs, max_steps=max_steps,
                      time_budget_s=None if minutes is None else minutes * 60.0,
                      scenes_per_batch=scenes_per_batch, lr=lr, seed=seed, workers=workers,
                      max_views=max_views,
                      augment=AugmentConfig.off() if no_augment else AugmentConfig(),
                      calibrate_edges=calibrate_edges)
    if not resume and ctx.is_main:  # only now, with the inputs checked, may --out go
        output_dir(out, overwrite, inputs=(*data, init_detector, weights), markers=RUN_MARKERS,
                   what="run folder")
    logging.basicConfig(format="%(message)s")
    set_verbosity(verbosity())  # the library's log lines follow -q / -v
    job = TrainJob(tuple(data), dataset, out, model_cfg, cfg, device,
                   None if weights is None else str(weights), init_detector, resume,
                   max_pixels=max_pixels, amp=amp)
    result = train_run(job, ctx, progress=loss_bar, note=info, warn=warn)
    if ctx.is_main:
        summary = {"epochs": result.epochs, "steps": result.steps,
                   "seconds": round(result.seconds, 1), "last": result.metrics,
                   "best": result.best, "world_size": ctx.world_size,
                   "rank_fingerprints": result.rank_fingerprints,
                   "skipped_images": result.skipped_images, "run": str(out)}
        stdout.print_json(json.dumps(strict_json(summary), allow_nan=False))
        if result.skipped_images:
            counts = ", ".join(f"{n} {r}" for r, n in result.skipped_images.items())
            warn(f"skipped images (left out of their scenes): {counts}")
    if result.interrupted:
        warn(f"interrupted: saved {out / LAST_NAME}; continue with --resume")
        raise typer.Exit(130)


def register(app: typer.Typer) -> None:
    app.command(
        "train", help=train.__doc__,
        epilog="Example: geograph train --data data/ --epochs 20  (writes runs/train, "
               "runs/train2, ...; -o runs/r1 to name it; "
               "detector only: --stage detector; 2 processes: torchrun --nproc-per-node 2 "
               "-m geograph_cli train -o runs/r1 ...)",
    )(train)
