"""``geograph triangulate``: a map of objects from line-of-bearing observations alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from geograph_cli.bearings.refine import BearingRefineParams
from geograph_cli.bearings.run import LAYERS, triangulate_run
from geograph_cli.bearings.triangulate import NO_OBJECT, BearingParams
from geograph_cli.cli.console import info, stdout
from geograph_cli.cli.validate import existing_path, output_file, positive
from geograph_cli.errors import UsageError
from geograph_cli.export import layer_paths
from geograph_cli.export.jsonfile import write_json
from geograph_cli.metrics.geo import MapMetrics


def metrics_table(metrics: MapMetrics) -> Table:
    """P/R/F1 per distance threshold and the error of the matched objects."""
    table = Table(title=f"map vs truth: {metrics.n_pred} predicted, {metrics.n_true} true "
                        f"objects")
    for name in ("within", "TP", "FP", "FN", "precision", "recall", "F1", "AP"):
        table.add_column(name, justify="right")
    for t in metrics.thresholds:
        table.add_row(f"{t.max_dist_m:g} m", str(t.n_tp), str(t.n_fp), str(t.n_fn),
                      f"{t.precision:.3f}", f"{t.recall:.3f}", f"{t.f1:.3f}",
                      f"{t.average_precision:.3f}")
    e = metrics.error
    table.caption = (f"error of the {e.n} objects matched within {metrics.error_max_dist_m:g} m: "
                     f"mean {e.mean_m:.2f} m, median {e.median_m:.2f} m, p90 {e.p90_m:.2f} m")
    return table


def triangulate(
    bearings: Path = typer.Argument(
        ..., metavar="BEARINGS",
        help="CSV with lat,lon,bearing[,depth][,camera] per observation (bearing in degrees "
             "clockwise from north)."),
    out: Path = typer.Option(..., "--out", "-o",
                             help="Map to write: .gpkg, .geojson, .fgb, .csv or .kml."),
    max_range: float = typer.Option(50.0, "--max-range",
                                    help="Farthest object from a camera (metres)."),
    bearing_sigma: float = typer.Option(1.5, "--bearing-sigma",
                                        help="1-sigma bearing error (degrees)."),
    min_views: int = typer.Option(2, "--min-views", help="Cameras needed for an object."),
    depth_scale: float = typer.Option(
        1.0, "--depth-scale", help="Metres per unit of the depth column (1 if in metres)."),
    single_view: bool = typer.Option(
        False, "--single-view/--no-single-view",
        help="Also place each unused ray that has a depth as a one-view object."),
    refine: bool = typer.Option(
        False, "--refine/--no-refine",
        help="After triangulating, adjust camera positions and bearing offsets jointly with "
             "the objects (cameras = the camera column, or one per distinct position)."),
    gps_sigma: float = typer.Option(
        2.0, "--gps-sigma", help="With --refine: 1-sigma camera position error per axis (m)."),
    heading_sigma: float = typer.Option(
        2.0, "--heading-sigma",
        help="With --refine: 1-sigma error of a camera's bearings as a whole (degrees)."),
    truth: Path | None = typer.Option(
        None, "--truth", help="CSV of true objects (lat and lon columns, any order): print "
                              "precision/recall/F1 at 2, 4 and 8 m."),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the figures as JSON."),
    all_layers: bool = typer.Option(False, "--all-layers",
                                    help="Single-layer formats: one file per layer "
                                         "(<stem>.<layer><suffix>)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Map objects from bearings alone: rays from different cameras crossing in one point."""
    existing_path("BEARINGS", bearings)
    positive("--max-range", max_range)
    positive("--bearing-sigma", bearing_sigma)
    positive("--depth-scale", depth_scale)
    positive("--gps-sigma", gps_sigma)
    positive("--heading-sigma", heading_sigma)
    if min_views < 2:
        raise UsageError(f"--min-views must be at least 2 (got {min_views})")
    for target in layer_paths(out, list(LAYERS), all_layers).values():
        output_file(target, overwrite)
    if truth is not None:
        existing_path("--truth", truth)
    if json_out is not None:
        output_file(json_out, overwrite)
    params = BearingParams(max_range_m=max_range, bearing_sigma_deg=bearing_sigma,
                           min_views=min_views, depth_scale=depth_scale,
                           single_view=single_view)

    refine_params = (BearingRefineParams(gps_sigma_m=gps_sigma, heading_sigma_deg=heading_sigma)
                     if refine else None)
    run = triangulate_run(bearings, out, params, truth, all_layers, overwrite, refine_params)
    table, result, written = run.table, run.mapped.result, run.written
    views = np.bincount(result.n_views, minlength=2)
    info(f"{len(result)} object(s) from {len(table.lat)} observation(s) at "
         f"{len(np.unique(table.camera))} camera(s); "
         f"{int(np.sum(result.assignment != NO_OBJECT))} observation(s) used; "
         f"by views: {', '.join(f'{v}: {c}' for v, c in enumerate(views) if c)}")
    payload: dict = {"bearings": str(bearings), "n_observations": len(table.lat),
                     "n_objects": len(result), "params": vars(params)}
    if run.refined is not None:
        s = run.refined.summary()
        info(f"refined {s['n_cameras_refined']} of {s['n_cameras']} camera(s) (the others "
             f"share no object with another camera and stay put): mean shift "
             f"{s['mean_shift_m']:.2f} m, max {s['max_shift_m']:.2f} m, mean bearing offset "
             f"{s['mean_abs_heading_shift_deg']:.2f} deg, {s['n_moved_beyond_4sigma']} moved "
             f"beyond 4 x --gps-sigma; {s['n_outlier_observations']} outlier observation(s) "
             f"left their object, {s['n_objects_dropped']} object(s) dropped")
        payload["refine"] = {**vars(refine_params), **s}
    info(f"wrote {', '.join(str(p) for p in written)}")
    if run.metrics is not None:
        stdout.print(metrics_table(run.metrics))
        payload["truth"] = str(truth)
        payload["metrics"] = run.metrics.to_dict()
    if json_out is not None:
        write_json(json_out, payload)
        info(f"wrote {json_out}")


def register(app: typer.Typer) -> None:
    app.command(
        "triangulate", help=triangulate.__doc__,
        epilog="Example: geograph triangulate detections.csv --out lights.gpkg --max-range 25 "
               "--truth truth.csv",
    )(triangulate)
