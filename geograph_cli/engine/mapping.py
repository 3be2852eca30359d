"""``geograph map`` as a library: posed images -> deduplicated object map.

Stage A detects every image once (engine.inference.detect_images); Stage B scores and
clusters each scene's cached detections (GNN edge scores + cannot-link or connected
components) into scene objects; Stage C merges the scene objects of overlapping scenes
into map objects (engine.merge.merge_scene_objects) and fuses each object's views with
the least-squares triangulation of its bearing rays (engine.merge.fuse_objects).

Metric frame: one LocalFrame (azimuthal equidistant) around the mean camera position of
the run. Within a city (tens of km) its scale and direction errors stay far below the
pose noise (about 1e-5 relative and 0.03 deg at 5 km); output is EPSG:4326.

Partial results go to ``OUT.partial/`` as they are made, each file written atomically:
``detections/NNNNN.npz`` (a chunk of images' detections and failures) and
``scenes/NNNNN.npz`` (a chunk of scenes' objects), so a resumed run redoes only what is
missing and produces the same map.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.data.records import CameraRecord, SceneRecord, SkippedItem
from geograph_cli.engine.cluster import cluster_detections
from geograph_cli.engine.inference import (
    DetectChunk,
    DetectionPlaces,
    DetectionTable,
    EdgeScorer,
    MapImages,
)
from geograph_cli.engine.merge import FusedObjects, fuse_objects, merge_scene_objects
from geograph_cli.errors import DataError, UsageError
from geograph_cli.geometry import LocalFrame

PARTIAL_SUFFIX = ".partial"
PARTIAL_FORMAT = 1
STAGES = ("read", "detect", "associate", "merge", "write")


@dataclass(frozen=True)
class MapOptions:
    """Settings of a map run. Thresholds are probabilities; merge_radius_m in metres."""

    batch_size: int = 4
    workers: int = 1
    score_thr: float = 0.3
    nms_iou: float = 0.5
    edge_thr: float = 0.5
    cluster: str = "cannot_link"
    merge_radius_m: float = 1.5
    classes: tuple[str, ...] | None = None
    chunk_images: int = 256
    scene_batch: int = 32

    def fingerprint(self) -> dict[str, Any]:
        """The options that change the result (not speed settings)."""
        data = asdict(self)
        for speed_only in ("batch_size", "workers", "chunk_images", "scene_batch"):
            data.pop(speed_only)
        data["classes"] = None if self.classes is None else list(self.classes)
        return data


# ----------------------------------------------------------------------------- input

@dataclass
class MapInput:
    """Posed images to map, their files, scenes (index lists into them) and what was skipped."""

    records: list[CameraRecord]
    paths: list[Path]
    scenes: list[list[int]]
    scene_names: list[str]
    skipped: list[SkippedItem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _skip_reason(message: str) -> str:
    """The category of a skip message: the part before the first ': '."""
    return message.split(": ", 1)[0] if ": " in message else message


def read_map_input(src: Path, split: str | None = None, limit: int | None = None,
                   radius_m: float | None = None, views: int | None = None,
                   max_heading_diff_deg: float = 60.0) -> MapInput:
    """Images and scenes from a folder of posed photos or a prepared DATA folder.

    A prepared folder (with index.gpkg) keeps its own scenes unless radius_m or views is
    given; a photo folder is always grouped by camera proximity (group_cameras, defaults
    30 m and 4 views). limit: the first N images by id. Images whose heading is unknown
    are skipped ("no heading").
    """
    from geograph_cli.data.folder import read_folder
    from geograph_cli.data.grouping import group_cameras
    from geograph_cli.data.index import INDEX_NAME, PreparedDataset

    src = Path(src)
    skipped: list[SkippedItem] = []
    notes: list[str] = []
    dataset_scenes: list[SceneRecord] | None = None
    if (src / INDEX_NAME).is_file():
        data = PreparedDataset.open(src)
        cams = list(data.cameras.values())
        paths = {c.image_id: data.image_path(c.image_id) for c in cams}
        if radius_m is None and views is None and data.scenes:
            dataset_scenes = data.scenes_in(split)
            in_scenes = {i for s in dataset_scenes for i in s.image_ids}
            cams = [c for c in cams if c.image_id in in_scenes]
    else:
        records = read_folder(src.resolve())
        skipped.extend(records.skipped)
        notes.extend(records.notes)
        cams = records.cameras
        paths = {c.image_id: src / c.image_path if not Path(c.image_path).is_absolute()
                 else Path(c.image_path) for c in cams}
    if split is not None and dataset_scenes is None:
        cams = [c for c in cams if c.split == split]
    cams = sorted(cams, key=lambda c: c.image_id)
    if limit is not None:
        cams = cams[:limit]
    usable = []
    for c in cams:
        if np.isfinite(c.heading_deg) and np.isfinite(c.lat) and np.isfinite(c.lon):
            usable.append(c)
        else:
            skipped.append(SkippedItem(str(paths[c.image_id]),
                                       "no heading: the camera heading is unknown, so its "
                                       "boxes cannot be placed"))
    index = {c.image_id: k for k, c in enumerate(usable)}
    if dataset_scenes is None:
        grouped = group_cameras(usable, radius_m=30.0 if radius_m is None else radius_m,
                                views=4 if views is None else views,
                                max_heading_diff_deg=max_heading_diff_deg)
    else:
        grouped = dataset_scenes
    scenes, names = [], []
    for s in grouped:
        members = [index[i] for i in s.image_ids if i in index]
        if members:
            scenes.append(members)
            names.append(s.scene_id)
    return MapInput(usable, [paths[c.image_id] for c in usable], scenes, names, skipped, notes)


# ----------------------------------------------------------------------------- partial store

def _atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def partial_dir(out: Path) -> Path:
    """Where a run writing OUT keeps its partial results."""
    return out.with_name(out.name + PARTIAL_SUFFIX)


class PartialStore:
    """OUT.partial/: a manifest, detection chunks and scene chunks, each written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.det_dir = self.root / "detections"
        self.scene_dir = self.root / "scenes"

    def open(self, manifest: dict[str, Any], resume: bool) -> None:
        """Start a store (fresh) or check that the one on disk was made by the same run."""
        path = self.root / "manifest.json"
        if resume:
            if not path.is_file():
                raise UsageError(f"--resume: {self.root} holds no interrupted run")
            saved = json.loads(path.read_text())
            if saved != manifest:
                changed = sorted(k for k in set(saved) | set(manifest)
                                 if saved.get(k) != manifest.get(k))
                raise UsageError(f"--resume: {self.root} was made with other "
                                 f"{', '.join(changed)}; use --overwrite to start over")
            return
        if self.root.exists():
            shutil.rmtree(self.root)
        self.det_dir.mkdir(parents=True)
        self.scene_dir.mkdir(parents=True)
        fd, tmp = tempfile.mkstemp(prefix=".manifest.", dir=self.root)
        with os.fdopen(fd, "w") as fh:
            json.dump(manifest, fh, indent=1)
        os.replace(tmp, path)

    def _next(self, folder: Path) -> Path:
        return folder / f"{len(list(folder.glob('*.npz'))):05d}.npz"

    def save_detections(self, chunk: DetectChunk) -> None:
        def strings(values: list[str]) -> np.ndarray:
            return np.array(values, dtype=np.str_) if values else np.zeros(0, "U1")

        _atomic_npz(self._next(self.det_dir), {
            "done": chunk.done,
            "failed_index": np.array([f[0] for f in chunk.failed], np.int64),
            "failed_reason": strings([f[1] for f in chunk.failed]),
            "failed_message": strings([f[2] for f in chunk.failed]),
            **chunk.table.to_arrays()})

    def load_detections(self) -> list[DetectChunk]:
        chunks = []
        for path in sorted(self.det_dir.glob("*.npz")):
            with np.load(path) as z:
                failed = list(zip(z["failed_index"].tolist(), z["failed_reason"].tolist(),
                                  z["failed_message"].tolist(), strict=True))
                chunks.append(DetectChunk(z["done"], DetectionTable.from_arrays(z), failed))
        return chunks

    def save_scenes(self, scenes: np.ndarray, groups: list[list[np.ndarray]],
                    scores: list[np.ndarray]) -> None:
        """scenes (s,) scene indices; per scene its objects' detection indices and scores.

        Detection indices refer to the run's DetectionTable, whose row order (images in
        order, detections in decoder order) a resumed run rebuilds identically.
        """
        flat = [g for per_scene in groups for g in per_scene]
        _atomic_npz(self._next(self.scene_dir), {
            "scene": scenes,
            "objects_per_scene": np.array([len(g) for g in groups], np.int64),
            "members_per_object": np.array([len(g) for g in flat], np.int64),
            "members": np.concatenate(flat).astype(np.int64) if flat else np.zeros(0, np.int64),
            "score": np.concatenate(scores) if scores else np.zeros(0),
        })

    def load_scenes(self) -> tuple[list[int], list[np.ndarray], list[float]]:
        """Scene indices done, and every stored scene object's members and score."""
        done, groups, scores = [], [], []
        for path in sorted(self.scene_dir.glob("*.npz")):
            with np.load(path) as z:
                done.extend(z["scene"].tolist())
                members = np.split(z["members"], np.cumsum(z["members_per_object"])[:-1]) \
                    if len(z["members_per_object"]) else []
                groups.extend(members)
                scores.extend(z["score"].tolist())
        return done, groups, scores

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def run_manifest(model_path: Path, images: MapImages, scenes: Sequence[Sequence[int]],
                 options: MapOptions) -> dict[str, Any]:
    """What must match for --resume: the model file, the images, the scenes and options."""
    stat = Path(model_path).stat()
    digest = hashlib.sha1()
    for i, p in zip(images.ids, images.paths, strict=True):
        digest.update(f"{i}\0{p}\n".encode())
    scene_digest = hashlib.sha1(json.dumps([list(s) for s in scenes]).encode())
    return {"format": PARTIAL_FORMAT, "model": str(Path(model_path).resolve()),
            "model_bytes": stat.st_size, "model_mtime_ns": stat.st_mtime_ns,
            "images": digest.hexdigest(), "scenes": scene_digest.hexdigest(),
            "options": options.fingerprint()}


# ----------------------------------------------------------------------------- stage B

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
    order = np.argsort(det_image, kind="stable")
    starts = np.searchsorted(det_image[order], np.arange(int(det_image.max(initial=-1)) + 2))
    def of(image: int) -> np.ndarray:
        if image + 1 >= len(starts):
            return np.zeros(0, np.int64)
        return order[starts[image]:starts[image + 1]]
    return [np.concatenate([of(i) for i in s]) if s else np.zeros(0, np.int64) for s in scenes]


# ----------------------------------------------------------------------------- the run

@dataclass
class MapStats:
    """Counts and timings for the summary; seconds per stage."""

    images: int = 0
    mapped_images: int = 0
    skipped: Counter = field(default_factory=Counter)
    detections: int = 0
    scenes: int = 0
    single_view_scenes: int = 0
    objects: int = 0
    mean_views: float = float("nan")
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    def add_time(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds


@dataclass
class MapResult:
    """Everything the map layers need; labels (N,) map object per detection (-1 none)."""

    images: MapImages
    ok_image: np.ndarray  # (M,) bool: decoded and detected
    table: DetectionTable
    places: DetectionPlaces
    labels: np.ndarray
    fused: FusedObjects
    frame: LocalFrame
    classes: list[str]
    stats: MapStats


Issue = Callable[[str], None]


def run_detection_stage(detect: Callable[[Sequence[int]], Any], store: PartialStore,
                        num_images: int, feature_dim: int, stats: MapStats, issue: Issue
                        ) -> tuple[DetectionTable, np.ndarray]:
    """Stage A with resume: the stored chunks plus detections of the images not yet done.

    detect(indices) yields DetectChunks; each is stored before the next is made. Returns
    the detections of every image (rows ordered by image, then decoder order) and a mask
    of the images that were read successfully.
    """
    chunks = store.load_detections()
    done = np.zeros(num_images, dtype=bool)
    for c in chunks:
        done[c.done] = True
    todo = np.flatnonzero(~done).tolist()
    if todo:
        for chunk in detect(todo):
            store.save_detections(chunk)
            chunks.append(chunk)
            for _, _, message in chunk.failed:
                issue(message)
    ok = np.ones(num_images, dtype=bool)
    for c in chunks:
        for index, reason, _ in c.failed:
            ok[index] = False
            stats.skipped[reason] += 1
    table = DetectionTable.concat([c.table for c in chunks], feature_dim)
    order = np.argsort(table.image, kind="stable")
    table = DetectionTable(*(getattr(table, f)[order] for f in
                             ("image", "boxes_model", "boxes_image", "score", "label",
                              "features")))
    return table, ok


def run_association_stage(scorer: EdgeScorer, scenes: Sequence[Sequence[int]],
                          table: DetectionTable, store: PartialStore, options: MapOptions
                          ) -> tuple[list[np.ndarray], np.ndarray]:
    """Stage B with resume: every scene's objects, in scene batches stored as they finish."""
    done, groups, scores = store.load_scenes()
    finished = set(done)
    per_scene = scene_detections(scenes, table.image)
    todo = [s for s in range(len(scenes)) if s not in finished]
    for start in range(0, len(todo), options.scene_batch):
        batch = todo[start:start + options.scene_batch]
        # Scenes without detections need no GNN pass.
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


def merge_and_fuse(groups: list[np.ndarray], group_score: np.ndarray, table: DetectionTable,
                   places: DetectionPlaces, merge_radius_m: float
                   ) -> tuple[np.ndarray, FusedObjects]:
    """Stage C: map object per detection and the fused objects."""
    labels = merge_scene_objects(groups, group_score, table.image, table.label, places.pos,
                                 merge_radius_m)
    fused = fuse_objects(labels, places.pos, places.cam, places.bearing_deg, table.score,
                         table.label, table.image)
    return labels, fused


def map_frame(images: MapImages) -> LocalFrame:
    """The run's metric frame: around the mean camera position (see the module notes)."""
    if len(images) == 0:
        return LocalFrame(0.0, 0.0)
    return LocalFrame.around(images.lat, images.lon)


def run_map(images: MapImages, scenes: Sequence[Sequence[int]], classes: list[str],
            detect: Callable[[Sequence[int]], Any], scorer_for: Callable[..., EdgeScorer],
            localise: Callable[..., DetectionPlaces], store: PartialStore,
            options: MapOptions, feature_dim: int, stats: MapStats | None = None,
            issue: Issue | None = None) -> MapResult:
    """Stages A, B and C over a run's images and scenes, with partial results in store.

    detect(indices) -> DetectChunks (Stage A); scorer_for(table, frame) -> EdgeScorer and
    localise(table, frame) -> DetectionPlaces (Stage B); both are injectable so the stages
    can be driven by a model or, in tests, by ground truth.
    """
    stats = stats or MapStats()
    issue = issue or (lambda message: None)
    frame = map_frame(images)
    table, ok = run_detection_stage(detect, store, len(images), feature_dim, stats, issue)
    stats.mapped_images = int(ok.sum())
    stats.detections = len(table)
    if len(table) == 0 and stats.mapped_images:
        issue("no detections in any image (try a lower --score-thr)")

    t0 = time.perf_counter()
    scenes_ok = [[i for i in s if ok[i]] for s in scenes]
    stats.scenes = sum(1 for s in scenes_ok if s)
    stats.single_view_scenes = sum(1 for s in scenes_ok if len(s) == 1)
    places = localise(table, frame)
    groups, group_score = run_association_stage(scorer_for(table, frame), scenes_ok, table,
                                                store, options)
    t1 = time.perf_counter()
    stats.add_time("associate", t1 - t0)
    labels, fused = merge_and_fuse(groups, group_score, table, places, options.merge_radius_m)
    stats.add_time("merge", time.perf_counter() - t1)
    stats.objects = len(fused.east)
    stats.mean_views = float(fused.n_views.mean()) if stats.objects else float("nan")
    return MapResult(images, ok, table, places, labels, fused, frame, classes, stats)


def single_view_messages(scenes: Sequence[Sequence[int]], names: Sequence[str],
                         images: MapImages) -> list[str]:
    """One line per scene of a single image: its objects rest on one view only."""
    return [f"{images.paths[s[0]]}: scene {name} has one image: its objects are placed "
            "from this view alone (no triangulation)"
            for s, name in zip(scenes, names, strict=True) if len(s) == 1]


# ----------------------------------------------------------------------------- layers

def map_layers(result: MapResult) -> dict[str, Any]:
    """The objects, detections, cameras and rays layers (GeoDataFrames, EPSG:4326)."""
    from geograph_cli.export.vector import (
        cameras_layer,
        detections_layer,
        objects_layer,
        rays_layer,
    )

    f, frame, images, table = result.fused, result.frame, result.images, result.table
    names = np.array(result.classes, dtype=object)
    obj_lat, obj_lon = frame.to_geo(f.east, f.north) if len(f.east) else (np.zeros(0),
                                                                           np.zeros(0))
    obj_lat, obj_lon = np.atleast_1d(obj_lat), np.atleast_1d(obj_lon)
    objects = objects_layer(obj_lat, obj_lon, f.score, f.n_views, f.uncertainty_m,
                            names[f.class_index] if len(f.east) else [], np.arange(len(f.east)))
    det_lat, det_lon = frame.to_geo(result.places.pos[:, 0], result.places.pos[:, 1]) \
        if len(table) else (np.zeros(0), np.zeros(0))
    det_images = [images.ids[i] for i in table.image]
    detections = detections_layer(det_images, table.boxes_image, table.score, result.labels,
                                  np.atleast_1d(det_lat), np.atleast_1d(det_lon),
                                  names[table.label] if len(table) else [])
    ok = np.flatnonzero(result.ok_image)
    cameras = cameras_layer(images.lat[ok], images.lon[ok], images.heading_deg[ok],
                            [images.ids[i] for i in ok])
    has_obj = result.labels >= 0
    rays = rays_layer(images.lat[table.image[has_obj]], images.lon[table.image[has_obj]],
                      obj_lat[result.labels[has_obj]], obj_lon[result.labels[has_obj]],
                      result.labels[has_obj],
                      {"image": np.array([images.ids[i] for i in table.image[has_obj]],
                                         dtype=object),
                       "bearing_deg": result.places.bearing_deg[has_obj]})
    return {"objects": objects, "detections": detections, "cameras": cameras, "rays": rays}


def check_classes(wanted: Sequence[str] | None, classes: Sequence[str]) -> list[int] | None:
    """Label indices of the --class names (None: all); UsageError for an unknown name."""
    if not wanted:
        return None
    unknown = [c for c in wanted if c not in classes]
    if unknown:
        raise UsageError(f"--class {unknown[0]!r}: the model knows {', '.join(classes)}")
    return [list(classes).index(c) for c in wanted]


def require_images(inputs: MapInput, src: Path) -> None:
    """DataError when nothing is left to map."""
    if not inputs.records:
        raise DataError("no image with a usable pose to map", path=src)


def write_map_viz(result: MapResult, scenes: Sequence[Sequence[int]], names: Sequence[str],
                  out_dir: Path, issue: Issue | None = None) -> int:
    """One JPEG per scene: its views with boxes coloured by map object id. Returns count."""
    from geograph_cli.engine.samples import read_image_rgb
    from geograph_cli.export.viz import draw_view, safe_name, scene_sheet, write_jpeg

    out_dir.mkdir(parents=True, exist_ok=True)
    per_scene = scene_detections(scenes, result.table.image)
    written = 0
    for members, name, dets in zip(scenes, names, per_scene, strict=True):
        views = []
        for i in members:
            if not result.ok_image[i]:
                continue
            try:
                rgb = read_image_rgb(result.images.paths[i])
            except DataError as exc:
                if issue:
                    issue(str(exc))
                continue
            mine = dets[result.table.image[dets] == i]
            views.append(draw_view(rgb, result.table.boxes_image[mine], result.labels[mine],
                                   result.images.ids[i]))
        if views:
            write_jpeg(out_dir / f"{safe_name(name)}.jpg", scene_sheet(views))
            written += 1
    return written
