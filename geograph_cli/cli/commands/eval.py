"""``geograph eval``: the paper's metrics for a map file and/or a trained model on a split."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.console import Console
from rich.table import Table

from geograph_cli.cli.console import info, stderr, stdout, warn
from geograph_cli.cli.validate import existing_path, output_file, positive
from geograph_cli.errors import UsageError
from geograph_cli.export.jsonfile import write_json

if TYPE_CHECKING:  # torch / geopandas load when the command runs, not for --help
    from geograph_cli.engine.evaluate import LoadedModel, MapEvaluation, ModelEvaluation

CLUSTERS = ("cannot_link", "cc")
METHOD_TITLES = {"geometry": "geometry only", "appearance": "appearance only",
                 "ours": "GeoGraph (ours)"}
HAVERSINE_PLOTS = ("haversine_error_hist.png", "haversine_pr.png", "haversine_map.png")
MODEL_PLOTS = ("model_error_hist.png", "model_reid_pr.png", "model_map.png")
NOT_GIVEN = "not given"
# Piped output has no terminal width; rich would squeeze the tables into 80 columns.
PIPE_WIDTH = 160


def print_table(table: Table) -> None:
    """A table on stdout, at full width when stdout is not a terminal."""
    if stdout.is_terminal:
        stdout.print(table)
    else:  # rich caps print(width=) at the console's width, so a wider console it is
        Console(width=PIPE_WIDTH, soft_wrap=True, highlight=False).print(table)


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def map_table(ev: MapEvaluation, title: str) -> Table:
    """P/R/F1 and AP by score per distance threshold, with the error in the caption."""
    m = ev.metrics
    table = Table(title=f"{title}: {m.n_pred} predicted, {m.n_true} true objects "
                        f"({m.n_difficult} difficult, ignored)")
    for name in ("within", "TP", "FP", "FN", "precision", "recall", "F1", "AP"):
        table.add_column(name, justify="right")
    for t in m.thresholds:
        table.add_row(f"{t.max_dist_m:g} m", str(t.n_tp), str(t.n_fp), str(t.n_fn),
                      _fmt(t.precision), _fmt(t.recall), _fmt(t.f1), _fmt(t.average_precision))
    e = m.error
    table.caption = (f"geo error of the {e.n} objects matched within {m.error_max_dist_m:g} m: "
                     f"mean {_fmt(e.mean_m, 2)} m, median {_fmt(e.median_m, 2)} m, "
                     f"p90 {_fmt(e.p90_m, 2)} m")
    return table


def methods_table(methods: dict[str, dict[str, float] | str], views: int | None,
                  title: str) -> Table:
    """One row per method, like the paper's Table 1 (plus Table 2's edge P/R/F1)."""
    table = Table(title=title)
    for name in ("method", "views", "det mAP", "re-ID mAP", "edge P", "edge R", "edge F1",
                 "group F1", "geo MAE m", "median m", "p90 m", "objects"):
        table.add_column(name, justify="left" if name == "method" else "right")
    for key in ("geometry", "appearance", "ours"):
        if key not in methods:
            continue
        row = methods[key]
        label = METHOD_TITLES[key]
        view_text = "all" if views is None else str(views)
        if isinstance(row, str):
            table.add_row(label, view_text, *([row] + ["-"] * 9))
            continue
        table.add_row(label, view_text, _fmt(row["det_map"]), _fmt(row["reid_map"]),
                      _fmt(row["edge_precision"]), _fmt(row["edge_recall"]),
                      _fmt(row["edge_f1"]), _fmt(row["cluster_f1"]),
                      _fmt(row["geo_mae_m"], 2),
                      _fmt(row["geo_median_m"], 2), _fmt(row["geo_p90_m"], 2),
                      str(int(row["geo_matched"])))
    table.caption = ("group F1: cross-view pairs of matched detections that the final objects "
                     "put together, against the pairs of one true object")
    if "geometry" in methods:
        table.caption += ("; geometry only: GeoGraph's detections clustered by their bearings "
                          "and flat-ground ranges (no appearance); edge score 0.5 + 0.5q inside "
                          "a cluster, 0.49q outside, q = exp(-d^2 / 2(5 m)^2) of the "
                          "detections' ground points")
    return table


def class_table(summary: dict[str, float], classes: list[str]) -> Table:
    """Detection AP@0.5 per class."""
    table = Table(title="detection AP@0.5 per class")
    table.add_column("class")
    table.add_column("AP", justify="right")
    for name in classes:
        table.add_row(name, _fmt(summary.get(f"det_ap_{name}", float("nan"))))
    return table


def haversine_plots(ev: MapEvaluation, plots: Path) -> list[Path]:
    """Error histogram, P/R curves per threshold and the error map of a map evaluation."""
    from geograph_cli.export.plots import error_histogram, error_map, matched_pairs, pr_curves

    m = ev.matching
    pairs = matched_pairs(m.pred_true, m.pred_status)
    return [
        error_histogram({f"within {m.max_dist_m:g} m": m.tp_distances_m},
                        plots / HAVERSINE_PLOTS[0]),
        pr_curves({f"within {t:g} m (AP {c.average_precision:.3f})": (c.recall, c.precision)
                   for t, c in ev.curves.items()}, plots / HAVERSINE_PLOTS[1],
                  "Map precision / recall by score"),
        error_map(ev.truth.lat, ev.truth.lon, ev.pred.lat, ev.pred.lon, pairs,
                  plots / HAVERSINE_PLOTS[2], ev.truth.difficult,
                  f"Predicted vs true objects (matched within {m.max_dist_m:g} m)"),
    ]


def model_plots(runs: dict[str, ModelEvaluation], plots: Path) -> list[Path]:
    """Geo error histogram and re-ID P/R per method, error map of ours."""
    import numpy as np

    from geograph_cli.export.plots import error_histogram, error_map, pr_curves

    evaluators = {METHOD_TITLES[k]: r.evaluators[k] for k, r in runs.items()}
    curves = {}
    for label, ev in evaluators.items():
        precision, recall = ev.edge_curve()
        curves[label] = (recall, precision)
    pairs = np.asarray(runs["ours"].evaluators["ours"].geo_pairs, dtype=float).reshape(-1, 4)
    index = np.arange(len(pairs))
    return [
        error_histogram({k: np.asarray(ev.geo_errors_m) for k, ev in evaluators.items()},
                        plots / MODEL_PLOTS[0], "Geo-localisation error per scene object"),
        pr_curves(curves, plots / MODEL_PLOTS[1], "Re-identification precision / recall"),
        error_map(pairs[:, 2], pairs[:, 3], pairs[:, 0], pairs[:, 1],
                  np.column_stack([index, index]), plots / MODEL_PLOTS[2],
                  title="GeoGraph objects vs the true objects they stand for"),
    ]


def run_haversine(pred: Path, truth: Path, split: str | None, max_dist: float
                  ) -> MapEvaluation:
    """Read a map and the split's true objects and score the map."""
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.engine.evaluate import evaluate_map, read_map_objects, truth_objects

    predicted = read_map_objects(pred)
    truth_set = truth_objects(PreparedDataset.open(truth), split)
    thresholds = tuple(sorted({2.0, 4.0, 8.0, float(max_dist)}))
    return evaluate_map(predicted, truth_set, thresholds, max_dist)


def _progress_evaluate(loaded: LoadedModel, dataset: Any, label: str, **kwargs: Any
                       ) -> ModelEvaluation:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from geograph_cli.engine.evaluate import evaluate_model

    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), console=stderr,
                  transient=True, disable=not stderr.is_terminal) as bar:
        task = bar.add_task(label, total=None)
        return evaluate_model(loaded, dataset, progress=lambda done, total: bar.update(
            task, completed=done, total=total), **kwargs)


def run_model(model: Path, data: Path, split: str | None, views: int | None,
              score_thr: float, cluster: str | None, baselines: bool,
              appearance_model: Path | None, scenes_per_batch: int = 2,
              edge_thr: float | None = None
              ) -> tuple[dict[str, ModelEvaluation], dict[str, dict[str, float] | str],
                         list[str]]:
    """Evaluate the model (and baselines) -> runs by method, summaries by method, classes."""
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.engine.evaluate import load_geograph_model

    dataset = PreparedDataset.open(data)
    loaded = load_geograph_model(model)
    common = {"split": split, "views": views, "score_thr": score_thr, "cluster": cluster,
              "scenes_per_batch": scenes_per_batch, "edge_thr": edge_thr}
    ours = _progress_evaluate(loaded, dataset, "eval", geometry=baselines, **common)
    runs: dict[str, ModelEvaluation] = {"ours": ours}
    summaries: dict[str, dict[str, float] | str] = {}
    if baselines:
        runs["geometry"] = ours
        summaries["geometry"] = ours.evaluators["geometry"].summary()
        if appearance_model is None:
            summaries["appearance"] = NOT_GIVEN
        else:
            other = load_geograph_model(appearance_model)
            if other.config.metadata != "none":
                warn(f"{appearance_model}: trained with --metadata {other.config.metadata}, "
                     "so its row uses camera metadata too (train with --metadata none)")
            app = _progress_evaluate(other, dataset, "appearance", **common)
            app.evaluators["appearance"] = app.evaluators.pop("ours")
            runs["appearance"] = app
            summaries["appearance"] = app.evaluators["appearance"].summary()
    summaries["ours"] = ours.evaluators["ours"].summary()
    info(f"evaluated {loaded.source} on {ours.n_scenes} scene(s), {ours.n_views} view(s) of "
         f"split {split or 'all'}")
    return runs, summaries, loaded.classes


def eval_command(
    haversine: Path = typer.Option(None, "--haversine",
                                   help="Predicted map (.gpkg objects layer or .geojson) with a "
                                        "score column, scored against --truth."),
    truth: Path = typer.Option(None, "--truth",
                               help="Prepared folder holding the true objects (default --data)."),
    model: Path = typer.Option(None, "--model", help="Run folder or checkpoint to evaluate."),
    data: Path = typer.Option(None, "--data", help="Prepared folder to run --model on."),
    split: str = typer.Option("test", "--split", help="Split to score ('all' for every image)."),
    max_dist: float = typer.Option(4.0, "--max-dist",
                                   help="Match radius (metres) for the map's geo error."),
    views: int = typer.Option(None, "--views", help="Cut each scene to its first K views."),
    cluster: str = typer.Option(None, "--cluster",
                                help="Edge clustering: cannot_link or cc (default: the model's)."),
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
    if haversine is None and model is None:
        raise UsageError("give --haversine PRED.gpkg (a map) and/or --model RUN (a model)")
    if haversine is not None:
        existing_path("--haversine", haversine)
        truth = truth or data
        if truth is None:
            raise UsageError("--haversine needs --truth DATA (the prepared dataset)")
        existing_path("--truth", truth)
    if model is not None:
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
    if cluster is not None and cluster not in CLUSTERS:
        raise UsageError(f"--cluster must be one of {', '.join(CLUSTERS)} (got {cluster!r})")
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
    split_name = None if split == "all" else split

    payload: dict[str, Any] = {"split": split}
    written: list[Path] = []
    if haversine is not None:
        ev = run_haversine(haversine, truth, split_name, max_dist)
        print_table(map_table(ev, f"map {haversine.name} vs split {split}"))
        payload["haversine"] = {"pred": str(haversine), "truth": str(truth),
                                **ev.metrics.to_dict()}
        if plots is not None:
            written += haversine_plots(ev, plots)
    if model is not None:
        runs, summaries, classes = run_model(model, data, split_name, views, score_thr, cluster,
                                             baselines, appearance_model, scenes_per_batch,
                                             edge_thr)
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


def register(app: typer.Typer) -> None:
    app.command(
        "eval", help=eval_command.__doc__,
        epilog="Example: geograph eval --haversine trees.gpkg --truth data/ --split test  |  "
               "geograph eval --model runs/r1 --data data/ --views 2 --baselines --plots figs/",
    )(eval_command)
