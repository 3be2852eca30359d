"""``geograph map`` as a library: posed images -> deduplicated object map.

The stages, one module each: input (images and scenes) -> detect (Stage A: every image
once) -> localize (each detection's flat-ground + geo-net position) -> associate (Stage B:
GNN edge scores + clustering per scene) -> merge (Stage C: scene objects of overlapping
scenes -> map objects, each fused by least-squares triangulation of its bearing rays) ->
layers / viz (output). ``store`` keeps partial results so an interrupted run resumes.

``map_run(src, model, out, options, progress)`` is the one entry point the command and the
demo call: every setting comes from MapOptions, MapStats is filled here. ``run_map`` runs
the stages on given images with injectable detect / score / localise steps (tests drive
them with ground truth).

Metric frame: one LocalFrame (azimuthal equidistant) around the mean camera position of
the run; output is EPSG:4326.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.errors import UsageError
from geograph_cli.geometry import LocalFrame
from geograph_cli.mapping.associate import (
    CachedEdgeScorer,
    EdgeScorer,
    GeometryEdgeScorer,
    camera_hfov_deg,
    combined_scorer,
    map_cameras,
    run_association_stage,
    run_window_association,
)
from geograph_cli.mapping.detect import DetectionTable, MapImages, nested_duplicates
from geograph_cli.mapping.evidence import class_score_cuts, drop_objects, score_by_evidence
from geograph_cli.mapping.global_association import CameraSet, labels_from_objects
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.merge import (
    FusedObjects,
    fuse_objects,
    join_and_refit,
    merge_and_fuse,
)
from geograph_cli.mapping.options import DEFAULT_GPS_SIGMA_M, MapOptions, MapStats
from geograph_cli.mapping.refine import RefineError, gps_sigma_hint, refine_map
from geograph_cli.mapping.register import RegisterOptions, register_cameras
from geograph_cli.mapping.result import MapResult
from geograph_cli.mapping.store import PartialStore
from geograph_cli.mapping.tiled_refine import (
    TileRefinement,
    assemble_tiles,
    map_tiles,
    refine_options,
    refine_tiles,
)
from geograph_cli.mapping.tiles import Tile
from geograph_cli.mapping.track import images_gps_sigma, smoothed_images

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
    for message in store.take_dropped():
        issue(message)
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
    table = table.take(order)
    return table, ok


def map_frame(images: MapImages) -> LocalFrame:
    """The run's metric frame: around the mean camera position (see the module notes)."""
    if len(images) == 0:
        return LocalFrame(0.0, 0.0)
    return LocalFrame.around(images.lat, images.lon)


def run_map(images: MapImages, scenes: Sequence[Sequence[int]], classes: list[str],
            detect: Callable[[Sequence[int]], Any], scorer_for: Callable[..., EdgeScorer],
            localise: Callable[..., DetectionPlaces], store: PartialStore,
            options: MapOptions, feature_dim: int, stats: MapStats | None = None,
            issue: Issue | None = None, progress: MapProgress | None = None) -> MapResult:
    """Stages A, B and C over a run's images and scenes, with partial results in store.

    detect(indices) -> DetectChunks (Stage A); scorer_for(table, frame) -> EdgeScorer and
    localise(table, frame) -> DetectionPlaces (Stage B); both are injectable so the stages
    can be driven by a model or, in tests, by ground truth. progress hears the end of
    detect and the stages after it (MapProgress.begin / end).
    """
    stats = stats or MapStats()
    issue = issue or (lambda message: None)
    progress = progress or MapProgress()
    options = options.for_model()  # edge_thr / cluster left None: GeoGraphConfig's defaults
    require_gps_sigma(options)
    frame = map_frame(images)
    table, ok = run_detection_stage(detect, store, len(images), feature_dim, stats, issue)
    stats.mapped_images = int(ok.sum())
    keep = nested_duplicates(table, options.nested_overlap)
    stats.nested_duplicates = int((~keep).sum())
    table = table.take(keep)
    stats.detections = len(table)
    if len(table) == 0 and stats.mapped_images:
        issue("no detections in any image (try a lower --score-thr)")
    progress.end("detect", f"{stats.mapped_images} image(s), {stats.detections} detection(s)")
    progress.begin("associate")

    t0 = time.perf_counter()
    scenes_ok = [[i for i in s if ok[i]] for s in scenes]
    stats.scenes = sum(1 for s in scenes_ok if s)
    stats.single_view_scenes = sum(1 for s in scenes_ok if len(s) == 1)
    places = localise(table, frame)

    def capped(count: int) -> None:  # windows / scenes over options.max_nodes
        stats.capped += count

    gnn = scorer_for(table, frame)
    if options.association == "windows":
        cameras = map_cameras(images, frame)
        cameras.usable = ok
        labels, fused = associate_in_rounds(gnn, cameras, table, places, images, frame,
                                            store, options, capped, stats)
        t1 = time.perf_counter()
    else:
        scorer = combined_scorer(gnn, GeometryEdgeScorer(places.pos, places.cam, table.image),
                                 options.edges)
        groups, group_score = run_association_stage(scorer, scenes_ok, table, store, options,
                                                    capped)
        t1 = time.perf_counter()
        labels, fused = merge_and_fuse(groups, group_score, table, places,
                                       options.merge_radius_m)
    for message in store.take_dropped():
        issue(message)
    stats.add_time("associate", t1 - t0)
    rounds = options.rounds()
    registered = (f", {stats.registered} camera(s) registered first (moved "
                  f"{stats.register_shift_m:.2f} m on average)" if stats.registered else "")
    progress.end("associate", f"{len(table)} detection(s) -> {len(fused.east)} object(s)"
                              + (f" in {rounds} rounds" if rounds > 1 else "") + registered)
    if stats.capped:
        issue(f"{stats.capped} association window(s) or scene(s) held more than --max-nodes "
              f"({options.max_nodes}) detections: the nearest cameras (or, alone, the "
              "highest-scoring boxes) were kept")
    return complete_map(labels, fused, table, places, images, ok, frame, classes, options,
                        stats, issue, t1, progress)


def associate_in_rounds(gnn: EdgeScorer, cameras: CameraSet, table: DetectionTable,
                        places: DetectionPlaces, images: MapImages, frame: LocalFrame,
                        store: PartialStore, options: MapOptions,
                        on_capped: Callable[[int], None] | None = None,
                        stats: MapStats | None = None
                        ) -> tuple[np.ndarray, FusedObjects]:
    """Window association in options.rounds() rounds: labels (N,) and fused objects.

    Round 1 scores geometry on the GPS poses, or where options.registers() on the cameras
    registered on each other (mapping.register; stats counts them and their mean move).
    Each later round refines the cameras with the previous round's objects and scores
    geometry on the refined per-view places, where two views of one tree agree far better
    than under GPS noise; the GNN's window scores are computed once (CachedEdgeScorer).
    Only the last round is stored (resume) and counts capped windows; objects are always
    fused from the GPS places, since refinement proper comes after association.
    """
    rounds = options.rounds()
    if rounds > 1 and options.edges != "geometry":
        gnn = CachedEdgeScorer(gnn, table.image)
    seen = places
    if options.registers():
        seen = registered_places(places, table, cameras, len(images), options, stats)
    # Every round before the last refines tile by tile as the final one does, so a tiled
    # map refines in tiles throughout; the tiles depend only on the cameras.
    tiled = None
    if rounds > 1 and options.tile_size_m:
        usable = (cameras.usable if cameras.usable is not None
                  else np.ones(len(images), dtype=bool))
        tiled = map_tiles(images, usable, frame, options)
    for r in range(rounds):
        last = r == rounds - 1
        scorer = combined_scorer(gnn, GeometryEdgeScorer(seen.pos, seen.cam, table.image),
                                 options.edges)
        groups = run_window_association(scorer, cameras, table, seen.pos,
                                        store if last else None, options,
                                        on_capped if last else None)
        labels = labels_from_objects(groups, len(table))
        fused = fuse_objects(labels, places.pos, places.cam, places.bearing_deg, table.score,
                             table.label, table.image)
        if not last and len(fused.east):
            # A failed solve keeps the GPS places (refine_stage's own fallback), silently:
            # the final refinement reports it if it fails again.
            seen = refine_stage(labels, fused, table, places, images, options, MapStats(),
                                lambda message: None, tiled)[2]
    return labels, fused


def registered_places(places: DetectionPlaces, table: DetectionTable, cameras: CameraSet,
                      num_images: int, options: MapOptions, stats: MapStats | None = None
                      ) -> DetectionPlaces:
    """The detections' places on cameras registered on their neighbours' views
    (mapping.register, within options' GPS and compass sigmas); stats gets how many
    cameras were registered and their mean move (metres)."""
    registration = register_cameras(places, table.image, table.label, num_images,
                                    options.gps_sigma_m, options.heading_sigma_deg,
                                    RegisterOptions(radius_m=options.window_radius_m),
                                    cameras.usable)
    if stats is not None and registration.registered.any():
        stats.registered = int(registration.registered.sum())
        stats.register_shift_m = float(np.hypot(
            *registration.shift_m[registration.registered].T).mean())
    return registration.places(places, table.image)


def complete_map(labels: np.ndarray, fused: FusedObjects, table: DetectionTable,
                 places: DetectionPlaces, images: MapImages, ok: np.ndarray,
                 frame: LocalFrame, classes: list[str], options: MapOptions, stats: MapStats,
                 issue: Issue, t1: float, progress: MapProgress | None = None,
                 tile_results: list[TileRefinement] | None = None) -> MapResult:
    """After association and fusion: refinement (if asked), evidence scores and
    --min-views; t1 is when association ended (fusion counts as merge time).
    tile_results: the tiles' refinements made elsewhere (torchrun ranks), to assemble."""
    progress = progress or MapProgress()
    shifts = None
    if options.refine and len(fused.east):
        t2 = time.perf_counter()
        stats.add_time("merge", t2 - t1)
        progress.begin("refine")
        tiled = map_tiles(images, ok, frame, options) if options.tile_size_m else None
        labels, fused, places, shifts = refine_stage(labels, fused, table, places, images,
                                                     options, stats, issue, tiled,
                                                     tile_results)
        t1 = time.perf_counter()
        stats.add_time("refine", t1 - t2)
        progress.end("refine", f"cameras moved {stats.camera_shift_m:.2f} m on average, "
                               f"{stats.refine_outliers} outlier detection(s)")
    progress.begin("merge")
    labels, fused = join_stage(labels, fused, table, places, options, stats)
    labels, fused = evidence_stage(labels, fused, table, places, images, ok, frame, classes,
                                   options, stats, None if shifts is None else shifts[0])
    stats.add_time("merge", time.perf_counter() - t1)
    stats.objects = len(fused.east)
    joined = (f"{stats.joined_objects} split object(s) joined, " if stats.joined_objects
              else "")
    progress.end("merge", f"{stats.objects} object(s) ({joined}{stats.few_views_dropped} seen in "
                          f"fewer than {options.min_views} image(s) and "
                          f"{stats.low_score_dropped} scoring under "
                          f"{stats.score_cut_text()} dropped)")
    stats.mean_views = float(fused.n_views.mean()) if stats.objects else float("nan")
    reason = empty_map_reason(stats, options)
    if reason is not None:
        issue(reason)
    return MapResult(images, ok, table, places, labels, fused, frame, classes, stats,
                     *(shifts or (None, None)))


def empty_map_reason(stats: MapStats, options: MapOptions) -> str | None:
    """Why a map of detections kept no object, in words (None: it kept some, or had no
    detection to keep, which run_map already reports): an empty map is still written, and
    its user needs to know which setting emptied it."""
    if stats.objects or not stats.detections:
        return None
    if stats.refine_outliers >= stats.detections:
        why = ("refinement left every detection out of its object (the GPS or compass "
               "error may be larger than --gps-sigma / --heading-sigma)")
    elif stats.few_views_dropped and not stats.low_score_dropped:
        why = f"every object was seen in fewer than --min-views {options.min_views} image(s)"
    elif stats.low_score_dropped and not stats.few_views_dropped:
        why = f"every object scored under the score cut ({stats.score_cut_text()}, --min-score)"
    elif stats.few_views_dropped or stats.low_score_dropped:
        why = (f"{stats.few_views_dropped} object(s) were seen in fewer than --min-views "
               f"{options.min_views} image(s) and {stats.low_score_dropped} scored under the "
               f"score cut ({stats.score_cut_text()})")
    else:
        why = "no detection formed an object"
    return f"the map has no objects: {why}; it is written empty"


def refine_stage(labels: np.ndarray, fused: FusedObjects, table: DetectionTable,
                 places: DetectionPlaces, images: MapImages, options: MapOptions,
                 stats: MapStats, issue: Issue,
                 tiled: tuple[list[Tile], np.ndarray, float] | None = None,
                 tile_results: list[TileRefinement] | None = None
                 ) -> tuple[np.ndarray, FusedObjects, DetectionPlaces,
                            tuple[np.ndarray, np.ndarray]]:
    """Cameras and objects refined together (mapping.refine); detections beyond the gate
    leave their objects. tiled: (tiles, camera GPS (M, 2) m, margin m) to refine tile by
    tile (mapping.tiled_refine; one tile or None: the whole map at once), tile_results:
    the tiles already refined (torchrun ranks). Returns labels, objects, the detections'
    refined places and the per-image (camera shift (M, 2) m, heading shift (M,) deg)."""
    pos = np.stack([fused.east, fused.north], axis=1).reshape(-1, 2)
    settings = refine_options(options)
    if tiled is not None and (len(tiled[0]) > 1 or tile_results is not None):
        tiles, cam_pos, margin = tiled
        if tile_results is None:
            tile_results = refine_tiles(tiles, margin, labels, pos, table, places, images,
                                        cam_pos, settings)
        for r in tile_results:
            if r.failure is not None:
                issue(f"refine: tile {tiles[r.tile].col},{tiles[r.tile].row}: {r.failure}: "
                      "its cameras keep their GPS poses")
        refined = assemble_tiles(tile_results, pos, places, len(images), options.gps_sigma_m)
    else:
        try:
            refined = refine_map(labels, pos, table, places, images, settings)
        except RefineError as exc:
            issue(f"refine: {exc}: the map keeps the GPS poses")
            n = len(images)
            return labels, fused, places, (np.zeros((n, 2)), np.zeros(n))
    stats.refine_outliers = int(refined.outlier.sum())
    stats.refine_moved_beyond_4sigma = refined.moved_beyond_4sigma
    if refined.moved_beyond_4sigma:
        issue(f"refine: {refined.moved_beyond_4sigma} camera(s) moved more than 4 x "
              f"--gps-sigma ({4 * options.gps_sigma_m:g} m) from their GPS position")
    moved = np.hypot(*refined.camera_shift_m.T)
    stats.camera_shift_m = float(np.mean(moved[np.unique(table.image)])) if len(table) \
        else 0.0
    hint = gps_sigma_hint(refined.camera_shift_m[np.unique(table.image)], options.gps_sigma_m)
    if hint is not None:
        issue(hint)
    kept = np.where(refined.outlier, -1, labels)
    alive = np.bincount(kept[kept >= 0], minlength=len(pos)) > 0
    kept = drop_objects(kept, alive)
    new_places = DetectionPlaces(refined.det_pos, refined.det_cam, refined.det_bearing_deg)
    refit = fuse_objects(kept, new_places.pos, new_places.cam, new_places.bearing_deg,
                           table.score, table.label, table.image)
    obj = refined.obj_pos[alive]
    unc = refined.uncertainty_m[alive]
    unc = np.where(np.isfinite(unc), unc, refit.uncertainty_m)
    refit = replace(refit, east=obj[:, 0].copy(), north=obj[:, 1].copy(), uncertainty_m=unc)
    return kept, refit, new_places, (refined.camera_shift_m, refined.heading_shift_deg)


def join_stage(labels: np.ndarray, fused: FusedObjects, table: DetectionTable,
               places: DetectionPlaces, options: MapOptions, stats: MapStats
               ) -> tuple[np.ndarray, FusedObjects]:
    """Objects that association split, joined within options.join_radius_m on the
    (refined) places (merge.join_and_refit); stats counts the objects absorbed and the
    detections that left. Returns labels (N,) and objects."""
    joined = join_and_refit(labels, fused, places.pos, places.cam, places.bearing_deg,
                            table.score, table.label, table.image, options.join_radius_m)
    stats.joined_objects = len(fused.east) - len(joined.fused.east)
    stats.join_released = joined.released
    return joined.labels, joined.fused


def evidence_stage(labels: np.ndarray, fused: FusedObjects, table: DetectionTable,
                   places: DetectionPlaces, images: MapImages, ok: np.ndarray,
                   frame: LocalFrame, classes: Sequence[str], options: MapOptions,
                   stats: MapStats, camera_shift_m: np.ndarray | None = None
                   ) -> tuple[np.ndarray, FusedObjects]:
    """Objects scored by their evidence (mapping.evidence); those seen in fewer than
    options.min_views images dropped, then those under their class's score cut
    (options.min_score; counts and the cut per class name into stats). camera_shift_m
    (M, 2): refined minus GPS camera positions, if refined. Returns the new labels (N,)
    and objects."""
    cameras = map_cameras(images, frame)
    if camera_shift_m is not None:
        cameras.pos = cameras.pos + camera_shift_m
    hfov = camera_hfov_deg(images)
    pos = np.stack([fused.east, fused.north], axis=1).reshape(-1, 2)
    score, expected, residual = score_by_evidence(
        labels, pos, fused.score, fused.n_views, table.image, places.cam, places.bearing_deg,
        cameras.pos[ok], cameras.heading_deg[ok], hfov[ok])
    fused = replace(fused, score=score if options.object_score == "evidence" else fused.score,
                    expected_views=expected, residual_m=residual, detection_score=fused.score)
    keep = fused.n_views >= options.min_views
    # The cut is taken over the whole map's objects at once, so tiles and torchrun ranks
    # (which assemble here) drop the same objects as one piece.
    cuts = class_score_cuts(fused.score[keep], fused.class_index[keep], options.min_score)
    cut = np.zeros(len(fused.score))
    for c, value in cuts.items():
        cut[fused.class_index == c] = value
    low = keep & (fused.score < cut)
    stats.few_views_dropped = int((~keep).sum())
    stats.low_score_dropped = int(low.sum())
    stats.score_cut = {classes[c]: v for c, v in cuts.items()}
    keep &= ~low
    return drop_objects(labels, keep), fused.take(keep)


def single_view_messages(scenes: Sequence[Sequence[int]], names: Sequence[str],
                         images: MapImages) -> list[str]:
    """One line per scene of a single image: its objects rest on one view only."""
    return [f"{images.paths[s[0]]}: scene {name} has one image: its objects are placed "
            "from this view alone (no triangulation)"
            for s, name in zip(scenes, names, strict=True) if len(s) == 1]


def check_classes(wanted: Sequence[str] | None, classes: Sequence[str]) -> list[int] | None:
    """Label indices of the --class names (None: all); UsageError for an unknown name."""
    if not wanted:
        return None
    unknown = [c for c in wanted if c not in classes]
    if unknown:
        raise UsageError(f"--class {unknown[0]!r}: the model knows {', '.join(classes)}")
    return [list(classes).index(c) for c in wanted]


class MapProgress:
    """What a map run reports as it goes; the defaults report nothing.

    begin(stage, total) / end(stage, summary): a stage ('read', 'associate', 'refine',
    'merge', 'write'; total None: size unknown) starts / ends, summary its counts in
    words; start(total, done): the detect stage begins on total images, done of them
    already (a resumed run), advance(count): count more images detected, end('detect', ...)
    closes it; issue(message): one problem (a skipped image, a scene of one view);
    note(message): information.
    """

    def begin(self, stage: str, total: int | None = None) -> None:
        pass

    def end(self, stage: str, summary: str) -> None:
        pass

    def start(self, total: int, done: int) -> None:
        pass

    def advance(self, count: int) -> None:
        pass

    def issue(self, message: str) -> None:
        pass

    def note(self, message: str) -> None:
        pass


@dataclass
class MapRun:
    """A finished map run: the result, the files written and the scene pictures made
    (under torchrun, also what each rank did)."""

    result: MapResult | None  # None on the ranks other than 0 of a torchrun run
    written: list[Path]
    viz_count: int | None = None
    stats: MapStats = field(default_factory=MapStats)
    main: bool = True  # the process that wrote the map (rank 0) prints the summary
    ranks: list[Any] = field(default_factory=list)  # mapping.distributed.RankReport each


@dataclass
class MapSetup:
    """What a map run starts from: the loaded model, the options with the model's
    defaults, the --class labels kept, the input (records, scenes, notes) and its images."""

    loaded: Any  # model.loading.LoadedModel
    options: MapOptions
    keep_labels: list[int] | None
    inputs: Any  # mapping.input.MapInput
    images: MapImages
    stats: MapStats
    backend: str = "torch"  # what runs the detector network (model.backends)
    device: Any = None  # torch.device the model is on


def setup_map(src: Path, model: Path, options: MapOptions, progress: MapProgress,
              dev: Any, threads: int | None = None) -> MapSetup:
    """Load the model on dev (checked before any work: RunError; a detector-only run is
    taken by mapping.detect.mapping_model, geometry edges) and read the input's
    poses (headers and metadata only, no pixels); an unknown --class is a UsageError, no
    usable image a DataError. threads: CPU threads for the model (None: every core)."""
    from geograph_cli.mapping.detect import is_detector_only, mapping_model
    from geograph_cli.mapping.input import (
        class_mismatch,
        read_map_input,
        require_images,
        skip_reason,
    )
    from geograph_cli.model.backends import resolve_backend
    from geograph_cli.model.loading import load_model
    from geograph_cli.runtime import set_cpu_threads

    # Checkpoint problems stop here, before any work. A detector-only run maps by geometry.
    loaded = mapping_model(load_model(model, dev))
    if is_detector_only(loaded.model):
        options, kind_note = options.for_detector_only(loaded.path)
        progress.note(f"note: {kind_note}")
    cfg = loaded.config
    keep_labels = check_classes(options.classes, loaded.classes)
    options = options.for_model(cfg)
    backend = resolve_backend(options.backend, dev)
    if options.backend == "auto":
        progress.note(f"note: detector backend {backend} (the fastest installed; "
                      f"--backend to choose)")
    if dev.type == "cpu" and (options.all_cores or options.threads):
        set_cpu_threads(options.threads or threads)

    stats = MapStats()
    t0 = time.perf_counter()
    progress.begin("read")
    inputs = read_map_input(src, options.split, options.limit, options.radius_m, options.views,
                            max_pixels=options.max_pixels)
    for note in inputs.notes:
        progress.note(f"note: {note}")
    stats.images = len(inputs.records) + len(inputs.skipped)
    for item in inputs.skipped:
        stats.skipped[skip_reason(item.reason)] += 1
        progress.issue(f"{item.path}: {item.reason}")
    require_images(inputs, src)
    mismatch = class_mismatch(inputs, loaded.classes, src)
    if mismatch is not None:
        progress.issue(mismatch)
    images = MapImages.from_records(inputs.records, inputs.paths, cfg.detector.image_size)
    options, sigma_note = with_gps_sigma(images, options)
    if sigma_note is not None:
        progress.note(f"note: {sigma_note}")
    images = track_smoothed(images, options, stats)
    stats.add_time("read", time.perf_counter() - t0)
    order = "the image names" if stats.smooth_by_names else "their GPS"
    smoothed = (f", {stats.smoothed} camera(s) smoothed along their track (drive order "
                f"from {order}; moved {stats.smooth_shift_m:.2f} m on average)"
                if stats.smoothed else "")
    progress.end("read", f"{len(images)} image(s) in {len(inputs.scenes)} scene(s), "
                         f"{len(inputs.skipped)} skipped{smoothed}")
    return MapSetup(loaded, options, keep_labels, inputs, images, stats, backend, dev)


def with_gps_sigma(images: MapImages, options: MapOptions) -> tuple[MapOptions, str | None]:
    """The options with gps_sigma_m set: as given, or (None) estimated from how the
    images' GPS fixes scatter along their drives (mapping.track.estimate_gps_sigma), else
    DEFAULT_GPS_SIGMA_M; and a line saying which, for the user (None where given)."""
    if options.gps_sigma_m is not None:
        return options, None
    estimate = images_gps_sigma(images)
    if estimate is None:
        return (replace(options, gps_sigma_m=DEFAULT_GPS_SIGMA_M),
                f"GPS error taken as {DEFAULT_GPS_SIGMA_M:g} m per axis (too few cameras "
                "along drives to read it; --gps-sigma to give it)")
    sigma = round(estimate.sigma_m, 2)
    return (replace(options, gps_sigma_m=sigma),
            f"GPS error read from the drives: {sigma:g} m per axis ({estimate.windows} "
            "stretches of 5 cameras; --gps-sigma to give it)")


def require_gps_sigma(options: MapOptions) -> float:
    """options.gps_sigma_m, which the stages need set (ValueError while it is None)."""
    if options.gps_sigma_m is None:
        raise ValueError("options.gps_sigma_m is None: set it with with_gps_sigma on the "
                         "fixes as read, before the track smoothing")
    return options.gps_sigma_m


def track_smoothed(images: MapImages, options: MapOptions, stats: MapStats | None = None
                   ) -> MapImages:
    """The images the map works from: with options.smooth_track their GPS fixes smoothed
    along their drives (mapping.track); stats gets how many moved and how far."""
    if not options.smooth_track:
        return images
    images, track = smoothed_images(images, require_gps_sigma(options))
    if stats is not None and track.smoothed.any():
        stats.smoothed = int(track.smoothed.sum())
        stats.smooth_shift_m = float(np.hypot(*track.shift_m[track.smoothed].T).mean())
        stats.smooth_by_names = track.by_names
    return images


def image_detector(setup: MapSetup, progress: MapProgress, stats: MapStats
                   ) -> Callable[[Sequence[int]], Any]:
    """detect(indices) -> DetectChunks of those images (Stage A), reporting progress and
    adding read / detect times to stats."""
    from geograph_cli.mapping.detect import BatchDetector, detect_images
    from geograph_cli.model.backends import make_backend

    options, net = setup.options, setup.loaded.model
    # The backend (an ONNX export, a runtime that may refuse its file) is made here, so
    # map_run calls this before it opens any output.
    detector = BatchDetector(net, options.score_thr, options.nms_iou, setup.keep_labels,
                             make_backend(setup.backend, net.detector, setup.device,
                                          setup.loaded.path, options.threads,
                                          note=lambda m: progress.note(f"note: {m}"),
                                          precision=options.precision))

    def detect(indices: Sequence[int]):  # type: ignore[no-untyped-def]
        return detect_images(detector, setup.images, indices, options.batch_size,
                             options.workers, options.chunk_images,
                             on_progress=progress.advance, timer=stats.add_time,
                             max_pixels=options.max_pixels)

    return detect


def map_run(src: Path, model: Path, out: Path, options: MapOptions,
            progress: MapProgress | None = None) -> MapRun:
    """Map the posed images of src (a photo folder or a prepared DATA) with the model of
    a run folder or .pt, write the layers to out (.gpkg / .geojson) and return the run.

    The checkpoint is checked before any work (RunError); an unknown --class is a
    UsageError; no usable image is a DataError. Partial results go to OUT.partial/ and are
    removed when the map is written; a KeyboardInterrupt leaves them for options.resume.
    One process: under torchrun, mapping.distributed.launched_map_run splits the run.
    """
    from geograph_cli.export.vector import write_layers
    from geograph_cli.mapping.associate import ModelEdgeScorer
    from geograph_cli.mapping.layers import map_layers
    from geograph_cli.mapping.localize import localise_detections
    from geograph_cli.mapping.provenance import map_tables
    from geograph_cli.mapping.store import partial_dir, refuse_single_process_resume, run_manifest
    from geograph_cli.mapping.viz import write_map_viz
    from geograph_cli.runtime import DistributedContext, amp_dtype, amp_note, autocast, pick_device

    progress = progress or MapProgress()
    dev = pick_device(options.device, DistributedContext())
    amp = amp_dtype(dev, options.amp)
    if amp_note(dev, options.amp):
        progress.note(f"note: {amp_note(dev, options.amp)}")
    setup = setup_map(src, model, options, progress, dev)
    net, cfg, options = setup.loaded.model, setup.loaded.config, setup.options
    inputs, images, stats = setup.inputs, setup.images, setup.stats

    if options.resume:
        refuse_single_process_resume(partial_dir(out))
    detect = image_detector(setup, progress, stats)  # before any output: it may fail
    store = PartialStore(partial_dir(out))
    store.open(run_manifest(setup.loaded.path, images, inputs.scenes, options), options.resume)
    progress.start(len(images), sum(len(c.done) for c in store.load_detections())
                   if options.resume else 0)

    with autocast(dev, amp):  # the model's forwards in mixed precision (--amp on CUDA)
        result = run_map(
            images, inputs.scenes, setup.loaded.classes, detect,
            lambda table, frame: ModelEdgeScorer(net, images, table, frame),
            lambda table, frame: localise_detections(net, images, table, frame),
            store, options, cfg.detector.fpn_channels, stats, progress.issue, progress)
    for message in single_view_messages(
            [[i for i in s if result.ok_image[i]] for s in inputs.scenes], inputs.scene_names,
            images):
        progress.issue(message)

    t1 = time.perf_counter()
    progress.begin("write")
    written = write_layers(out, map_layers(result),
                           overwrite=options.overwrite or options.resume,
                           all_layers=options.all_layers,
                           tables=map_tables(src, setup.loaded.path, options,
                                             setup.loaded.classes, result.stats.score_cut))
    viz_count = None
    if options.viz is not None:
        viz_count = write_map_viz(result, inputs.scenes, inputs.scene_names, options.viz,
                                  progress.issue)
    stats.add_time("write", time.perf_counter() - t1)
    progress.end("write", f"{stats.objects} object(s) to {', '.join(str(p) for p in written)}")
    store.remove()
    return MapRun(result, written, viz_count, stats)
