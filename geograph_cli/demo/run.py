"""``geograph demo`` as a library: the whole job on a small synthetic city, in minutes.

Two ways, both on a fresh city the model never saw:

- with a model (``run_demo(out, cfg, log, model=...)``; the CLI passes the packaged
  reference model by default): synth -> prepare -> map the whole city twice from the same
  model, GeoGraph's association and the geometry-only one -> eval (both maps against the
  truth, and the model's scenes with the geometry-only baseline) -> JSON and PNG figures;
- without one (``geograph demo --train``): synth -> prepare -> group -> train (the
  detector alone, then end to end from it, in a bounded wall time, CPU) -> map the test
  split -> eval, as above.

Every stage calls the library, not a subprocess; the artefacts go under one folder:

    OUT/world/        the synthetic city (Pasadena VOC layout + truth CSVs)
    OUT/data/         the prepared index (index.gpkg)
    OUT/run/          the training run (best.pt, last.pt, log.jsonl, config.json; --train)
    OUT/run/detector/ its first stage, the detector alone (--train)
    OUT/map.gpkg      the map (objects, detections, cameras, rays)
    OUT/map_geometry.gpkg  the geometry-only map of the same images (with a model)
    OUT/eval.json     every figure
    OUT/plots/        error histograms, precision/recall curves, error maps (PNG)
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from geograph_cli.evaluation.map import MapEvaluation
from geograph_cli.evaluation.scene import ModelEvaluation
from geograph_cli.model.checkpoint import BEST_NAME, LAST_NAME, save_checkpoint
from geograph_cli.training.samples import SceneDataset

Log = Callable[[str], None]


@dataclass(frozen=True)
class DemoConfig:
    """The demo's city, model and budget.

    cameras / width / height / seed: the synthetic city (panoramas, pixels); image_size:
    model input (width, height) pixels, multiples of 128; fpn_* / head_repeats / gnn_hidden:
    model size (Lite0 backbone from the packaged ImageNet weights); minutes: training wall
    time; max_steps: a step cap as well (tests); scenes_per_batch: scenes per step;
    detector_fraction: the share of both spent on the detector alone before the end-to-end
    stage starts from it.
    """

    cameras: int = 64
    width: int = 512
    height: int = 256
    seed: int = 7
    # Trees in a 512x256 panorama stay 15-100 px tall at half that size, and a step at
    # 256x128 costs about a quarter of one at 512x256.
    image_size: tuple[int, int] = (256, 128)
    fpn_channels: int = 32
    fpn_cells: int = 2
    head_repeats: int = 2
    gnn_hidden: int = 64
    pretrained: bool = True
    minutes: float = 7.0
    max_steps: int | None = None
    epochs: int = 1000
    # One scene (4 views) per step: twice the updates in the same time on the CPU.
    scenes_per_batch: int = 1
    lr: float = 1e-3
    val_fraction: float = 0.15
    test_fraction: float = 0.25
    workers: int = 0
    bn_recalibration_scenes: int = 20
    # The detector alone first (docs/design.md); each stage gets at least one step.
    detector_fraction: float = 0.5
    max_range_m: float = 70.0  # trees annotated up to this far from a camera (synth)

    def __post_init__(self) -> None:
        if not 0.0 < self.detector_fraction < 1.0:
            raise ValueError(f"detector_fraction must be in (0, 1), got {self.detector_fraction}")

    def stage_budgets(self) -> tuple[tuple[float, int | None], tuple[float, int | None]]:
        """(seconds, step cap) of the detector stage and of the end-to-end stage."""
        total = self.minutes * 60.0
        det_s = total * self.detector_fraction
        if self.max_steps is None:
            return (det_s, None), (total - det_s, None)
        det_steps = max(1, min(round(self.max_steps * self.detector_fraction),
                               self.max_steps - 1))
        return (det_s, det_steps), (total - det_s, max(1, self.max_steps - det_steps))


# The city a packaged model is shown on: panoramas like the reference model's training
# city (1024x512, trees annotated within 40 m), another seed, small enough for 2 minutes.
REFERENCE_CITY = {"cameras": 40, "width": 1024, "height": 512, "max_range_m": 40.0}


@dataclass
class DemoResult:
    """What the demo made: artefact paths by name, the evaluations, stage seconds.

    map_eval: GeoGraph's map against the truth; map_evals: every map by method ('ours',
    and 'geometry' when a given model mapped the city a second time); train: the training
    summary (empty when a given model was used); model: the checkpoint that mapped.
    """

    paths: dict[str, Path]
    map_eval: MapEvaluation | None
    model_eval: ModelEvaluation
    summaries: dict[str, dict[str, float] | str]
    classes: list[str]
    train: dict[str, Any]
    seconds: dict[str, float] = field(default_factory=dict)
    map_evals: dict[str, MapEvaluation] = field(default_factory=dict)
    model: Path | None = None


def _timed(seconds: dict[str, float], stage: str, started: float) -> None:
    seconds[stage] = round(time.perf_counter() - started, 1)


def make_city(out: Path, cfg: DemoConfig, overlapping_scenes: bool = True
              ) -> tuple[Path, Path]:
    """Synthesise, prepare and (for training, overlapping_scenes) group the city ->
    (world folder, prepared folder)."""
    from geograph_cli.data.grouping import group_cameras
    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.data.prepare import prepare_dataset
    from geograph_cli.synth import SynthConfig, generate_city

    world, data = out / "world", out / "data"
    generate_city(SynthConfig(cameras=cfg.cameras, width=cfg.width, height=cfg.height,
                              seed=cfg.seed, val_fraction=cfg.val_fraction,
                              test_fraction=cfg.test_fraction, max_range_m=cfg.max_range_m),
                  world)
    prepare_dataset(world, data)
    if not overlapping_scenes:
        return world, data
    dataset = PreparedDataset.open(data)
    # Every image also seeds a scene of its nearest cameras: overlapping scenes give the
    # GNN more training graphs than the dataset's disjoint ones.
    grouped = group_cameras(list(dataset.cameras.values()), radius_m=30.0, views=4)
    existing = {frozenset(s.image_ids) for s in dataset.scenes}
    dataset.replace_scenes([s for s in grouped if frozenset(s.image_ids) not in existing],
                           source="group")
    return world, data


def recalibrate_batchnorm(model: torch.nn.Module, scenes: SceneDataset, max_scenes: int,
                          scenes_per_batch: int = 2) -> int:
    """Re-estimate every BatchNorm's running mean and variance as a plain average over up to
    max_scenes scenes (forward passes in train mode, no gradients; docs/design.md: why);
    returns the scenes used. The model's train/eval mode and BN momenta are restored.
    """
    from geograph_cli.training.samples import collate_scenes

    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
    was_training = model.training
    used = min(max_scenes, len(scenes))
    model.train()
    try:
        with torch.no_grad():
            for start in range(0, used, scenes_per_batch):
                batch = collate_scenes([scenes[i] for i in range(start, min(used, start +
                                                                          scenes_per_batch))])
                model(batch.images)
    finally:
        for m, momentum in zip(norms, momenta, strict=True):
            m.momentum = momentum
        model.train(was_training)
    return used


def train_model(data: Path, run: Path, cfg: DemoConfig, log: Log) -> dict[str, Any]:
    """Train the detector alone, then GeoGraph end to end from it, on the train split
    within cfg.minutes -> the train summary (steps and seconds of both stages)."""

    from geograph_cli.data.index import PreparedDataset
    from geograph_cli.model.config import detector_preset
    from geograph_cli.model.geograph import GeoGraphConfig
    from geograph_cli.training.loop import TrainConfig, Trainer, seed_everything
    from geograph_cli.training.run import CURVES_NAME, write_curves
    from geograph_cli.training.samples import AugmentConfig
    from geograph_cli.training.tasks import DetectorTask, GeoGraphTask

    dataset = PreparedDataset.open(data)
    width, height = cfg.image_size
    det = detector_preset("cpu", num_classes=len(dataset.classes), image_size=(height, width))
    det = replace(det, fpn_channels=cfg.fpn_channels, fpn_cells=cfg.fpn_cells,
                  head_repeats=cfg.head_repeats, pretrained=cfg.pretrained)
    model_cfg = GeoGraphConfig(detector=det, gnn_hidden=cfg.gnn_hidden)
    (det_s, det_steps), (joint_s, joint_steps) = cfg.stage_budgets()

    def train_config(stage: str, seconds: float, steps: int | None) -> TrainConfig:
        return TrainConfig(stage=stage, epochs=cfg.epochs, max_steps=steps,
                           time_budget_s=seconds, scenes_per_batch=cfg.scenes_per_batch,
                           lr=cfg.lr, seed=cfg.seed, workers=cfg.workers)

    def scenes(split: str, augment: AugmentConfig) -> SceneDataset:
        return SceneDataset(dataset.scenes_in(split), dataset.cameras, dataset.annotations,
                            dataset.image_path, dataset.classes, det.image_size, augment,
                            cfg.seed)

    train_set = scenes("train", AugmentConfig())
    val_set = scenes("val", AugmentConfig.off())
    extra = {"classes": list(dataset.classes)}
    log(f"training on {len(train_set)} scenes for {cfg.minutes:g} min "
        f"({len(val_set)} scenes to validate): the detector alone for {det_s / 60:.1f} min, "
        f"then end to end")
    seed_everything(cfg.seed)
    det_task = DetectorTask(det, dataset.classes)
    first = Trainer(det_task, train_config("detector", det_s, det_steps), train_set, val_set,
                    run / "detector", torch.device("cpu"), extra=extra).fit()
    log(f"detector stage: {first.steps} steps in {first.seconds:.0f} s, val det mAP "
        f"{first.metrics.get('val_det_map', float('nan')):.3f}")

    seed_everything(cfg.seed)
    task = GeoGraphTask(model_cfg, dataset.classes, load_weights=False, seed=cfg.seed)
    task.model.detector.load_state_dict(det_task.model.state_dict())
    joint_cfg = train_config("all", joint_s, joint_steps)
    trainer = Trainer(task, joint_cfg, train_set, val_set, run, torch.device("cpu"),
                      extra=extra)
    (run / "config.json").write_text(json.dumps(
        {"model_kind": task.model_kind, "model": task.model_config(),
         "train": joint_cfg.to_dict(), "classes": dataset.classes, "data": str(data),
         "init_detector": str(run / "detector")}, indent=2))
    result = trainer.fit()
    write_curves(trainer.log.rows(), run / CURVES_NAME, log)  # the end-to-end stage
    scenes_used = recalibrate_batchnorm(task.model, scenes("train", AugmentConfig.off()),
                                        cfg.bn_recalibration_scenes)
    log(f"recalibrated BatchNorm statistics on {scenes_used} training scenes")
    # The demo maps and scores the final weights, with their recalibrated statistics.
    ckpt = trainer.checkpoint(result.metrics)
    save_checkpoint(run / LAST_NAME, ckpt)
    save_checkpoint(run / BEST_NAME, ckpt)
    return {"epochs": result.epochs, "steps": first.steps + result.steps,
            "seconds": round(first.seconds + result.seconds, 1),
            "detector_stage": {"epochs": first.epochs, "steps": first.steps,
                               "seconds": round(first.seconds, 1), "last": first.metrics},
            "joint_stage": {"epochs": result.epochs, "steps": result.steps,
                            "seconds": round(result.seconds, 1)},
            "last": result.metrics, "best": result.best}


def map_split(data: Path, model: Path, out_map: Path, log: Log, split: str | None = "test",
              edges: str | None = None) -> Path:
    """Map a split's images (None: all) with the model -> the GeoPackage (mapping.run);
    edges: MapOptions.edges (None: the default, GNN and geometry together)."""
    from geograph_cli.mapping.options import MapOptions
    from geograph_cli.mapping.run import MapProgress, map_run

    class Logged(MapProgress):
        def issue(self, message: str) -> None:
            log(message)

    # gps_sigma_m None: read from the drives, as `geograph map` does by default.
    options = MapOptions(workers=0, split=split, device="cpu", all_cores=False,
                         overwrite=True, gps_sigma_m=None)
    if edges is not None:
        options = replace(options, edges=edges)
    done = map_run(data, model, out_map, options, Logged())
    log(f"mapped {len(done.result.images)} images ({edges or 'default'} edges): "
        f"{done.stats.objects} objects")
    return out_map


def run_demo_with_model(out: Path, cfg: DemoConfig, model: Path, log: Log = print
                        ) -> DemoResult:
    """A trained model on a fresh city (which must not be the one it learnt from): the
    whole city mapped twice from the same model, GeoGraph's association and the
    geometry-only one, both maps and the model's scenes scored against the truth."""
    from geograph_cli.evaluation.map import evaluate_map_file
    from geograph_cli.evaluation.run import evaluate_run

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    log(f"synthesising a city of {cfg.cameras} panoramas ({cfg.width}x{cfg.height}, "
        f"seed {cfg.seed})")
    world, data = make_city(out, cfg, overlapping_scenes=False)
    _timed(seconds, "city", t)

    t = time.perf_counter()
    maps = {"ours": map_split(data, model, out / "map.gpkg", log, split=None),
            "geometry": map_split(data, model, out / "map_geometry.gpkg", log, split=None,
                                  edges="geometry")}
    _timed(seconds, "map", t)

    t = time.perf_counter()
    map_evals = {k: evaluate_map_file(p, data, None, 4.0) for k, p in maps.items()}
    scored = evaluate_run(model, data, None, baselines=True)
    _timed(seconds, "eval", t)
    paths = {"world": world, "data": data, "model": model, "map": maps["ours"],
             "map (geometry only)": maps["geometry"]}
    return DemoResult(paths, map_evals["ours"], scored.runs["ours"], scored.summaries,
                      scored.classes, {}, seconds, map_evals, model)


def run_demo(out: Path, cfg: DemoConfig, log: Log = print) -> DemoResult:
    """Every stage on a fresh synthetic city under ``out`` (which must be empty)."""
    from geograph_cli.evaluation.map import evaluate_map_file
    from geograph_cli.evaluation.run import evaluate_run

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    log(f"synthesising a city of {cfg.cameras} panoramas ({cfg.width}x{cfg.height})")
    world, data = make_city(out, cfg)
    _timed(seconds, "city", t)

    t = time.perf_counter()
    run = out / "run"
    train = train_model(data, run, cfg, log)
    _timed(seconds, "train", t)
    log(f"trained {train['steps']} steps in {train['seconds']} s")

    t = time.perf_counter()
    map_path = map_split(data, run, out / "map.gpkg", log)
    _timed(seconds, "map", t)

    t = time.perf_counter()
    # The same entry points as geograph eval --haversine and --model --baselines.
    map_eval = evaluate_map_file(map_path, data, "test", 4.0)
    scored = evaluate_run(run, data, "test", baselines=True)
    _timed(seconds, "eval", t)
    paths = {"world": world, "data": data, "run": run, "map": map_path}
    return DemoResult(paths, map_eval, scored.runs["ours"], scored.summaries, scored.classes,
                      train, seconds, {"ours": map_eval}, run)


def demo_payload(result: DemoResult, cfg: DemoConfig) -> dict[str, Any]:
    """Everything the demo measured, JSON-able."""
    payload: dict[str, Any] = {
        "config": asdict(cfg), "seconds": result.seconds, "train": result.train,
        "paths": {k: str(v) for k, v in result.paths.items()},
        "model": {"split": "test", "scenes": result.model_eval.n_scenes,
                  "methods": result.summaries},
    }
    if result.map_eval is not None:
        payload["haversine"] = result.map_eval.metrics.to_dict()
    if result.map_evals:
        payload["maps"] = {k: ev.metrics.to_dict() for k, ev in result.map_evals.items()}
    if result.model is not None:
        payload["model_used"] = str(result.model)
    return payload
