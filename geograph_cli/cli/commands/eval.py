"""``geograph eval``: the paper's metrics for a map file and/or a trained model on a split."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from geograph_cli.cli.console import info, warn
from geograph_cli.cli.figures import HAVERSINE_PLOTS, MODEL_PLOTS, haversine_plots, model_plots
from geograph_cli.cli.options import Cluster, DeviceOption
from geograph_cli.cli.tables import (
    class_table,
    map_class_table,
    map_table,
    methods_table,
    print_table,
)
from geograph_cli.cli.validate import existing_path, output_file, positive
from geograph_cli.errors import UsageError
from geograph_cli.export.jsonfile import write_json


def eval_command(
    haversine: Path = typer.Option(None, "--haversine",
                                   help="Predicted map (.gpkg objects layer or .geojson) with a "
                                        "score column, scored against --truth."),
    truth: Path = typer.Option(None, "--truth",
                               help="Prepared folder holding the true objects (default --data)."),
    ignore: Path = typer.Option(
        None, "--ignore",
        help="With --haversine: a CSV (lat, lon) of places where objects stand without a "
             "label; predictions there count as neither true nor false. A synth city's "
             "truth/objects.csv works as it is (its rows with labelled 0)."),
    any_class: bool = typer.Option(
        False, "--any-class",
        help="With --haversine: match map objects to true objects whatever their class "
             "(default: within each class, when the map has a class column)."),
    model: Path = typer.Option(None, "--model",
                               help="Run folder or checkpoint to evaluate ('reference': the "
                                    "packaged model; without --model and --haversine: the "
                                    "newest runs/*/best.pt, as map)."),
    data: Path = typer.Option(None, "--data", help="Prepared folder to run --model on."),
    device: DeviceOption = "auto",
    split: str = typer.Option(None, "--split", metavar="SPLIT",
                              help="Split to score ('all' for every image; default: the "
                                   "split a .gpkg map was made from, else test)."),
    max_dist: float = typer.Option(4.0, "--max-dist",
                                   help="Match radius (metres) for the map's geo error."),
    views: int = typer.Option(None, "--views", help="Cut each scene to its first K views."),
    cluster: Cluster | None = typer.Option(None, "--cluster",
                                           help="Edge clustering (default: the model's)."),
    score_thr: float = typer.Option(0.3, "--score-thr",
                                    help="Detection score kept for re-ID and geo error."),
    edge_thr: float = typer.Option(None, "--edge-thr",
                                   help="Same-object edge threshold for clustering and the "
                                        "re-ID metrics (default: the model's, 0.5)."),
    baselines: bool = typer.Option(False, "--baselines",
                                   help="Add the geometry-only and appearance-only rows."),
    appearance_model: Path = typer.Option(None, "--appearance-model",
                                          help="A run trained with --metadata none (the "
                                               "appearance-only row)."),
    scenes_per_batch: int = typer.Option(2, "--scenes-per-batch", help="Scenes per forward."),
    json_out: Path = typer.Option(None, "--json", help="Also write every figure as JSON."),
    plots: Path = typer.Option(None, "--plots", help="Folder for PNG figures."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
) -> None:
    """Score a map (--haversine) and/or a model (--model) with the paper's metrics."""
    if haversine is None and model is None and data is None:
        raise UsageError("give --haversine PRED.gpkg --truth DATA (a map) and/or --data DATA "
                         "(a model: --model RUN, default the newest run)")
    if ignore is not None and haversine is None:
        raise UsageError("--ignore goes with --haversine (it marks places on a map)")
    if any_class and haversine is None:
        raise UsageError("--any-class goes with --haversine (it is how a map is matched)")
    if haversine is None and model is None:
        from geograph_cli.model.runs import default_model

        choice = default_model()
        info(choice.note)
        model = choice.path
    if haversine is not None:
        existing_path("--haversine", haversine)
        truth = truth or data
        if truth is None:
            raise UsageError("--haversine needs --truth DATA (the prepared dataset)")
        existing_path("--truth", truth)
    if ignore is not None:
        existing_path("--ignore", ignore)
    if model is not None:
        from geograph_cli.model.checkpoint import REFERENCE_WORD

        if str(model) != REFERENCE_WORD:
            existing_path("--model", model)
        if data is None:
            raise UsageError("--model needs --data DATA (the prepared dataset)")
        existing_path("--data", data)
    elif baselines or appearance_model is not None or views is not None:
        raise UsageError("--baselines, --appearance-model and --views need --model")
    if appearance_model is not None:
        existing_path("--appearance-model", appearance_model)
        baselines = True
    positive("--max-dist", max_dist)
    positive("--scenes-per-batch", scenes_per_batch)
    if views is not None:
        positive("--views", views)
    if not 0.0 <= score_thr < 1.0:
        raise UsageError(f"--score-thr must lie in [0, 1) (got {score_thr})")
    if edge_thr is not None and not 0.0 < edge_thr < 1.0:
        raise UsageError(f"--edge-thr must lie in (0, 1) (got {edge_thr})")
    if model is None and edge_thr is not None:
        raise UsageError("--edge-thr needs --model")
    if json_out is not None:
        output_file(json_out, overwrite)
    if plots is not None:
        if plots.exists() and not plots.is_dir():
            raise UsageError(f"--plots {plots} exists and is not a folder")
        names = (HAVERSINE_PLOTS if haversine else ()) + (MODEL_PLOTS if model else ())
        for name in names:
            output_file(plots / name, overwrite)
    if split is None:
        split = _default_split(haversine)
    split_name = None if split == "all" else split

    payload: dict[str, Any] = {"split": split}
    written: list[Path] = []
    if haversine is not None:
        from geograph_cli.evaluation.map import evaluate_map_file

        ev = evaluate_map_file(haversine, truth, split_name, max_dist, ignore, any_class,
                               warn=warn)
        title = f"map {haversine.name} vs split {split}"
        if not ev.by_class:
            title += " (any class)"
        if ignore is not None:
            title += (f" ({ev.ignored_positions} unlabelled position(s) of {ignore.name} "
                      "near it ignored)")
        print_table(map_table(ev, title))
        if ev.per_class:
            print_table(map_class_table(ev.per_class, max_dist))
        payload["haversine"] = {"pred": str(haversine), "truth": str(truth),
                                "by_class": ev.by_class, **ev.metrics.to_dict()}
        if ev.per_class:
            payload["haversine"]["classes"] = {name: m.to_dict()
                                               for name, m in ev.per_class.items()}
        if ignore is not None:
            payload["haversine"] |= {"ignore": str(ignore),
                                     "ignored_positions": ev.ignored_positions}
        if plots is not None:
            written += haversine_plots(ev, plots)
    if model is not None:
        from geograph_cli.cli.progress import count_bar
        from geograph_cli.evaluation.run import evaluate_run

        done = evaluate_run(model, data, split_name, views, score_thr, cluster, baselines,
                            appearance_model, scenes_per_batch, edge_thr, count_bar, warn,
                            device)
        runs, summaries, classes = done.runs, done.summaries, done.classes
        first = runs["ours"]
        info(f"evaluated {done.path} on {first.n_scenes} scene(s), {first.n_views} view(s) "
             f"of split {split_name or 'all'} on {done.device}")
        print_table(methods_table(summaries, views, f"{model} on split {split}"))
        ours = summaries["ours"]
        if isinstance(ours, dict):
            print_table(class_table(ours, classes))
        payload["model"] = {"run": str(model), "data": str(data), "views": views,
                            "score_thr": score_thr, "edge_thr": edge_thr, "cluster": cluster,
                            "scenes": runs["ours"].n_scenes, "methods": summaries}
        if plots is not None:
            written += model_plots(runs, plots)
    if json_out is not None:
        write_json(json_out, payload)
        written.append(json_out)
    if written:
        info(f"wrote {', '.join(str(p) for p in written)}")


def _default_split(haversine: Path | None) -> str:
    """--split left out: a map's own split (its GeoPackage meta), else 'test'."""
    if haversine is not None and haversine.is_file():
        from geograph_cli.evaluation.map import map_split

        own = map_split(haversine)
        if own is not None:
            info(f"scoring split {own!r}, the one {haversine.name} was made from "
                 "(--split to choose)")
            return own
    return "test"


def register(app: typer.Typer) -> None:
    app.command(
        "eval", help=eval_command.__doc__,
        epilog="Example: geograph eval --haversine trees.gpkg --truth data/ --split test  |  "
               "geograph eval --haversine signs.gpkg --truth data/ (several classes: matched "
               "within each, a table per class)  |  "
               "geograph eval --data data/ --views 2 --baselines --plots figs/ (the newest "
               "run; --model runs/r1 to choose)",
    )(eval_command)
