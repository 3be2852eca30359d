"""``geograph map``: a folder of posed images (or a prepared DATA) -> a deduplicated object map."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from geograph_cli.cli.console import info, stderr, stdout, warn
from geograph_cli.cli.validate import existing_path, fraction, positive
from geograph_cli.errors import UsageError

if TYPE_CHECKING:  # torch-heavy modules load when the command runs, not for --help
    from geograph_cli.engine.mapping import MapStats

DEVICES = ("auto", "cpu", "cuda")
CLUSTERS = ("cannot_link", "cc")
MAX_REPEATED_WARNINGS = 20


class _RateColumn(ProgressColumn):
    """Images per second of a task."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-- img/s" if speed is None else f"{speed:.2f} img/s")


class ImageBar:
    """Images done, images/s and ETA on stderr (off when stderr is not a terminal)."""

    def __init__(self, total: int, description: str) -> None:
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            _RateColumn(), TimeElapsedColumn(), TimeRemainingColumn(), console=stderr,
            disable=not stderr.is_terminal)
        self.task = self.progress.add_task(description, total=total)
        self.progress.start()

    def advance(self, count: int) -> None:
        self.progress.update(self.task, advance=count)

    def close(self) -> None:
        self.progress.stop()


class _Warnings:
    """One line per problem, the first few of each kind; the rest counted at the end."""

    def __init__(self) -> None:
        self.seen: dict[str, int] = {}

    def __call__(self, message: str) -> None:
        kind = message.split(": ")[1] if message.count(": ") >= 1 else message
        kind = kind[:40]
        self.seen[kind] = self.seen.get(kind, 0) + 1
        if self.seen[kind] <= MAX_REPEATED_WARNINGS:
            warn(message)

    def close(self) -> None:
        for kind, count in self.seen.items():
            if count > MAX_REPEATED_WARNINGS:
                warn(f"{count - MAX_REPEATED_WARNINGS} more like '{kind}'")


def summary_table(stats: MapStats, out_files: list[Path]) -> Table:
    """The run's counts and the time spent per stage."""
    table = Table(title="geograph map")
    table.add_column("item")
    table.add_column("value", justify="right")
    table.add_row("images", str(stats.images))
    table.add_row("images mapped", str(stats.mapped_images))
    for reason, count in sorted(stats.skipped.items()):
        table.add_row(f"skipped: {reason}", str(count))
    table.add_row("scenes", str(stats.scenes))
    if stats.single_view_scenes:
        table.add_row("scenes of one image", str(stats.single_view_scenes))
    table.add_row("detections", str(stats.detections))
    table.add_row("objects", str(stats.objects))
    table.add_row("mean views per object",
                  "-" if stats.objects == 0 else f"{stats.mean_views:.2f}")
    total = sum(stats.seconds.values())
    for stage, seconds in stats.seconds.items():
        table.add_row(f"time: {stage}", f"{seconds:.1f} s")
    if total > 0 and stats.mapped_images:
        table.add_row("images per second", f"{stats.mapped_images / total:.2f}")
    for path in out_files:
        table.add_row("wrote", str(path))
    return table


def _validate(out: Path, batch_size: int, workers: int, score_thr: float,
              edge_thr: float | None, radius: float | None, views: int | None,
              limit: int | None, merge_radius: float, cluster: str | None, device: str) -> None:
    positive("--batch-size", batch_size)
    if workers < 0:
        raise UsageError(f"--workers must not be negative (got {workers})")
    fraction("--score-thr", score_thr)
    if edge_thr is not None and not 0.0 < edge_thr < 1.0:
        raise UsageError(f"--edge-thr must lie strictly between 0 and 1 (got {edge_thr})")
    for name, value in (("--radius", radius), ("--views", views), ("--limit", limit)):
        if value is not None:
            positive(name, value)
    if not merge_radius >= 0:
        raise UsageError(f"--merge-radius must not be negative (got {merge_radius})")
    if cluster is not None and cluster not in CLUSTERS:
        raise UsageError(f"--cluster must be one of {', '.join(CLUSTERS)} (got {cluster!r})")
    if device not in DEVICES:
        raise UsageError(f"--device must be one of {', '.join(DEVICES)} (got {device!r})")
    if out.suffix.lower() not in (".gpkg", ".geojson"):
        raise UsageError(f"--out {out}: unsupported map format {out.suffix or '(none)'} "
                         "(use .gpkg or .geojson)")


def _check_targets(out: Path, all_layers: bool, overwrite: bool, resume: bool) -> None:
    """Existing outputs without --overwrite, or partial results without --resume: exit 2."""
    from geograph_cli.engine.mapping import partial_dir
    from geograph_cli.export.vector import layer_paths

    names = ["objects", "detections", "cameras", "rays"]
    for target in sorted(set(layer_paths(out, names, all_layers).values())):
        if target.is_dir():
            raise UsageError(f"--out {target} is a folder, not a file")
        if target.exists() and not overwrite:
            raise UsageError(f"--out {target} exists (use --overwrite to replace it)")
    partial = partial_dir(out)
    if resume and not partial.is_dir():
        raise UsageError(f"--resume: {partial} does not exist (nothing to resume)")
    if partial.exists() and not resume and not overwrite:
        raise UsageError(f"{partial} holds an interrupted run: --resume to continue it, "
                         "--overwrite to start over")


def map_command(
    src: Path = typer.Argument(..., help="Folder of posed JPEG/PNG images, or a prepared DATA."),
    model: Path = typer.Option(..., "--model", help="Run folder (best.pt / last.pt) or a .pt."),
    out: Path = typer.Option(Path("map.gpkg"), "--out", help="Map file: .gpkg or .geojson."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    batch_size: int = typer.Option(4, "--batch-size", help="Images per detector batch."),
    workers: int = typer.Option(1, "--workers", help="Image-decoding worker processes."),
    score_thr: float = typer.Option(0.3, "--score-thr", help="Detection score threshold."),
    edge_thr: float = typer.Option(None, "--edge-thr",
                                   help="Same-object edge threshold (default: the model's)."),
    radius: float = typer.Option(None, "--radius",
                                 help="Scene radius in metres (default 30; for DATA: regroup)."),
    views: int = typer.Option(None, "--views",
                              help="Images per scene (default 4; for DATA: regroup)."),
    limit: int = typer.Option(None, "--limit", help="Map only the first N images (by id)."),
    class_names: list[str] = typer.Option(None, "--class",
                                          help="Only this class (repeatable)."),
    split: str = typer.Option(None, "--split", help="Only images / scenes of this split."),
    merge_radius: float = typer.Option(1.5, "--merge-radius",
                                       help="Same-class objects closer than this (metres) "
                                            "are one."),
    cluster: str = typer.Option(None, "--cluster",
                                help="cannot_link or cc (default: the model's)."),
    all_layers: bool = typer.Option(False, "--all-layers",
                                    help="GeoJSON: one file per layer beside OUT."),
    viz: Path = typer.Option(None, "--viz", help="Folder for one JPEG per scene with boxes "
                                                 "coloured by object."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT."),
) -> None:
    """Detect, associate and localise objects in every scene, then merge them into one map."""
    _validate(out, batch_size, workers, score_thr, edge_thr, radius, views, limit, merge_radius,
              cluster, device)
    existing_path("SRC", src)
    _check_targets(out, all_layers, overwrite, resume)

    from geograph_cli.engine import inference as inf
    from geograph_cli.engine import mapping as mp
    from geograph_cli.engine.train import DistributedContext, pick_device
    from geograph_cli.export.vector import write_layers

    dev = pick_device(device, DistributedContext())
    loaded = inf.load_map_model(model, dev)  # checkpoint problems stop here, before any work
    cfg = loaded.model.config
    keep_labels = mp.check_classes(class_names, loaded.classes)
    options = mp.MapOptions(
        batch_size=batch_size, workers=workers, score_thr=score_thr,
        edge_thr=cfg.edge_threshold if edge_thr is None else edge_thr,
        cluster=cfg.cluster if cluster is None else cluster, merge_radius_m=merge_radius,
        classes=tuple(class_names) if class_names else None)
    if dev.type == "cpu":
        inf.set_cpu_threads()

    stats = mp.MapStats()
    warnings = _Warnings()
    t0 = time.perf_counter()
    inputs = mp.read_map_input(src, split, limit, radius, views)
    for note in inputs.notes:
        info(f"note: {note}")
    stats.images = len(inputs.records) + len(inputs.skipped)
    for item in inputs.skipped:
        stats.skipped[mp._skip_reason(item.reason)] += 1
        warnings(f"{item.path}: {item.reason}")
    mp.require_images(inputs, src)
    images = inf.MapImages.from_records(inputs.records, inputs.paths, cfg.detector.image_size)
    stats.add_time("read", time.perf_counter() - t0)

    store = mp.PartialStore(mp.partial_dir(out))
    store.open(mp.run_manifest(loaded.path, images, inputs.scenes, options), resume)
    detector = inf.BatchDetector(loaded.model, score_thr, 0.5, keep_labels)
    bar = ImageBar(len(images), "detect")

    def detect(indices: list[int]):  # type: ignore[no-untyped-def]
        return inf.detect_images(detector, images, indices, batch_size, workers,
                                 options.chunk_images, on_progress=bar.advance,
                                 timer=stats.add_time)

    if resume:
        bar.advance(sum(len(c.done) for c in store.load_detections()))
    try:
        result = mp.run_map(
            images, inputs.scenes, loaded.classes, detect,
            lambda table, frame: inf.ModelEdgeScorer(loaded.model, images, table, frame),
            lambda table, frame: inf.localise_detections(loaded.model, images, table, frame),
            store, options, cfg.detector.fpn_channels, stats, warnings)
    except KeyboardInterrupt:
        bar.close()
        warn(f"interrupted: what was done is kept in {store.root}; continue with --resume")
        raise typer.Exit(130) from None
    finally:
        bar.close()
    for message in mp.single_view_messages(
            [[i for i in s if result.ok_image[i]] for s in inputs.scenes], inputs.scene_names,
            images):
        warnings(message)

    t1 = time.perf_counter()
    written = write_layers(out, mp.map_layers(result), overwrite=overwrite or resume,
                           all_layers=all_layers)
    if viz is not None:
        count = mp.write_map_viz(result, inputs.scenes, inputs.scene_names, viz, warnings)
        info(f"wrote {count} scene picture(s) to {viz}")
    stats.add_time("write", time.perf_counter() - t1)
    store.remove()
    warnings.close()
    stdout.print(summary_table(stats, written))


def register(app: typer.Typer) -> None:
    app.command(
        "map", help=map_command.__doc__,
        epilog="Example: geograph map photos/ --model runs/r1 --out trees.gpkg --workers 2",
    )(map_command)
