"""``geograph map``: a folder of posed images (or a prepared DATA) -> a deduplicated object map."""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from geograph_cli.cli.console import detail, info, quiet, stderr, stdout, warn
from geograph_cli.cli.invocation import command_line
from geograph_cli.cli.options import (
    AmpOption,
    Association,
    Backend,
    Cluster,
    DeviceOption,
    EdgeAggregate,
    EdgeSource,
    ObjectScore,
)
from geograph_cli.cli.progress import Stages
from geograph_cli.cli.tables import map_summary_table, print_table, rank_summary_table
from geograph_cli.cli.validate import existing_path, fraction, positive
from geograph_cli.errors import RunError, UsageError

if TYPE_CHECKING:
    from geograph_cli.mapping.options import MapOptions

MAX_REPEATED_WARNINGS = 20
STDOUT = "-"  # --out -: the objects layer as GeoJSON on stdout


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


def _validate_association(window_radius: float, tile_size: float, tile_margin: float | None,
                          min_views: int, max_nodes: int) -> None:
    positive("--window-radius", window_radius)
    positive("--min-views", min_views)
    positive("--max-nodes", max_nodes)
    if not tile_size >= 0:
        raise UsageError(f"--tile-size must not be negative (got {tile_size})")
    if tile_margin is not None and not tile_margin >= 0:
        raise UsageError(f"--tile-margin must not be negative (got {tile_margin})")


def _auto_or_number(option: str, text: str, what: str,
                    check: Callable[[str, float], None]) -> float | None:
    """An option that takes 'auto' (None) or a number, the number checked by check."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option} must be 'auto' or {what} (got {text!r})") from None
    check(option, value)
    return value


def _min_score(text: str) -> float | None:
    """--min-score as MapOptions.min_score: 'auto' is None, else a number in [0, 1]."""
    return _auto_or_number("--min-score", text, "a number between 0 and 1", fraction)


def _gps_sigma(text: str) -> float | None:
    """--gps-sigma as MapOptions.gps_sigma_m: 'auto' is None, else a positive number."""
    return _auto_or_number("--gps-sigma", text, "a positive number of metres", positive)


def _validate(out: Path, batch_size: int, workers: int, score_thr: float,
              edge_thr: float | None, radius: float | None, views: int | None,
              limit: int | None, merge_radius: float, join_radius: float) -> None:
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
    if not join_radius >= 0:
        raise UsageError(f"--join-radius must not be negative (got {join_radius})")
    from geograph_cli.export.vector import check_suffix

    if str(out) != STDOUT:
        check_suffix(out, "--out")


def _check_stream(all_layers: bool, viz: Path | None, resume: bool) -> None:
    """--out - writes one GeoJSON to stdout: what needs files or a second output is refused."""
    from geograph_cli.runtime import DistributedContext

    for given, option in ((all_layers, "--all-layers"), (viz is not None, "--viz"),
                          (resume, "--resume")):
        if given:
            raise UsageError(f"--out - writes the objects layer to stdout: {option} needs a "
                             "map file (-o trees.gpkg)")
    if DistributedContext.from_env().world_size > 1:
        raise UsageError("--out - writes the objects layer to stdout: under torchrun every "
                         "process has its own stdout; give a map file (-o trees.gpkg)")


@contextmanager
def _stdout_target() -> Iterator[Path]:
    """A GeoJSON path in a fresh temporary folder (the partial results beside it), removed
    afterwards; the map written there is copied to stdout by _send_to_stdout."""
    folder = Path(tempfile.mkdtemp(prefix="geograph-map-"))
    try:
        yield folder / "map.geojson"
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _send_to_stdout(path: Path) -> None:
    """The file's bytes on stdout (GeoJSON is UTF-8, whatever the terminal's encoding)."""
    sys.stdout.flush()
    try:
        with path.open("rb") as src:
            shutil.copyfileobj(src, sys.stdout.buffer)
        sys.stdout.buffer.flush()
    except BrokenPipeError:
        # The reader is gone (| head): nothing more can reach it, not even at exit.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        raise RunError("--out -: stdout was closed before the whole map was written") from None


def _check_targets(out: Path, all_layers: bool, overwrite: bool, resume: bool) -> None:
    """Existing outputs without --overwrite, or partial results without --resume: exit 2."""
    from geograph_cli.export.vector import output_files
    from geograph_cli.mapping.store import holds_interrupted_run, partial_dir

    names = ["objects", "detections", "cameras", "rays"]
    for target in output_files(out, names, all_layers):
        if target.is_dir():
            raise UsageError(f"--out {target} is a folder, not a file")
        if target.exists() and not overwrite:
            raise UsageError(f"--out {target} exists (use --overwrite to replace it)")
    partial = partial_dir(out)
    if resume and not partial.is_dir():
        raise UsageError(f"--resume: {partial} does not exist (nothing to resume)")
    # A folder without a manifest stopped before anything was kept: a fresh run takes it
    # over (the store empties it under its lock), and --resume says there is nothing.
    if holds_interrupted_run(partial) and not resume and not overwrite:
        raise UsageError(f"{partial} holds an interrupted run: --resume to continue it, "
                         "--overwrite to start over")


def map_command(
    src: Path = typer.Argument(..., metavar="SRC",
                               help="Folder of posed JPEG/PNG images, or a prepared DATA."),
    model: Path = typer.Option(None, "--model",
                               help="Run folder (best.pt / last.pt) or a .pt (default: the "
                                    "newest runs/*/best.pt, or $GEOGRAPH_RUNS/*/best.pt; "
                                    "'reference': the packaged model). A "
                                    "detector-only run (train --stage detector) maps by "
                                    "geometry alone."),
    out: Path = typer.Option(Path("map.gpkg"), "--out", "-o",
                             help="Map file: .gpkg (every layer), or .geojson, .fgb, .csv or "
                                  ".kml (objects; --all-layers: a file per layer). '-': the "
                                  "objects as GeoJSON on stdout."),
    device: DeviceOption = "auto",
    amp: AmpOption = False,
    backend: Backend = typer.Option(
        "auto", "--backend",
        help="What runs the detector network (onnxruntime, openvino: the 'fast' extra); "
             "auto: the fastest installed."),
    threads: int = typer.Option(None, "--threads",
                                help="CPU threads for the detector (default: every core)."),
    batch_size: int = typer.Option(4, "--batch-size", help="Images per detector batch."),
    workers: int = typer.Option(1, "--workers", help="Image-decoding worker processes."),
    score_thr: float = typer.Option(0.3, "--score-thr", help="Detection score threshold."),
    edge_thr: float = typer.Option(None, "--edge-thr",
                                   help="Same-object edge threshold (default: 0.25 with "
                                        "windows, the model's with scenes)."),
    radius: float = typer.Option(None, "--radius",
                                 help="Scene radius in metres (default 30; for DATA: regroup)."),
    views: int = typer.Option(None, "--views",
                              help="Images per scene (default 4; for DATA: regroup)."),
    limit: int = typer.Option(None, "--limit", help="Map only the first N images (by id)."),
    class_names: list[str] = typer.Option(None, "--class", metavar="NAME",
                                          help="Only this class (repeatable)."),
    split: str = typer.Option(None, "--split", metavar="SPLIT",
                              help="Only images / scenes of this split."),
    merge_radius: float = typer.Option(1.5, "--merge-radius",
                                       help="Scenes association: same-class scene objects "
                                            "closer than this (metres) are one."),
    join_radius: float = typer.Option(
        2.0, "--join-radius",
        help="After refinement, join objects of one class closer than this (metres) that "
             "are seen together in at most half the images of the smaller: one object "
             "split by association (two things side by side are seen together). 0: off."),
    cluster: Cluster | None = typer.Option(None, "--cluster",
                                           help="Edge clustering (default: the model's)."),
    association: Association = typer.Option(
        "windows", "--association",
        help="windows: every camera with its neighbours within --window-radius, one "
             "clustering over the whole map; scenes: each scene alone, then objects merged "
             "within --merge-radius."),
    window_radius: float = typer.Option(30.0, "--window-radius",
                                        help="Window radius in metres (windows)."),
    edge_aggregate: EdgeAggregate = typer.Option(
        "mean", "--edge-aggregate",
        help="How a pair's scores from several windows combine."),
    association_rounds: int = typer.Option(
        None, "--association-rounds",
        help="Windows: associate again on the cameras refined after each round (default "
             "2, also under torchrun)."),
    tile_size: float = typer.Option(
        0.0, "--tile-size", help="Associate tile by tile, squares of this side in metres "
                                 "(0: the map in one piece)."),
    tile_margin: float = typer.Option(
        None, "--tile-margin", help="Overlap around each tile in metres (default "
                                    "2 x window radius + 40)."),
    min_views: int = typer.Option(2, "--min-views",
                                  help="Drop objects seen in fewer images (1 keeps single "
                                       "views; --min-score still applies)."),
    min_score: str = typer.Option(
        "auto", "--min-score", metavar="auto|SCORE",
        help="Drop objects scoring under this (0 keeps all). auto: under 0.55 x the median "
             "score of the map's objects of their class, so duplicates seen from a few far "
             "views and lone false objects go while the cut follows the detector's own "
             "score level."),
    max_nodes: int = typer.Option(256, "--max-nodes",
                                  help="Most detections in one window or scene."),
    nested_overlap: float = typer.Option(
        0.6, "--nested-overlap",
        help="Drop a box this much inside a stronger box of its class and image "
             "(intersection over its area; 1 keeps all)."),
    edges: EdgeSource = typer.Option(
        "mean", "--edges",
        help="Pair scores from gnn (the model), geometry (per-view positions alone), or "
             "their mean (default) or max. A detector-only run takes geometry for mean and "
             "max, and refuses gnn."),
    refine: bool = typer.Option(
        True, "--refine/--no-refine",
        help="Adjust camera positions and headings jointly with the objects they see."),
    register: bool = typer.Option(
        False, "--register/--no-register",
        help="Before association, move each camera to where its views best meet its "
             "neighbours' (within 3 x --gps-sigma and 2 x --heading-sigma). For GPS errors "
             "of several metres on images not in drive order (no track to smooth): give "
             "them as --gps-sigma / --heading-sigma. On drives, track smoothing does "
             "better (docs/map.md)."),
    smooth_track: bool = typer.Option(
        True, "--smooth-track/--no-smooth-track",
        help="Smooth the GPS fixes along each drive (a straight line through every 5 "
             "consecutive cameras at --gps-sigma 2; 3 at 1, 7 at 4-6) before anything uses "
             "them; the drive order is the images' names where they are one, else rebuilt "
             "from the GPS. Turn it off for positions already good to a metre (surveyed, "
             "Street View)."),
    gps_sigma: str = typer.Option(
        "auto", "--gps-sigma", metavar="auto|METRES",
        help="GPS error of a camera, metres per axis (the track smoothing's window, refine, "
             "--register). auto: read from how the fixes scatter about straight lines "
             "through 5 consecutive cameras of each drive (2 where there are no drives)."),
    heading_sigma: float = typer.Option(
        2.0, "--heading-sigma", help="Compass error of a camera, degrees (refine, --register)."),
    object_score: ObjectScore = typer.Option(
        "evidence", "--object-score",
        help="evidence: detection score x views seen / expected x ray agreement; "
             "detections: the mean detection score."),
    all_layers: bool = typer.Option(False, "--all-layers",
                                    help="Single-layer formats: one file per layer "
                                         "(<stem>.<layer><suffix>)."),
    viz: Path = typer.Option(None, "--viz", help="Folder for one JPEG per scene with boxes "
                                                 "coloured by object."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT."),
    max_pixels: int = typer.Option(100_000_000, "--max-pixels",
                                   help="Skip (and count) images over this many pixels, "
                                        "judged from the header before decoding (default "
                                        "100,000,000 = 100 Mpx)."),
) -> None:
    """Detect, associate and localise objects in every scene, then merge them into one map."""
    _validate(out, batch_size, workers, score_thr, edge_thr, radius, views, limit, merge_radius,
              join_radius)
    _validate_association(window_radius, tile_size, tile_margin, min_views, max_nodes)
    min_score_value = _min_score(min_score)
    if not 0.0 < nested_overlap <= 1.0:
        raise UsageError(f"--nested-overlap must lie in (0, 1] (got {nested_overlap})")
    if association_rounds is not None:
        positive("--association-rounds", association_rounds)
    gps_sigma_value = _gps_sigma(gps_sigma)
    positive("--heading-sigma", heading_sigma)
    existing_path("SRC", src)
    if max_pixels <= 0:
        raise UsageError(f"--max-pixels must be positive (got {max_pixels})")
    streaming = str(out) == STDOUT
    if streaming:
        _check_stream(all_layers, viz, resume)
    else:
        _check_targets(out, all_layers, overwrite, resume)
    if threads is not None:
        positive("--threads", threads)

    if model is None:
        from geograph_cli.model.runs import default_model

        choice = default_model()
        info(choice.note)
        model = choice.path

    from geograph_cli.mapping import options as map_options

    options = map_options.MapOptions(
        batch_size=batch_size, workers=workers, score_thr=score_thr, edge_thr=edge_thr,
        cluster=cluster, merge_radius_m=merge_radius,
        classes=tuple(class_names) if class_names else None, split=split, limit=limit,
        radius_m=radius, views=views, device=device, amp=amp, backend=backend,
        threads=threads, all_layers=all_layers, viz=viz,
        resume=resume, overwrite=overwrite, association=association,
        window_radius_m=window_radius, edge_aggregate=edge_aggregate, tile_size_m=tile_size,
        tile_margin_m=tile_margin, min_views=min_views, min_score=min_score_value,
        join_radius_m=join_radius,
        max_nodes=max_nodes,
        object_score=object_score, refine=refine, edges=edges, nested_overlap=nested_overlap,
        association_rounds=association_rounds, register=register,
        smooth_track=smooth_track, gps_sigma_m=gps_sigma_value,
        heading_sigma_deg=heading_sigma, max_pixels=max_pixels,
        command_line=command_line())
    why_one = options.one_round_reason()
    if association_rounds is not None and association_rounds > 1 and why_one is not None:
        info(f"--association-rounds {association_rounds}: one round runs with {why_one} "
             "(later rounds rescore geometry on refined cameras)")
    why_unused = options.register_unused_reason()
    if register and why_unused is not None:
        info(f"--register: no effect with {why_unused} (it moves the cameras that window "
             "association scores geometry on)")
    if not streaming:
        _map_and_report(src, model, out, options, viz, shown_as=None)
        return
    with _stdout_target() as target:
        _map_and_report(src, model, target, options, viz, shown_as="stdout")
        _send_to_stdout(target)


def _map_and_report(src: Path, model: Path, out: Path, options: MapOptions, viz: Path | None,
                    shown_as: str | None) -> None:
    """The run with its progress on stderr, then its summary. shown_as: the name messages
    give OUT when it is a stand-in (stdout's temporary file): no partial results are
    offered for --resume then, and the summary goes to stderr."""
    from geograph_cli.mapping.distributed import launched_map_run
    from geograph_cli.mapping.run import MapProgress
    from geograph_cli.mapping.store import partial_dir

    warnings = _Warnings()
    stages = Stages()

    class Shown(MapProgress):
        """The library's stages on stderr (cli.progress.Stages)."""

        def begin(self, stage: str, total: int | None = None) -> None:
            stages.start(stage, total)

        def end(self, stage: str, summary: str) -> None:
            stages.finish(summary if shown_as is None else summary.replace(str(out),
                                                                           shown_as))

        def start(self, total: int, done: int) -> None:
            stages.start("detect", total, unit="img", done=done)

        def advance(self, count: int) -> None:
            stages.advance(count)

        def issue(self, message: str) -> None:
            warnings(message)

        def note(self, message: str) -> None:
            info(message)

    try:
        run = launched_map_run(src, model, out, options, Shown())  # torchrun: ranks
    except KeyboardInterrupt:
        stages.close()
        if shown_as is not None:
            warn("interrupted: no map was written")
        else:
            warn(f"interrupted: what was done is kept in {partial_dir(out)}; continue with "
                 "--resume")
        raise typer.Exit(130) from None
    except RunError as exc:
        if shown_as is not None:
            raise RunError(str(exc).replace(str(out), shown_as)) from exc
        from geograph_cli.files import WRITE_FAILED
        from geograph_cli.mapping.store import holds_interrupted_run

        # The map itself could not be written (the disk full): the detections and scenes
        # are kept, so the run need not start over.
        if WRITE_FAILED in str(exc) and "--resume" not in str(exc) \
                and holds_interrupted_run(partial_dir(out)):
            raise RunError(f"{exc}; what was done is kept in {partial_dir(out)}: continue "
                           "with --resume once it can be written") from exc
        raise
    finally:
        stages.close()
    warnings.close()
    if not run.main:  # another rank of a torchrun run: rank 0 prints the summary
        return
    if run.viz_count is not None:
        info(f"wrote {run.viz_count} scene picture(s) to {viz}")
    detail("seconds per stage: " + ", ".join(f"{k} {v:.2f}" for k, v in run.stats.seconds.items()))
    # The summary is a report for a person, not the map: -q drops it, and with the map on
    # stdout it goes to stderr.
    if quiet():
        return
    written = run.written if shown_as is None else [Path(shown_as)]
    if shown_as is not None:
        stderr.print(map_summary_table(run.stats, written))
        return
    stdout.print(map_summary_table(run.stats, written))
    if run.ranks:
        print_table(rank_summary_table(run.ranks))


def register(app: typer.Typer) -> None:
    app.command(
        "map", help=map_command.__doc__,
        epilog="Example: geograph map photos/ -o trees.gpkg  (the newest runs/*/best.pt; "
               "--model runs/r1 to choose)\n\n"
               "GPS off by several metres: geograph map photos/ -o trees.gpkg "
               "--gps-sigma 5 --heading-sigma 5\n\n"
               "Every object, to threshold its score yourself: geograph map photos/ "
               "-o all.gpkg --min-views 1 --min-score 0",
    )(map_command)
