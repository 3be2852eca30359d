"""Rich tables that more than one command prints: map summaries, eval results."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from geograph_cli.cli.console import stdout

if TYPE_CHECKING:  # torch / geopandas load when a command runs, not for --help
    from geograph_cli.evaluation.map import MapEvaluation
    from geograph_cli.mapping.options import MapStats
    from geograph_cli.metrics.geo import MapMetrics


METHOD_TITLES = {"geometry": "geometry only", "appearance": "appearance only",
                 "ours": "GeoGraph (ours)"}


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
                        f"({m.n_difficult} difficult, ignored); "
                        f"{_fmt(m.objects_per_true, 2)} objects per true object, "
                        f"{m.duplicates} true objects with duplicates within "
                        f"{m.duplicate_max_dist_m:g} m")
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


def comparison_table(summaries: dict[str, dict[str, float] | str],
                     maps: dict[str, MapEvaluation], title: str) -> Table:
    """GeoGraph beside the geometry-only baseline: the scenes' group F1 and re-ID mAP, and
    each method's map against the truth (objects per true object, F1 at 2 and 4 m, error)."""
    table = Table(title=title)
    for name in ("method", "group F1", "re-ID mAP", "map objects", "per true", "P@4 m",
                 "R@4 m", "F1@4 m", "F1@2 m", "map MAE m"):
        table.add_column(name, justify="left" if name == "method" else "right")
    for key in ("ours", "geometry"):
        scene = summaries.get(key)
        scene = scene if isinstance(scene, dict) else {}
        cells = [_fmt(scene.get("cluster_f1")), _fmt(scene.get("reid_map"))]
        if key in maps:
            m = maps[key].metrics
            at4, at2 = m.at(4.0), m.at(2.0)
            cells += [str(m.n_pred), _fmt(m.objects_per_true, 2), _fmt(at4.precision),
                      _fmt(at4.recall), _fmt(at4.f1), _fmt(at2.f1), _fmt(m.error.mean_m, 2)]
        else:
            cells += ["-"] * 7
        table.add_row(METHOD_TITLES[key], *cells)
    table.caption = ("one model, one detector: group F1 and re-ID mAP over the dataset's scenes "
                     "(geometry only: the detections clustered by bearings and flat-ground "
                     "ranges); the maps over the whole city (geometry only: geograph map "
                     "--edges geometry, edge scores from geometry alone, the GNN unused)")
    return table


def map_class_table(per_class: dict[str, MapMetrics], max_dist_m: float) -> Table:
    """A map's figures per class: objects, true objects, F1 per threshold, mean error."""
    first = next(iter(per_class.values()))
    table = Table(title="per class (objects matched within their class)")
    for name in ("class", "predicted", "true", *(f"F1 {t.max_dist_m:g} m"
                                                 for t in first.thresholds),
                 f"mean error (within {max_dist_m:g} m)"):
        table.add_column(name, justify="left" if name == "class" else "right")
    for name, m in per_class.items():
        table.add_row(name, str(m.n_pred), str(m.n_true - m.n_difficult),
                      *(_fmt(t.f1) for t in m.thresholds), f"{_fmt(m.error.mean_m, 2)} m")
    return table


def class_table(summary: dict[str, float], classes: list[str]) -> Table:
    """Detection AP@0.5 per class."""
    table = Table(title="detection AP@0.5 per class")
    table.add_column("class")
    table.add_column("AP", justify="right")
    for name in classes:
        table.add_row(name, _fmt(summary.get(f"det_ap_{name}", float("nan"))))
    return table
def map_summary_table(stats: MapStats, out_files: list[Path]) -> Table:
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
    if stats.joined_objects:
        table.add_row("joined: split objects", f"{stats.joined_objects} "
                      f"({stats.join_released} detection(s) left)")
    if stats.few_views_dropped:
        table.add_row("dropped: too few views", str(stats.few_views_dropped))
    if stats.score_cut:
        table.add_row("dropped: under the score cut",
                      f"{stats.low_score_dropped} (cut {stats.score_cut_text()})")
    table.add_row("mean views per object",
                  "-" if stats.objects == 0 else f"{stats.mean_views:.2f}")
    if stats.smoothed:  # --smooth-track
        table.add_row("track: cameras smoothed", str(stats.smoothed))
        table.add_row("track: mean camera move", f"{stats.smooth_shift_m:.2f} m")
    if stats.registered:  # --register
        table.add_row("register: cameras registered", str(stats.registered))
        table.add_row("register: mean camera move", f"{stats.register_shift_m:.2f} m")
    if not math.isnan(stats.camera_shift_m):  # the map was refined
        table.add_row("refine: mean camera shift", f"{stats.camera_shift_m:.2f} m")
        table.add_row("refine: detections left their object", str(stats.refine_outliers))
        table.add_row("refine: cameras moved > 4 sigma", str(stats.refine_moved_beyond_4sigma))
    total = sum(stats.seconds.values())
    for stage, seconds in stats.seconds.items():
        table.add_row(f"time: {stage}", f"{seconds:.1f} s")
    if total > 0 and stats.mapped_images:
        table.add_row("images per second", f"{stats.mapped_images / total:.2f}")
    for path in out_files:
        table.add_row("wrote", str(path))
    return table


def rank_summary_table(ranks: list[Any]) -> Table:
    """Under torchrun: what each rank did (mapping.distributed.RankReport each)."""
    table = Table(title="geograph map: ranks")
    for name in ("rank", "tiles", "images read", "in own cores", "detected now", "detections",
                 "objects sent", "sent KiB", "labels KiB", "read s", "detect s",
                 "associate s", "refine s"):
        table.add_column(name, justify="right")
    for r in ranks:
        table.add_row(str(r.rank), str(r.tiles), str(r.images), str(r.owned_images),
                      str(r.detected), str(r.detections), str(r.objects),
                      f"{r.sent_bytes / 1024:.1f}", f"{r.label_bytes / 1024:.1f}",
                      *(f"{r.seconds.get(k, 0.0):.1f}"
                        for k in ("read", "detect", "associate", "refine")))
    return table
