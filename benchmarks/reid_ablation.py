"""The paper's Table 2 ablation on our model: which camera metadata the GNN gets, and how
edge scores become objects, all on one fixed detector.

For each metadata encoding (none = appearance only, paper = camera offset and heading,
relative = the box's flat-ground position, bearing and range), the GNN, edge head and geo
net are trained from the same seed for the same steps on the train split, the detector
frozen at the weights of a given run (its outputs are computed once per scene and reused,
which makes a few hundred steps take a minute instead of an hour). Each model then scores
the val split with SceneEvaluator (the metrics of `geograph train` and `geograph eval`),
clustering with connected components (the paper) and with cannot-link; the bearings-only
geometry baseline (evaluation.baselines) scores the same detections beside them.

Freezing the detector isolates the re-identification part; the end-to-end run of the
README trains everything together. A variant is a metadata encoding, optionally with
GeoGraphConfig overrides (``relative,edge_head=bilinear,gnn_residual=false``), so other
design choices are compared the same way. Not a test; run (minutes on 2 cores):

    python benchmarks/reid_ablation.py --data DATA --detector RUN --steps 600
    python benchmarks/reid_ablation.py --data DATA --detector RUN --steps 300 \
        --variants relative relative,edge_head=bilinear relative,gnn_residual=false
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from geograph_cli.data.index import PreparedDataset
from geograph_cli.evaluation.baselines import geometry_association
from geograph_cli.evaluation.scene import SceneEvaluator, split_scenes
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.checkpoint import (
    DETECTOR_KIND,
    GEOGRAPH_KIND,
    Checkpoint,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from geograph_cli.model.config import DetectorConfig
from geograph_cli.model.detector import DetectorOutput
from geograph_cli.model.geograph import (
    GeoGraphConfig,
    GeoGraphModel,
    geograph_losses,
    infer_scenes,
    scene_views,
)
from geograph_cli.model.metadata import METADATA_KINDS
from geograph_cli.training.samples import AugmentConfig, SceneDataset, collate_scenes

Cached = list[tuple[SceneBatch, DetectorOutput]]


def parse_variant(text: str) -> tuple[str, dict[str, object]]:
    """'relative,edge_head=bilinear,gnn_dropout=0' -> ('relative', {overrides})."""
    kind, *pairs = text.split(",")
    if kind not in METADATA_KINDS:
        raise SystemExit(f"--variants: {kind!r} is not a metadata encoding {METADATA_KINDS}")
    overrides: dict[str, object] = {"metadata": kind}
    for pair in pairs:
        key, _, raw = pair.partition("=")
        try:
            overrides[key] = json.loads(raw)
        except json.JSONDecodeError:
            overrides[key] = raw
    return text, overrides


def detector_weights(run: Path) -> tuple[DetectorConfig, dict[str, torch.Tensor]]:
    """The detector config and state dict of a detector-stage or end-to-end run."""
    ckpt = load_checkpoint(resolve_checkpoint(run))
    if ckpt.model_kind == DETECTOR_KIND:
        return DetectorConfig.from_dict(ckpt.model_config), ckpt.model_state
    config = GeoGraphConfig.from_dict(ckpt.model_config)
    state = {k.removeprefix("detector."): v for k, v in ckpt.model_state.items()
             if k.startswith("detector.")}
    return config.detector, state


def build_model(config: GeoGraphConfig, state: dict[str, torch.Tensor]) -> GeoGraphModel:
    """A GeoGraph model whose detector is loaded, in eval mode and frozen."""
    model = GeoGraphModel(config)
    model.detector.load_state_dict(state)
    model.detector.eval()
    for p in model.detector.parameters():
        p.requires_grad_(False)
    return model


@torch.no_grad()
def cache_outputs(model: GeoGraphModel, dataset: PreparedDataset, split: str,
                  classes: list[str], scenes_per_batch: int) -> Cached:
    """Each batch of a split's scenes with the frozen detector's output on it."""
    scenes = SceneDataset(split_scenes(dataset, split), dataset.cameras, dataset.annotations,
                          dataset.image_path, classes, model.config.detector.image_size,
                          AugmentConfig.off())
    batches = [collate_scenes([scenes[k] for k in range(i, min(i + scenes_per_batch,
                                                              len(scenes)))])
               for i in range(0, len(scenes), scenes_per_batch)]
    return [(b, model.detector(b.images)) for b in batches]


def train_heads(model: GeoGraphModel, train: Cached, steps: int, lr: float, seed: int
                ) -> list[float]:
    """Adam on the GNN, edge head and geo net for `steps` batches; re-ID loss per step."""
    torch.manual_seed(seed)
    params = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.Adam(params, lr=lr)
    generator = torch.Generator().manual_seed(seed)
    order = np.random.default_rng(seed)
    losses = []
    perm: list[int] = []
    for _ in range(steps):
        if not perm:
            perm = order.permutation(len(train)).tolist()
        batch, output = train[perm.pop()]
        model.train()
        model.detector.eval()
        loss = geograph_losses(model, batch, generator, output=output)
        optimiser.zero_grad()
        (loss["reid"] * model.config.reid_weight + loss["geo"] * model.config.geo_weight
         ).backward()
        optimiser.step()
        losses.append(float(loss["reid"].detach()))
    return losses


def score(model: GeoGraphModel, val: Cached, classes: list[str], cluster: str,
          geometry: bool = False) -> dict[str, float]:
    """Re-ID mAP, edge P/R/F1, the clustering's pairwise P/R/F1, objects per true object
    and geo error on the cached val batches (SceneEvaluator's figures)."""
    evaluator = SceneEvaluator(model.config.detector.num_classes, classes,
                               model.config.edge_threshold)
    for batch, output in val:
        results = infer_scenes(model, batch, cluster=cluster, output=output)
        for views, r in zip(scene_views(batch), results, strict=True):
            edge_scores, object_id = r.edge_scores, r.object_id
            lat, lon = r.object_lat, r.object_lon
            if geometry:
                g = geometry_association(batch, r.view, r.boxes)
                edge_scores, object_id, lat, lon = (g.edge_scores, g.object_id,
                                                    g.object_lat, g.object_lon)
            evaluator.add_association(batch, r.scene, views, r.view, r.boxes, r.scores,
                                      edge_scores, object_id, lat, lon)
    s = evaluator.summary()
    return {k: s[k] for k in ("reid_map", "edge_precision", "edge_recall", "edge_f1",
                              "cluster_precision", "cluster_recall", "cluster_f1",
                              "objects_per_true", "geo_mae_m", "geo_median_m",
                              "geo_matched")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="prepared dataset")
    ap.add_argument("--detector", type=Path, required=True,
                    help="run (or .pt) whose detector weights are frozen")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes-per-batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=["none", "paper", "relative"],
                    help="metadata encodings, each optionally with ,key=value overrides")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--save-dir", type=Path,
                    help="write each variant's model here as a checkpoint (VARIANT.pt) that "
                         "geograph map / eval load")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    det_cfg, state = detector_weights(args.detector)
    dataset = PreparedDataset.open(args.data)
    classes = list(dataset.classes)
    base = GeoGraphConfig(detector=det_cfg)
    t0 = time.perf_counter()
    reference = build_model(base, state)
    train = cache_outputs(reference, dataset, "train", classes, args.scenes_per_batch)
    val = cache_outputs(reference, dataset, "val", classes, args.scenes_per_batch)
    print(f"detector outputs cached for {len(train)} train and {len(val)} val batches in "
          f"{time.perf_counter() - t0:.0f} s", flush=True)

    rows: list[dict[str, object]] = []
    # The baseline clusters with its own bearing matcher: one row.
    rows.append({"model": "geometry baseline", "cluster": "bearings",
                 **score(reference, val, classes, "cc", geometry=True)})
    for name, overrides in map(parse_variant, args.variants):
        torch.manual_seed(args.seed)
        try:
            config = replace(base, **overrides)  # type: ignore[arg-type]
        except (TypeError, ValueError) as exc:
            raise SystemExit(f"--variants {name}: {exc}") from None
        model = build_model(config, state)
        t = time.perf_counter()
        losses = train_heads(model, train, args.steps, args.lr, args.seed)
        seconds = time.perf_counter() - t
        print(f"{name}: {args.steps} steps in {seconds:.0f} s, re-ID loss "
              f"{np.mean(losses[:20]):.3f} -> {np.mean(losses[-20:]):.3f}", flush=True)
        if args.save_dir is not None:
            args.save_dir.mkdir(parents=True, exist_ok=True)
            path = args.save_dir / f"{name.replace(',', '_').replace('=', '-')}.pt"
            save_checkpoint(path, Checkpoint(GEOGRAPH_KIND, config.to_dict(),
                                             model.state_dict(), classes=classes))
            print(f"saved {path}", flush=True)
        for cluster in ("cc", "cannot_link"):
            rows.append({"model": f"GNN {name}", "cluster": cluster,
                         "train_s": round(seconds, 1), **score(model, val, classes, cluster)})

    print(f"\n{'model':<40} {'cluster':<12} {'re-ID mAP':>9} {'edge P':>7} {'edge R':>7} "
          f"{'edge F1':>7} {'clust P':>7} {'clust R':>7} {'clust F1':>8} {'obj/true':>8} "
          f"{'geo MAE m':>9} {'median m':>8}")
    for r in rows:
        print(f"{r['model']:<40} {r['cluster']:<12} {r['reid_map']:>9.3f} "
              f"{r['edge_precision']:>7.3f} {r['edge_recall']:>7.3f} {r['edge_f1']:>7.3f} "
              f"{r['cluster_precision']:>7.3f} {r['cluster_recall']:>7.3f} "
              f"{r['cluster_f1']:>8.3f} {r['objects_per_true']:>8.2f} "
              f"{r['geo_mae_m']:>9.2f} {r['geo_median_m']:>8.2f}")
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                         "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
