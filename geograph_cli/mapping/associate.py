"""Stage B: which detections are one object.

Two ways: over the whole map (``run_window_association``, the default: overlapping
windows of nearby cameras scored by the GNN, one global clustering, see
mapping.global_association), or scene by scene (below).

The GNN scores every same-class pair of a scene's cached detections (``ModelEdgeScorer``,
(n, n) probabilities); ``associate_scene`` clusters them (clustering.scene: connected
components or cannot-link, which never joins two boxes of one image) into scene objects,
each with the mean score of its detections. ``run_association_stage`` does it for every
scene in batches, storing each batch as it finishes so a resumed run skips it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from geograph_cli.clustering.scene import cluster_detections
from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.detect import (
    DetectionTable,
    DetectorOnlyModel,
    MapImages,
    cached_scene_batch,
    is_detector_only,
)
from geograph_cli.mapping.global_association import CameraSet, WindowOptions, associate_map
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.store import PartialStore
from geograph_cli.mapping.windows import detections_by_camera
from geograph_cli.model.geograph import GeoGraphModel, node_geometry, node_inputs_from_features

EdgeScorer = Callable[[list[np.ndarray]], list[np.ndarray]]
"""Scenes' detection indices (n_s,) into the DetectionTable -> (n_s, n_s) probabilities."""


class ModelEdgeScorer:
    """The GNN's edge probabilities for scenes of cached detections. A detector-only
    model (mapping.detect.DetectorOnlyModel) has none: its runs score pairs by geometry
    (MapOptions.for_detector_only), and calling this for one is a ValueError."""

    def __init__(self, model: GeoGraphModel | DetectorOnlyModel, images: MapImages,
                 table: DetectionTable, frame: LocalFrame) -> None:
        self.model = model
        self.images = images
        self.table = table
        self.frame = frame
        self.device = next(model.parameters()).device

    @torch.inference_mode()
    def __call__(self, scenes: list[np.ndarray]) -> list[np.ndarray]:
        if not scenes:
            return []
        if is_detector_only(self.model):
            raise ValueError("a detector-only model has no GNN: score its pairs with "
                             "edges 'geometry' (MapOptions.for_detector_only)")
        # One batch view per (scene, image) pair that has detections in the scene.
        view_image, view_scene, node_view = [], [], []
        for s, dets in enumerate(scenes):
            imgs, local = np.unique(self.table.image[dets], return_inverse=True)
            node_view.append(local.reshape(-1) + len(view_image))
            view_image.extend(imgs.tolist())
            view_scene.extend([s] * len(imgs))
        batch = cached_scene_batch(self.images, np.array(view_image, np.int64),
                                   np.array(view_scene, np.int64), len(scenes), self.frame,
                                   self.device)
        all_dets = np.concatenate(scenes)
        view = torch.as_tensor(np.concatenate(node_view), device=self.device)
        boxes = torch.as_tensor(self.table.boxes_model[all_dets], device=self.device)
        feats = torch.as_tensor(self.table.features[all_dets], device=self.device)
        geometry = node_geometry(self.model, batch, view, boxes)
        x = node_inputs_from_features(self.model, batch, feats, view, geometry)
        sizes = [len(d) for d in scenes]
        logits, _ = self.model.edge_logits(list(torch.split(x, sizes)))
        probs = self.model.edge_probabilities(logits).double().cpu().numpy()
        return [probs[s, :n, :n] for s, n in enumerate(sizes)]


class GeometryEdgeScorer:
    """Same-object probabilities from geometry alone: two detections' per-view ground
    positions (flat ground + geo net, metres) closer than their joint uncertainty.

    p = exp(-d^2 / 2 s^2), s^2 = position_sigma_m^2 + (range_frac * r_i)^2 + (range_frac *
    r_j)^2 with r the detections' ranges from their cameras: GPS error of both cameras and
    range error grow the tolerance. Pairs in one image score 0. No model needed.
    """

    def __init__(self, det_pos: np.ndarray, det_cam: np.ndarray, det_image: np.ndarray,
                 position_sigma_m: float = 2.5, range_frac: float = 0.1) -> None:
        self.pos = np.asarray(det_pos, float)
        self.range = np.linalg.norm(self.pos - np.asarray(det_cam, float), axis=1)
        self.image = np.asarray(det_image)
        self.sigma2 = position_sigma_m ** 2
        self.frac2 = range_frac ** 2

    def __call__(self, scenes: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for dets in scenes:
            p = self.pos[dets]
            d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
            r2 = self.range[dets] ** 2
            s2 = self.sigma2 + self.frac2 * (r2[:, None] + r2[None, :])
            prob = np.exp(-0.5 * d2 / s2)
            img = self.image[dets]
            prob[img[:, None] == img[None, :]] = 0.0
            out.append(prob)
        return out


class CachedEdgeScorer:
    """An edge scorer that scores each scene (window) once and answers repeats from memory.

    Later association rounds ask the GNN about the same windows again (only the geometry
    changes), so its answers are kept: per scene, the pairs in different images whose
    probability is at least `floor`, as float32 (a pair under the floor comes back as 0;
    window records drop pairs under their own floor anyway). Memory: about 12 bytes per
    kept pair.
    """

    def __init__(self, scorer: EdgeScorer, det_image: np.ndarray, floor: float = 1e-3
                 ) -> None:
        self.scorer = scorer
        self.image = np.asarray(det_image)
        self.floor = floor
        self.kept: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.calls = 0  # scenes passed to the wrapped scorer

    def __call__(self, scenes: list[np.ndarray]) -> list[np.ndarray]:
        keys = [np.asarray(d, np.int64).tobytes() for d in scenes]
        todo = [k for k in dict.fromkeys(keys) if k not in self.kept]
        if todo:
            fresh = [np.frombuffer(k, np.int64) for k in todo]
            self.calls += len(fresh)
            for key, dets, probs in zip(todo, fresh, self.scorer(fresh), strict=True):
                img = self.image[dets]
                a, b = np.nonzero((probs >= self.floor) & (img[:, None] != img[None, :]))
                self.kept[key] = (a.astype(np.int32), b.astype(np.int32),
                                  probs[a, b].astype(np.float32))
        out = []
        for key, dets in zip(keys, scenes, strict=True):
            a, b, p = self.kept[key]
            probs = np.zeros((len(dets), len(dets)))
            probs[a, b] = p
            out.append(probs)
        return out


EDGE_SOURCES = ("gnn", "geometry", "mean", "max")


def combined_scorer(gnn: EdgeScorer, geometry: EdgeScorer, source: str) -> EdgeScorer:
    """The edge scorer a map run uses: the GNN's, geometry's, or their mean or max."""
    if source == "gnn":
        return gnn
    if source == "geometry":
        return geometry
    if source not in EDGE_SOURCES:
        raise ValueError(f"edge source must be one of {EDGE_SOURCES}, got {source!r}")
    reduce = np.add if source == "mean" else np.maximum

    def score(scenes: list[np.ndarray]) -> list[np.ndarray]:
        pairs = zip(gnn(scenes), geometry(scenes), strict=True)
        return [reduce(a, b) / (2.0 if source == "mean" else 1.0) for a, b in pairs]

    return score


def associate_scene(edge_scores: np.ndarray, dets: np.ndarray, det_image: np.ndarray,
                    det_score: np.ndarray, method: str, threshold: float
                    ) -> tuple[list[np.ndarray], np.ndarray]:
    """One scene's detections (n,) -> its objects (member arrays) and their mean scores."""
    if len(dets) == 0:
        return [], np.zeros(0)
    object_id = cluster_detections(edge_scores, det_image[dets], method, threshold)
    groups = [dets[object_id == k] for k in range(int(object_id.max()) + 1)]
    return groups, np.array([float(det_score[g].mean()) for g in groups])


def scene_detections(scenes: Sequence[Sequence[int]], det_image: np.ndarray
                     ) -> list[np.ndarray]:
    """Each scene's detection indices (its images' detections, images in scene order)."""
    num_images = max(int(det_image.max(initial=-1)),
                     max((max(s) for s in scenes if len(s)), default=-1)) + 1
    per_image = detections_by_camera(np.asarray(det_image), num_images)
    return [np.concatenate([per_image[i] for i in s]) if len(s) else np.zeros(0, np.int64)
            for s in scenes]


def run_association_stage(scorer: EdgeScorer, scenes: Sequence[Sequence[int]],
                          table: DetectionTable, store: PartialStore, options: MapOptions,
                          on_capped: Callable[[int], None] | None = None
                          ) -> tuple[list[np.ndarray], np.ndarray]:
    """Stage B with resume: every scene's objects, in scene batches stored as they finish."""
    done, groups, scores = store.load_scenes()
    finished = set(done)
    per_scene = scene_detections(scenes, table.image)
    todo = [s for s in range(len(scenes)) if s not in finished]
    for start in range(0, len(todo), options.scene_batch):
        batch = todo[start:start + options.scene_batch]
        # Scenes without detections need no GNN pass.
        over = 0
        for s in batch:
            over += len(per_scene[s]) > options.max_nodes
            per_scene[s] = capped_scene(per_scene[s], table.score, options.max_nodes)
        if on_capped is not None:
            on_capped(over)
        with_dets = [s for s in batch if len(per_scene[s])]
        probs = dict(zip(with_dets, scorer([per_scene[s] for s in with_dets]), strict=True))
        batch_groups, batch_scores = [], []
        for s in batch:
            g, sc = associate_scene(probs.get(s, np.zeros((0, 0))), per_scene[s], table.image,
                                    table.score, options.cluster, options.edge_thr)
            batch_groups.append(g)
            batch_scores.append(sc)
        store.save_scenes(np.array(batch, np.int64), batch_groups, batch_scores)
        groups.extend(g for per in batch_groups for g in per)
        scores.extend(float(v) for per in batch_scores for v in per)
    return groups, np.asarray(scores, dtype=float)


def capped_scene(dets: np.ndarray, det_score: np.ndarray, max_nodes: int) -> np.ndarray:
    """A scene's detections, at most max_nodes: the highest-scoring ones (GNN memory is
    quadratic in a scene's detections)."""
    if len(dets) <= max_nodes:
        return dets
    return np.sort(dets[np.argsort(-det_score[dets], kind="stable")[:max_nodes]])


def map_cameras(images: MapImages, frame: LocalFrame) -> CameraSet:
    """The run's cameras in the map frame (positions from their GPS, metres)."""
    east, north = frame.to_local(images.lat, images.lon)
    pos = np.stack([np.atleast_1d(east), np.atleast_1d(north)], axis=1).reshape(-1, 2)
    pinhole = np.array([c.get("kind") == "pinhole" for c in images.cameras], dtype=bool)
    return CameraSet(pos, np.asarray(images.heading_deg, float), pinhole)


def camera_hfov_deg(images: MapImages) -> np.ndarray:
    """(M,) horizontal field of view per image, degrees; 360 for panoramas."""
    return np.array([float(c.get("hfov_deg", 360.0)) if c.get("kind") == "pinhole" else 360.0
                     for c in images.cameras])


def window_options(options: MapOptions) -> WindowOptions:
    """The window association settings of a map run's options."""
    return WindowOptions(radius_m=options.window_radius_m, max_nodes=options.max_nodes,
                         aggregate=options.edge_aggregate, tile_size_m=options.tile_size_m,
                         tile_margin_m=options.tile_margin_m, batch=options.scene_batch)


def run_window_association(scorer: EdgeScorer, cameras: CameraSet, table: DetectionTable,
                           det_pos: np.ndarray, store: PartialStore | None,
                           options: MapOptions,
                           on_capped: Callable[[int], None] | None = None
                           ) -> list[np.ndarray]:
    """Stage B over the whole map: window edge scores, one clustering per tile; each
    finished tile is stored, so a resumed run skips it (store None: nothing stored, as
    for the rounds before the last). Returns the map objects' detection indices."""
    window = window_options(options)
    done = store.load_scene_groups() if store is not None else {}

    def save(tile: int, objects: list[np.ndarray]) -> None:
        if store is None:
            return
        store.save_scenes(np.array([tile], np.int64), [objects],
                          [np.array([float(table.score[g].mean()) for g in objects])])

    assert options.cluster is not None and options.edge_thr is not None
    return associate_map(cameras, table.image, table.score, det_pos, scorer, options.cluster,
                         options.edge_thr, window, done, save, on_capped)
