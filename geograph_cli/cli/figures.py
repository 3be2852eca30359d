"""PNG figures that ``geograph eval`` and ``geograph demo`` both write."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from geograph_cli.cli.tables import METHOD_TITLES

if TYPE_CHECKING:  # matplotlib / torch load when a figure is drawn
    from geograph_cli.evaluation.map import MapEvaluation
    from geograph_cli.evaluation.scene import ModelEvaluation


HAVERSINE_PLOTS = ("haversine_error_hist.png", "haversine_pr.png", "haversine_map.png")


MODEL_PLOTS = ("model_error_hist.png", "model_reid_pr.png", "model_map.png",
               "model_objects_per_true.png")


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
    """Geo error histogram, re-ID P/R and objects per true object per method, error map of
    ours."""
    import numpy as np

    from geograph_cli.export.plots import error_histogram, error_map, objects_per_true, pr_curves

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
        objects_per_true({k: np.asarray(ev.objects_of_true) for k, ev in evaluators.items()},
                         plots / MODEL_PLOTS[3], "Predicted objects per true object (scenes)"),
    ]
