"""``geograph prepare``: read a dataset (Pasadena VOC, COCO, YOLO, image folder) into
DATA/index.gpkg."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer
from rich.table import Table

from geograph_cli.cli.console import info, stdout, warn
from geograph_cli.cli.progress import Stages
from geograph_cli.cli.validate import existing_path, positive
from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS, ReadLimits
from geograph_cli.data.prepare import FORMATS, PrepareSummary, prepare_dataset

MAX_WARNINGS = 20  # per-item warnings shown; the rest are only counted in the table


def summary_table(summary: PrepareSummary) -> Table:
    """The prepare summary as a two-column rich table."""
    table = Table(title=f"prepared {summary.source.name} ({summary.fmt}) -> {summary.out}")
    table.add_column("item")
    table.add_column("value", justify="right")
    table.add_row("images", str(summary.images))
    table.add_row("annotations", str(summary.annotations))
    table.add_row("instances", str(summary.instances))
    views = (f"{summary.views_min} / {summary.views_median:g} / {summary.views_max}"
             if summary.instances else "-")
    table.add_row("views per instance (min / median / max)", views)
    table.add_row("scenes", str(summary.scenes))
    table.add_row("classes", ", ".join(summary.classes) or "-")
    for reason, count in summary.skipped.items():
        table.add_row(f"skipped: {reason}", str(count))
    if not summary.skipped:
        table.add_row("skipped", "0")
    return table


def prepare(
    src: Path = typer.Argument(..., metavar="SRC", help="Dataset folder to read."),
    out: Path = typer.Option(..., "--out", "-o", help="Prepared folder to write (DATA/)."),
    fmt: Literal[FORMATS] = typer.Option(  # type: ignore[valid-type]
        "auto", "--format", "-f", help="Input layout (auto: found from the folder)."),
    strict: bool = typer.Option(False, "--strict",
                                help="Stop (exit 1) at the first bad item instead of skipping it."),
    copy: bool = typer.Option(False, "--copy", help="Copy images into DATA/images/."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace a non-empty DATA/ that is a prepared dataset."),
    max_pixels: int = typer.Option(DEFAULT_MAX_PIXELS, "--max-pixels",
                                   help="Skip images whose header claims more pixels "
                                        "(width x height; default 100,000,000 = 100 Mpx)."),
    allow_absolute_paths: bool = typer.Option(
        False, "--allow-absolute-paths",
        help="Accept absolute image paths in annotations, and paths or symlinks that lead "
             "outside SRC (off: every image must lie inside SRC)."),
) -> None:
    """Read a dataset into one prepared folder: DATA/index.gpkg (cameras, annotations, scenes)."""
    existing_path("SRC", src)
    positive("--max-pixels", max_pixels)
    limits = ReadLimits(max_pixels=max_pixels, allow_absolute_paths=allow_absolute_paths)
    stages = Stages()
    try:
        summary = prepare_dataset(src, out, fmt=fmt, strict=strict, copy=copy,
                                  overwrite=overwrite, limits=limits, progress=stages)
    finally:
        stages.close()
    for item in summary.skipped_items[:MAX_WARNINGS]:
        warn(f"skipped {item.path}: {item.reason}")
    if len(summary.skipped_items) > MAX_WARNINGS:
        warn(f"... and {len(summary.skipped_items) - MAX_WARNINGS} more skipped item(s)")
    for note in summary.notes:
        info(f"note: {note}")
    stdout.print(summary_table(summary))


def register(app: typer.Typer) -> None:
    app.command(
        "prepare", help=prepare.__doc__,
        epilog="Example: geograph prepare pasadena/ --out data/ --format pasadena",
    )(prepare)
