"""``geograph eval --model`` as a library: a run on a prepared split, with the baselines.

``evaluate_run`` loads the model (model.loading: a GeoGraph run, or a detector-only run
scored on detection alone, without baselines), scores it on the
split's scenes (evaluation.scene.evaluate_model) and, with baselines, the geometry-only
association of the same detections and, given a second run (trained with --metadata
none), the appearance-only row; "not given" stands for a row without its model.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geograph_cli.errors import RunError
from geograph_cli.evaluation.scene import (
    ModelEvaluation,
    evaluate_model,
    is_detector_only,
    load_eval_model,
)

NOT_GIVEN = "not given"
Update = Callable[[int, int], None]
ProgressFor = Callable[[str], AbstractContextManager[Update | None]]


@dataclass
class EvalRun:
    """Evaluations by method ('ours', 'geometry', 'appearance'), their summaries (a dict of
    figures, or NOT_GIVEN), the model's classes and checkpoint."""

    runs: dict[str, ModelEvaluation]
    summaries: dict[str, dict[str, float] | str]
    classes: list[str]
    path: Path
    device: Any = None  # the torch.device the models ran on
    detector_only: bool = False  # a detector-stage run: detection figures only


def evaluate_run(model: Path, data: Path, split: str | None, views: int | None = None,
                 score_thr: float = 0.3, cluster: str | None = None, baselines: bool = False,
                 appearance_model: Path | None = None, scenes_per_batch: int = 2,
                 edge_thr: float | None = None, progress: ProgressFor | None = None,
                 warn: Callable[[str], None] = print, device: str = "cpu") -> EvalRun:
    """See the module notes; progress(label) is a context giving update(done, total);
    device: a --device value (runtime.pick_device), where the models run."""
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.runtime import pick_device

    progress_for = progress or (lambda label: nullcontext(None))
    dev = pick_device(device)
    dataset = PreparedDataset.open(data)
    loaded = load_eval_model(model, dev)
    detector_only = is_detector_only(loaded)
    if detector_only and baselines:
        warn(f"{model}: a detector-only run has no association to compare; --baselines "
             "left out, detection scored alone")
        baselines = False
    elif detector_only:
        warn(f"{model}: a detector-only run: detection scored alone (re-identification and "
             "geo-localisation need a run trained with --stage all or association)")
    common = {"split": split, "views": views, "score_thr": score_thr, "cluster": cluster,
              "scenes_per_batch": scenes_per_batch, "edge_thr": edge_thr}
    with progress_for("eval") as update:
        ours = evaluate_model(loaded, dataset, progress=update, geometry=baselines, **common)
    runs: dict[str, ModelEvaluation] = {"ours": ours}
    summaries: dict[str, dict[str, float] | str] = {}
    if baselines:
        runs["geometry"] = ours
        summaries["geometry"] = ours.evaluators["geometry"].summary()
        if appearance_model is None:
            summaries["appearance"] = NOT_GIVEN
        else:
            other = load_eval_model(appearance_model, dev)
            if is_detector_only(other):
                raise RunError(f"{appearance_model}: a detector-only run has no association "
                               "(train the appearance model with --metadata none)")
            if other.config.metadata != "none":
                warn(f"{appearance_model}: trained with --metadata {other.config.metadata}, "
                     "so its row uses camera metadata too (train with --metadata none)")
            with progress_for("appearance") as update:
                app = evaluate_model(other, dataset, progress=update, **common)
            app.evaluators["appearance"] = app.evaluators.pop("ours")
            runs["appearance"] = app
            summaries["appearance"] = app.evaluators["appearance"].summary()
    summaries["ours"] = ours.evaluators["ours"].summary()
    return EvalRun(runs, summaries, loaded.classes, loaded.path, dev, detector_only)
