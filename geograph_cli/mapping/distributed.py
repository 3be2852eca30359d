"""``geograph map`` on several processes or machines (torchrun): tiles per rank, one merge.

Launched by ``torchrun --nnodes N --nproc-per-node K -m geograph_cli map ...`` (WORLD_SIZE
> 1), the command's ``launched_map_run`` runs ``distributed_map_run`` on every rank
(otherwise mapping.run.map_run):

1. Every rank reads the poses (metadata only) and makes the same plan: the geographic
   tiles of ``--tile-size`` (mapping.tiles) over all cameras, each with its
   ``--tile-margin``, given to ranks by image count (largest tile first to the least
   loaded rank). A rank reads the images of its tiles' cores and margins and no others.
2. Each rank detects its images (stored in OUT.partial/rank-NNNNN/, so ``--resume``
   redoes only what a dead rank had not stored), then the ranks share which images
   could not be read (the tiles are those of the readable cameras, as in one process).
3. Each rank localises its detections and associates its tiles (windows, GNN, one
   clustering per tile; each finished tile stored); a tile keeps the objects it owns.
4. Each rank sends rank 0 (``gather_object`` over gloo) the detections of the images in
   its tiles' cores and its tiles' objects as (image, k-th detection of that image).
   Rank 0 resolves the overlap once: tiles in order, a detection claimed by an earlier
   tile is not given to a later one (exactly the one-process rule), and fuses.
5. Rank 0 sends each rank (``scatter_object_list``) the labels of the detections of the
   rank's images (cores + margins) and the fused positions of their objects; each rank
   refines its tiles (mapping.tiled_refine.refine_tile over its own rows: the objects in
   a tile's core + margin with the views of the tile's cameras) and sends rank 0 each
   tile's results: its own objects, its core cameras' poses, its detections' places.
6. Rank 0 assembles the tiles (tiled_refine.assemble_tiles, as one process does). With
   --association-rounds R (default 2, as one process) steps 3-6 run R times: after a
   round before the last, rank 0 sends each rank (``scatter_object_list``) the refined
   pose of each detection of its images (camera shift and heading shift, 3 float64 per
   detection, in rank 0's rows' order with per-image counts), each rank rebuilds its
   detections' places with DetectionPlaces.moved (as assemble_tiles does in one
   process) and associates its tiles again, geometry scored on those places and the
   GNN's window scores kept from round 1 (one CachedEdgeScorer per rank). The ranks send
   their rows once (round 1); later rounds send only their tiles' objects. Only the last
   round's tiles are stored for --resume (the earlier rounds are recomputed, as in one
   process).
7. After the last round rank 0 scores the evidence and writes the one map atomically.

Every step ends in a collective that carries each rank's status, so a rank that fails
(a bad file, a full disk) makes every rank stop with its rank and reason and nothing is
written; a rank that dies outright is reported by torchrun, and ``--resume`` continues
(refinement is not stored: it is cheap next to detection and is simply redone). The
ranks run the same per-tile code as one process with the same ``--tile-size``, so a
torchrun map equals the one-process map.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.errors import GeoGraphError, RunError, UsageError
from geograph_cli.mapping.detect import DetectChunk, DetectionTable
from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.options import MapOptions, MapStats
from geograph_cli.mapping.run import MapProgress, MapRun
from geograph_cli.mapping.store import MANIFEST_NAME, RANK_DIR, PartialStore
from geograph_cli.mapping.tiles import Tile, make_tiles

# A collective waits this long for the slowest rank: ranks finish their tiles at
# different times (hours apart at city scale), and torch's default (30 min) would abort.
COLLECTIVE_TIMEOUT = timedelta(hours=24)
# Detection columns sent to rank 0 (the node features stay on the ranks: the GNN ran there).
SENT_COLUMNS = ("image", "boxes_model", "boxes_image", "score", "label")


# --- the plan ------------------------------------------------------------------------------
def balance_tiles(loads: Sequence[int], world_size: int) -> np.ndarray:
    """(T,) rank of each tile: the largest tile first to the least loaded rank (ties: the
    lower tile index, the lower rank), so the ranks' image counts differ by at most the
    largest tile's."""
    rank = np.zeros(len(loads), dtype=np.int64)
    total = np.zeros(world_size, dtype=np.int64)
    for t in sorted(range(len(loads)), key=lambda k: (-int(loads[k]), k)):
        r = int(np.argmin(total))
        rank[t] = r
        total[r] += int(loads[t])
    return rank


@dataclass(frozen=True)
class TilePlan:
    """Which rank maps which tile. tiles: the tiles of all cameras (core + margin);
    rank_of_tile (T,); owner_rank (M,): the rank whose tile core holds each camera (it
    sends that image's detections to rank 0); world_size."""

    tiles: list[Tile]
    rank_of_tile: np.ndarray
    owner_rank: np.ndarray
    world_size: int

    def rank_of_cell(self, col: int, row: int) -> int:
        for tile, rank in zip(self.tiles, self.rank_of_tile, strict=True):
            if (tile.col, tile.row) == (col, row):
                return int(rank)
        raise KeyError((col, row))

    def images_of(self, rank: int) -> np.ndarray:
        """(m,) sorted camera indices rank reads: its tiles' cores and margins."""
        parts = [t.cameras for t, r in zip(self.tiles, self.rank_of_tile, strict=True)
                 if r == rank]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)

    def digest(self, rank: int) -> str:
        """What a resumed rank must share with the interrupted one: its tiles and images."""
        cells = [(t.col, t.row) for t, r in zip(self.tiles, self.rank_of_tile, strict=True)
                 if r == rank]
        text = json.dumps([cells, self.images_of(rank).tolist(), self.world_size])
        return hashlib.sha1(text.encode()).hexdigest()


def plan_tiles(cam_pos: np.ndarray, tile_size_m: float, margin_m: float,
               world_size: int) -> TilePlan:
    """The plan for cameras (M, 2) metres: tiles of tile_size_m with margin_m of overlap,
    balanced over world_size ranks by the images each tile reads."""
    tiles = make_tiles(cam_pos, tile_size_m, margin_m)
    rank_of_tile = balance_tiles([len(t.cameras) for t in tiles], world_size)
    owner = np.full(len(cam_pos), -1, dtype=np.int64)
    for tile, rank in zip(tiles, rank_of_tile, strict=True):
        owner[tile.core_cameras(cam_pos)] = rank
    return TilePlan(tiles, rank_of_tile, owner, world_size)


def check_distributed_options(options: MapOptions) -> None:
    """UsageError for settings a torchrun map cannot honour."""
    if not options.tile_size_m:
        raise UsageError("--tile-size: under torchrun the ranks map geographic tiles; give "
                         "a tile size in metres (e.g. --tile-size 500)")
    if options.association != "windows":
        raise UsageError("--association scenes: under torchrun only windows association "
                         "runs (it is the one that works tile by tile)")
    if options.viz is not None:
        raise UsageError("--viz: scene pictures are not drawn under torchrun (rank 0 would "
                         "read every image); run without torchrun to draw them")
    if options.register:
        raise UsageError("--register: camera registration runs in one process only (not "
                         "yet on the ranks of torchrun); run without torchrun, or drop it")


# --- what a rank reports -------------------------------------------------------------------
@dataclass
class RankReport:
    """One rank's share: tiles, images read (cores + margins), images in its own cores,
    images detected by this run (the rest came from its store), detections, objects it
    sent (the last round's), bytes it sent to rank 0 (rows and objects, then refined
    tiles; every round), bytes of labels and object positions it got back for refinement
    and, between rounds, of its detections' refined poses, and seconds per stage (every
    round's added up)."""

    rank: int
    tiles: int = 0
    images: int = 0
    owned_images: int = 0
    detected: int = 0
    detections: int = 0
    objects: int = 0
    sent_bytes: int = 0
    label_bytes: int = 0
    seconds: dict[str, float] = field(default_factory=dict)


class RankProgress(MapProgress):
    """A rank's view of the command's progress: rank 0 drives the bar (its own images) and
    the notes; every rank's problems are shown, marked with the rank."""

    def __init__(self, inner: MapProgress, rank: int) -> None:
        self.inner = inner
        self.rank = rank

    def start(self, total: int, done: int) -> None:
        if self.rank == 0:
            self.inner.start(total, done)

    def advance(self, count: int) -> None:
        if self.rank == 0:
            self.inner.advance(count)

    def issue(self, message: str) -> None:
        self.inner.issue(f"{message} (rank {self.rank})")

    def note(self, message: str) -> None:
        if self.rank == 0:
            self.inner.note(message)


# --- collectives that carry each rank's status ----------------------------------------------
def _reason(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, GeoGraphError) else f"{type(exc).__name__}: {exc}"


class _Ranks:
    """The process group's object collectives; each raises, on every rank, the first
    failure any rank reported (the failing rank re-raises its own exception)."""

    def __init__(self, rank: int, world_size: int, partial: Path) -> None:
        import torch.distributed as dist

        self.dist = dist
        self.rank = rank
        self.world_size = world_size
        self.partial = partial
        # Objects travel over gloo, also when the default group is nccl (GPU nodes).
        self.group = None if dist.get_backend() == "gloo" else dist.new_group(backend="gloo")

    def _raise_own(self, error: BaseException) -> None:
        """Raise this rank's failure naming the rank: a file system error or a RunError
        (the store's one line for an output it could not write) as a RunError, anything
        else as it is (a user's DataError or UsageError, or a bug that keeps its
        traceback)."""
        if isinstance(error, OSError | RunError):
            raise RunError(f"rank {self.rank}: {error}") from error
        raise error

    def _failed(self, statuses: Sequence[tuple[str | None, Any]],
                error: BaseException | None, step: str) -> None:
        if error is not None:
            self._raise_own(error)
        for r, (reason, _) in enumerate(statuses):
            if reason is not None:
                raise RunError(f"rank {r} failed ({step}): {reason}; no map was written "
                               f"(what the ranks finished is kept in {self.partial} for "
                               "--resume)")

    def _collective(self, step: str, call: Callable[[], None]) -> None:
        try:
            call()
        except RuntimeError as exc:  # a peer vanished (killed, out of memory)
            raise RunError(f"rank {self.rank}: lost contact with the other ranks ({step}): "
                           f"{exc}") from None

    def agree(self, step: str, value: Any = None, error: BaseException | None = None
              ) -> list[Any]:
        """Every rank's value (all_gather_object), or the first rank's failure."""
        mine = (None if error is None else _reason(error), None if error else value)
        out: list[Any] = [None] * self.world_size
        self._collective(step, lambda: self.dist.all_gather_object(out, mine,
                                                                    group=self.group))
        self._failed(out, error, step)
        return [v for _, v in out]

    def to_main(self, step: str, value: Any = None, error: BaseException | None = None
                ) -> list[tuple[str | None, Any]] | None:
        """Rank 0: every rank's (failure reason or None, value); the others: None."""
        mine = (None if error is None else _reason(error), None if error else value)
        out: list[Any] | None = [None] * self.world_size if self.rank == 0 else None
        self._collective(step, lambda: self.dist.gather_object(mine, out, dst=0,
                                                                group=self.group))
        return out

    def from_main(self, step: str, failure: tuple[int, str] | None,
                  error: BaseException | None) -> None:
        """Rank 0's verdict (the failing rank and its reason, or None) to every rank; a
        failure raises everywhere (the failing rank raises its own exception)."""
        box = [failure]
        self._collective(step, lambda: self.dist.broadcast_object_list(box, src=0,
                                                                        group=self.group))
        if error is not None:
            self._raise_own(error)
        if box[0] is not None:
            r, reason = box[0]
            raise RunError(f"rank {r} failed: {reason}; no map was written (what the ranks "
                           f"finished is kept in {self.partial} for --resume)")

    def scatter(self, step: str, values: list[Any] | None, failure: tuple[int, str] | None,
                error: BaseException | None) -> Any:
        """Rank 0's values[r] to each rank r (scatter_object_list), or rank 0's verdict
        that a rank failed (the failing rank and its reason), which raises everywhere."""
        box: list[Any] = [None]
        sent = None
        if self.rank == 0:
            sent = [(failure, None if failure or values is None else values[r])
                    for r in range(self.world_size)]
        self._collective(step, lambda: self.dist.scatter_object_list(box, sent, src=0,
                                                                      group=self.group))
        if error is not None:
            self._raise_own(error)
        verdict, value = box[0]
        if verdict is not None:
            r, reason = verdict
            raise RunError(f"rank {r} failed: {reason}; no map was written (what the ranks "
                           f"finished is kept in {self.partial} for --resume)")
        return value

    def barrier(self, step: str) -> None:
        self._collective(step, lambda: self.dist.barrier(group=self.group))


def _attempt(call: Callable[..., Any], *args: Any) -> tuple[Any, Exception | None]:
    """(call(*args), None), or (None, the exception it raised): a rank's failure is sent
    with the next collective instead of leaving the others waiting."""
    try:
        return call(*args), None
    except Exception as exc:  # reported to every rank by the next collective
        return None, exc


def _first_failure(answers: list[tuple[str | None, Any]]) -> tuple[int, str] | None:
    """(rank, reason) of the first rank whose gathered answer (reason, value) failed."""
    return next(((k, why) for k, (why, _) in enumerate(answers) if why is not None), None)


# --- the rank's own work --------------------------------------------------------------------
def detect_rank_images(detect: Callable[[Sequence[int]], Any], store: PartialStore,
                       indices: np.ndarray, progress: MapProgress, feature_dim: int
                       ) -> tuple[DetectionTable, list[tuple[int, str, str]], int]:
    """Stage A for one rank's images, with resume: their detections (rows by image, then
    decoder order), the images that failed (index, reason, message), and how many images
    this call detected."""
    chunks: list[DetectChunk] = store.load_detections()
    for message in store.take_dropped():
        progress.issue(message)
    done = set()
    for c in chunks:
        done.update(c.done.tolist())
    todo = [int(i) for i in indices if int(i) not in done]
    progress.start(len(indices), len(indices) - len(todo))
    if todo:
        for chunk in detect(todo):
            store.save_detections(chunk)
            chunks.append(chunk)
            for _, _, message in chunk.failed:
                progress.issue(message)
    failed = [f for c in chunks for f in c.failed]
    table = DetectionTable.concat([c.table for c in chunks], feature_dim)
    return table.take(np.argsort(table.image, kind="stable")), failed, len(todo)


def _encode_objects(objects: Sequence[np.ndarray], table: DetectionTable
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Objects of local rows -> (image, k-th detection of that image, members per object):
    names every rank and rank 0 agree on (each image's rows are in decoder order)."""
    if not objects:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    members = np.concatenate(objects)
    first = np.searchsorted(table.image, table.image[members], side="left")
    return (table.image[members].astype(np.int64), (members - first).astype(np.int64),
            np.array([len(g) for g in objects], np.int64))


def _rank_store(top: Path, rank: int, manifest: dict[str, Any], resume: bool) -> PartialStore:
    root = top / RANK_DIR.format(rank=rank)
    store = PartialStore(root)
    # A rank that died before its first chunk left no manifest: it starts afresh.
    store.open(manifest, resume and (root / MANIFEST_NAME).is_file())
    return store


def _prepare_top(top: Path, resume: bool) -> PartialStore:
    """Rank 0 holds OUT.partial/ (its lock) and, for a fresh run, empties it."""
    holder = PartialStore(top)
    holder.lock()
    if resume:
        if (top / MANIFEST_NAME).is_file():
            raise UsageError(f"--resume: {top} was made by a run without torchrun: resume it "
                             "the same way, or use --overwrite to start over")
        if not any(top.glob("rank-*")):
            raise UsageError(f"--resume: {top} holds no interrupted torchrun run")
        return holder
    for entry in top.iterdir():
        if entry.name == "lock":
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    return holder


def launched_map_run(src: Path, model: Path, out: Path, options: MapOptions,
                     progress: MapProgress | None = None) -> MapRun:
    """The command's entry point: mapping.run.map_run, or, launched by torchrun with
    several processes (WORLD_SIZE > 1), the same map made by the ranks together."""
    from geograph_cli.mapping.run import map_run
    from geograph_cli.runtime import DistributedContext

    ctx = DistributedContext.from_env()
    if ctx.world_size <= 1:
        return map_run(src, model, out, options, progress)
    return distributed_map_run(src, model, out, options, progress or MapProgress(), ctx)


def distributed_map_run(src: Path, model: Path, out: Path, options: MapOptions,
                        progress: MapProgress, ctx: Any) -> MapRun:
    """map_run on every rank of a torchrun launch (see the module notes); rank 0 returns
    the written map with every rank's report, the others MapRun(None, [], main=False)."""
    from geograph_cli.runtime import close_distributed, init_distributed

    check_distributed_options(options)
    init_distributed(ctx, COLLECTIVE_TIMEOUT)
    try:
        return _distributed_run(src, model, out, options, progress, ctx)
    finally:
        close_distributed()


def _distributed_run(src: Path, model: Path, out: Path, options: MapOptions,
                     progress: MapProgress, ctx: Any) -> MapRun:
    from geograph_cli.mapping.associate import (
        CachedEdgeScorer,
        GeometryEdgeScorer,
        ModelEdgeScorer,
        combined_scorer,
        map_cameras,
        window_options,
    )
    from geograph_cli.mapping.detect import nested_duplicates
    from geograph_cli.mapping.global_association import active_tiles, owned_tile_objects
    from geograph_cli.mapping.localize import localise_detections
    from geograph_cli.mapping.run import image_detector, map_frame, setup_map
    from geograph_cli.mapping.store import partial_dir, run_manifest
    from geograph_cli.mapping.windows import detections_by_camera
    from geograph_cli.runtime import pick_device

    rank, world = ctx.rank, ctx.world_size
    top = partial_dir(out)
    ranks = _Ranks(rank, world, top)
    shown = RankProgress(progress, rank)
    report = RankReport(rank)

    # 1. The plan, the same on every rank (poses only). Every rank passed the command's
    # checks once it is here, so rank 0 may make OUT.partial/ after this step.
    def plan() -> tuple[Any, Any, Any, Any, TilePlan]:
        dev = pick_device(options.device, ctx)
        # The processes of one machine share its cores (K processes: cores / K each).
        threads = max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
        setup = setup_map(src, model, options, shown if rank == 0 else MapProgress(), dev,
                          threads)
        frame = map_frame(setup.images)
        cameras = map_cameras(setup.images, frame)
        window = window_options(setup.options)
        return setup, frame, cameras, window, plan_tiles(cameras.pos, window.tile_size_m,
                                                         window.margin_m, world)

    planned, error = _attempt(plan)
    ranks.agree("reading the input", error=error)
    setup, frame, cameras, window, tile_plan = planned
    opts, images, net = setup.options, setup.images, setup.loaded.model
    stats = setup.stats
    holder, error = _attempt(lambda: _prepare_top(top, opts.resume) if rank == 0 else None)
    ranks.agree("preparing the partial results", error=error)

    manifest = {**run_manifest(setup.loaded.path, images, setup.inputs.scenes, opts),
                "rank": rank, "world_size": world, "tiles": tile_plan.digest(rank)}
    store, error = _attempt(lambda: _rank_store(top, rank, manifest, opts.resume))
    ranks.agree("opening the partial results", error=error)

    # 2. Detect this rank's images (its tiles' cores and margins), then share failures.
    mine = tile_plan.images_of(rank)
    report.images = len(mine)
    report.owned_images = int((tile_plan.owner_rank == rank).sum())
    report.tiles = int((tile_plan.rank_of_tile == rank).sum())
    rank_stats = MapStats()
    detect = image_detector(setup, shown, rank_stats)
    fdim = setup.loaded.config.detector.fpn_channels
    detected, error = _attempt(lambda: detect_rank_images(detect, store, mine, shown, fdim))
    shared = ranks.agree("detecting", None if error else
                         [(i, reason) for i, reason, _ in detected[1]], error)
    table, _, report.detected = detected
    failed = dict(pair for part in shared for pair in part)
    ok = np.ones(len(images), dtype=bool)
    ok[list(failed)] = False

    # 3.-6. Association in rounds, as one process (mapping.run.associate_in_rounds): each
    # round every rank associates its tiles, rank 0 resolves the overlaps and sends the
    # labels, every rank refines its tiles, rank 0 assembles them; between rounds rank 0
    # sends each rank its detections' refined poses, and the next round scores geometry
    # on the refined places. The last round's refinement and assembly make the map.
    rounds = opts.rounds()
    held: dict[str, Any] = {}  # this rank's rows, places (GPS, refined), tiles, scorer
    main: dict[str, Any] = {}  # rank 0: every owner's rows and places, gathered once
    result_run: MapRun | None = None
    refined: list[tuple[str | None, Any]] | None = None
    for r in range(rounds):
        last = r == rounds - 1
        step = "" if r == 0 else f", round {r + 1}"

        def associate(r: int = r, last: bool = last) -> dict[str, Any]:
            t0 = time.perf_counter()
            if r == 0:
                cameras.usable = ok
                keep = nested_duplicates(table, opts.nested_overlap)
                local = table.take(keep)
                places = localise_detections(net, images, local, frame)
                gnn: Any = ModelEdgeScorer(net, images, local, frame)
                if rounds > 1 and opts.edges != "geometry":  # the GNN's scores, kept
                    gnn = CachedEdgeScorer(gnn, local.image)
                held.update(local=local, places=places, seen=places, gnn=gnn,
                            tiles=active_tiles(cameras, window),
                            per_camera=detections_by_camera(np.asarray(local.image),
                                                            len(images)),
                            nested=int((~keep & (tile_plan.owner_rank[table.image] == rank))
                                       .sum()))
            local, seen, tiles = held["local"], held["seen"], held["tiles"]
            scorer = combined_scorer(held["gnn"],
                                     GeometryEdgeScorer(seen.pos, seen.cam, local.image),
                                     opts.edges)
            # Only the last round is stored (and counts capped windows), as in one process.
            done = store.load_scene_groups() if last else {}
            for message in store.take_dropped():
                shown.issue(message)
            capped = 0

            def count_capped(n: int) -> None:
                nonlocal capped
                capped += n

            sent: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
            report.objects = 0
            for t, tile in enumerate(tiles):
                if tile_plan.rank_of_cell(tile.col, tile.row) != rank:
                    continue
                if t in done:
                    kept = done[t]
                else:
                    assert opts.cluster is not None and opts.edge_thr is not None
                    kept = owned_tile_objects(t, tiles, cameras, local.image, local.score,
                                              seen.pos, scorer, opts.cluster, opts.edge_thr,
                                              window, held["per_camera"],
                                              count_capped if last else None)
                    if last:
                        store.save_scenes(np.array([t], np.int64), [kept],
                                          [np.array([float(local.score[g].mean())
                                                     for g in kept])])
                sent[t] = _encode_objects(kept, local)
                report.objects += len(kept)
            rank_stats.add_time("associate", time.perf_counter() - t0)
            report.detections = len(local)
            report.seconds = dict(rank_stats.seconds)
            payload: dict[str, Any] = {"tiles": sent, "capped": capped}
            if r == 0:  # the rows and their GPS places go to rank 0 once
                own = tile_plan.owner_rank[local.image] == rank
                places = held["places"]
                payload.update(rows={c: getattr(local, c)[own] for c in SENT_COLUMNS},
                               pos=places.pos[own], cam=places.cam[own],
                               bearing=places.bearing_deg[own], nested=held["nested"])
            report.sent_bytes += len(pickle.dumps((payload, report), protocol=4))
            return {"payload": payload, "report": report}

        sending, error = _attempt(associate)
        t_send = time.perf_counter()
        gathered = ranks.to_main("sending objects to rank 0" + step, sending, error)

        # Rank 0 resolves the overlaps once and sends each rank the labels of its images
        # and the positions of their objects; a failure so far stops every rank here.
        merged: dict[str, Any] | None = None
        packages: list[Any] | None = None
        failure: tuple[int, str] | None = None
        if rank == 0:
            assert gathered is not None
            failure = _first_failure(gathered)
            if failure is None:
                stats.add_time("exchange", time.perf_counter() - t_send)
                resolved, error = _attempt(_resolve, gathered, main, setup, frame, ok,
                                           failed, stats, shown, tile_plan, last)
                if error is not None:
                    failure = (0, _reason(error))
                else:
                    merged, packages = resolved
        package = ranks.scatter("sending labels to the ranks" + step, packages, failure,
                                error)

        # Each rank refines its tiles (the same refine_tile as one process) and sends the
        # tiles' results to rank 0 (a round before the last always refines: rounds() is 1
        # without refinement).
        def refine(package: Any = package) -> dict[str, Any]:
            t0 = time.perf_counter()
            report.label_bytes += len(pickle.dumps(package, protocol=4))
            results = _refine_rank_tiles(package, held, images, frame, ok, opts, tile_plan,
                                         rank) if opts.refine else []
            rank_stats.add_time("refine", time.perf_counter() - t0)
            report.seconds = dict(rank_stats.seconds)
            report.sent_bytes += len(pickle.dumps(results, protocol=4))
            return {"results": results, "report": report}

        refining, error = _attempt(refine)
        t_send = time.perf_counter()
        refined = ranks.to_main("sending refined tiles to rank 0" + step, refining, error)

        # Rank 0 assembles the tiles: after the last round it scores the evidence and
        # writes the map, before it it sends each rank the refined poses of its rows.
        shifts: list[Any] | None = None
        if rank == 0:
            assert refined is not None
            failure = _first_failure(refined)
            if failure is None:
                assert merged is not None
                stats.add_time("exchange", time.perf_counter() - t_send)
                tiles = [_decode_results(value["results"], merged["table"], len(images))
                         for _, value in refined]
                results = [t for part in tiles for t in part]
                if last:
                    own = refined[0][1]["report"].seconds.get("refine", 0.0)
                    stats.add_time("refine", own)  # every round's, rank 0's tiles
                    result_run, error = _attempt(_merge_and_write, merged, results, setup,
                                                 frame, ok, stats, src, out, shown)
                else:
                    shifts, error = _attempt(_round_shifts, merged, results, tile_plan,
                                             stats)
                if error is not None:
                    failure = (0, _reason(error))
        if last:
            ranks.from_main("writing the map", failure, error)
        else:
            mine_shift = ranks.scatter("sending refined places to the ranks" + step, shifts,
                                       failure, error)
            # No object in the round: the places stay (as one process skips refinement).
            if mine_shift is not None:
                report.label_bytes += len(pickle.dumps(mine_shift, protocol=4))
                held["seen"] = _refined_places(mine_shift, held, tile_plan, rank)

    # 7. The map is written: each rank removes its store, then rank 0 the folder.
    store.remove()
    ranks.barrier("removing the partial results")
    if rank != 0:
        return MapRun(None, [], main=False, stats=rank_stats)
    assert holder is not None and result_run is not None and refined is not None
    holder.remove()
    result_run.ranks = [value["report"] for _, value in refined]
    return result_run


# --- refinement on the ranks -----------------------------------------------------------------
def _rank_labels(table: DetectionTable, labels: np.ndarray, fused: Any, images: np.ndarray
                 ) -> dict[str, np.ndarray]:
    """Rank 0: what a rank needs to refine its tiles, for its images (m,) sorted: the
    labels of their detections (rank 0's rows, by image then decoder order) as indices
    into objects (K_r,) global object ids with their fused pos (K_r, 2) m, and counts
    (m,) rows per image (so the rank can pair them with its own rows)."""
    rows, counts = _rows_of(table, images)
    lab = labels[rows]
    objects, local = np.unique(lab[lab >= 0], return_inverse=True)
    out = np.full(len(rows), -1, dtype=np.int32)
    out[lab >= 0] = local
    pos = np.stack([fused.east, fused.north], axis=1).reshape(-1, 2)[objects]
    return {"labels": out, "objects": objects.astype(np.int64), "pos": pos, "counts": counts}


def _rows_of(table: DetectionTable, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank 0's rows (n,) of the images (m,) sorted, by image then decoder order, and
    their counts (m,) int32 per image (so a rank can pair them with its own rows)."""
    rows = np.flatnonzero(np.isin(table.image, images))
    counts = np.bincount(np.searchsorted(images, table.image[rows]), minlength=len(images))
    return rows, counts.astype(np.int32)


def _pair_rows(counts: np.ndarray, wanted: np.ndarray, local: DetectionTable
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A rank's rows (n,) paired with rank 0's rows of its images wanted (m,) sorted
    (counts (m,) per image, _rows_of): the k-th detection of an image on both sides.
    Returns known (n,) bool, the index (n,) into rank 0's rows (valid where known) and
    first (n,) the local row where each row's image starts."""
    start = np.r_[0, np.cumsum(counts)]
    at = np.minimum(np.searchsorted(wanted, local.image), max(len(wanted) - 1, 0))
    first = np.searchsorted(local.image, local.image, side="left")
    k = np.arange(len(local)) - first
    if not len(wanted):
        return np.zeros(len(local), dtype=bool), np.zeros(len(local), np.int64), first
    known = (wanted[at] == local.image) & (k < counts[at])
    return known, np.where(known, start[at] + k, 0), first


def _round_shifts(merged: dict[str, Any], results: list[Any], plan: TilePlan,
                  stats: MapStats) -> list[dict[str, np.ndarray]] | None:
    """Rank 0, between rounds: each rank's rows' refined poses from the assembled tiles,
    the shift (n, 2) m and turn (n,) deg of each detection's camera (the tile giving
    its place: tiled_refine.detection_shifts, as assemble_tiles), with counts (m,) per
    image to pair them; None when the round found no object (the places stay)."""
    from geograph_cli.mapping.tiled_refine import detection_shifts

    t0 = time.perf_counter()
    if not len(merged["fused"].east):
        return None
    shift, turn, _ = detection_shifts(results, len(merged["table"]))
    out = []
    for r in range(plan.world_size):
        rows, counts = _rows_of(merged["table"], plan.images_of(r))
        out.append({"shift": shift[rows], "turn": turn[rows], "counts": counts})
    stats.add_time("refine", time.perf_counter() - t0)
    return out


def _refined_places(package: dict[str, np.ndarray], held: dict[str, Any], plan: TilePlan,
                    rank: int) -> DetectionPlaces:
    """A rank's detections' places under the refined poses rank 0 sent
    (DetectionPlaces.moved over its GPS places, as one process rebuilds them); a row rank 0
    does not have keeps its GPS pose."""

    local: DetectionTable = held["local"]
    known, at, _ = _pair_rows(package["counts"], plan.images_of(rank), local)
    shift, turn = np.zeros((len(local), 2)), np.zeros(len(local))
    shift[known] = package["shift"].reshape(-1, 2)[at[known]]
    turn[known] = package["turn"][at[known]]
    return held["places"].moved(shift, turn)


def _refine_rank_tiles(package: dict[str, np.ndarray], held: dict[str, Any], images: Any,
                       frame: Any, ok: np.ndarray, options: MapOptions, plan: TilePlan,
                       rank: int) -> list[dict[str, Any]]:
    """A rank refines its tiles over its own rows (cores + margins) with rank 0's labels;
    each tile's result with rows named (image, k-th detection of it) and global object
    ids, as rank 0 names them."""
    from geograph_cli.mapping.tiled_refine import map_tiles, refine_options, refine_tiles

    local: DetectionTable = held["local"]
    tiles, cam_pos, margin = map_tiles(images, ok, frame, options)
    mine = np.array([t for t, tile in enumerate(tiles)
                     if plan.rank_of_cell(tile.col, tile.row) == rank], dtype=np.int64)
    if not len(mine):
        return []
    known, at, first = _pair_rows(package["counts"], plan.images_of(rank), local)
    labels = np.full(len(local), -1, dtype=np.int64)
    labels[known] = package["labels"][at[known]]
    results = refine_tiles(tiles, margin, labels, package["pos"].reshape(-1, 2), local,
                           held["places"], images, cam_pos, refine_options(options),
                           which=mine)
    out = []
    for r in results:
        image = local.image[r.rows]
        out.append({"tile": r.tile, "objects": package["objects"][r.objects],
                    "obj_pos": r.obj_pos, "uncertainty_m": r.uncertainty_m,
                    "cameras": r.cameras, "camera_shift_m": r.camera_shift_m,
                    "heading_shift_deg": r.heading_shift_deg, "image": image,
                    "k": r.rows - first[r.rows], "det_shift_m": r.det_shift_m,
                    "det_turn_deg": r.det_turn_deg, "outlier": r.outlier,
                    "failure": r.failure})
    return out


def _decode_results(results: list[dict[str, Any]], table: DetectionTable, n_images: int
                    ) -> list[Any]:
    """Rank 0: a rank's tile results -> TileRefinements over rank 0's rows (a row rank 0
    does not have, an image where the rank saw more boxes than its owner, is left out)."""
    from geograph_cli.mapping.tiled_refine import TileRefinement

    count = np.bincount(table.image, minlength=n_images)
    out = []
    for r in results:
        image = np.asarray(r["image"], np.int64)
        first = np.searchsorted(table.image, image, side="left")
        good = r["k"] < count[image]
        out.append(TileRefinement(
            r["tile"], r["objects"], r["obj_pos"], r["uncertainty_m"], r["cameras"],
            r["camera_shift_m"], r["heading_shift_deg"], (first + r["k"])[good],
            r["det_shift_m"][good], r["det_turn_deg"][good], r["outlier"][good],
            r["failure"]))
    return out


def _resolve(gathered: list[tuple[str | None, Any]], main: dict[str, Any], setup: Any,
             frame: Any, ok: np.ndarray, failed: dict[int, str], stats: MapStats,
             progress: MapProgress, plan: TilePlan, last: bool
             ) -> tuple[dict[str, Any], list[dict[str, np.ndarray]]]:
    """Rank 0, each round: the ranks' tile objects -> the map's labels and fused objects
    (overlaps resolved once), and each rank's labels for refinement. The ranks' rows and
    places come with the first round and are kept in main; the run's counts are taken
    in the last round (only its association counts capped windows, as in one process)."""
    from geograph_cli.mapping.associate import map_cameras, window_options
    from geograph_cli.mapping.global_association import (
        active_tiles,
        claim_detections,
        labels_from_objects,
    )
    from geograph_cli.mapping.merge import fuse_objects

    t1 = time.perf_counter()
    options, images, inputs = setup.options, setup.images, setup.inputs
    payloads = [value["payload"] for _, value in gathered]
    if "table" not in main:
        rows = {c: np.concatenate([p["rows"][c] for p in payloads]) for c in SENT_COLUMNS}
        order = np.argsort(rows["image"], kind="stable")  # each image comes from one rank
        main["table"] = DetectionTable(*(rows[c][order] for c in SENT_COLUMNS),
                                       np.zeros((len(order), 0), np.float16))
        main["places"] = DetectionPlaces(
            np.concatenate([p["pos"] for p in payloads]).reshape(-1, 2)[order],
            np.concatenate([p["cam"] for p in payloads]).reshape(-1, 2)[order],
            np.concatenate([p["bearing"] for p in payloads])[order])
        main["nested"] = sum(p["nested"] for p in payloads)
    table, places = main["table"], main["places"]
    first = np.searchsorted(table.image, np.arange(len(images)), side="left")
    count = np.bincount(table.image, minlength=len(images))

    cameras = map_cameras(images, frame)
    cameras.usable = ok
    tiles = active_tiles(cameras, window_options(options))
    per_tile: list[list[np.ndarray]] = [[] for _ in tiles]
    lost = 0
    for p in payloads:
        for t, (image, k, sizes) in p["tiles"].items():
            members = first[image] + k
            bad = k >= count[image]  # a rank saw more boxes in an image than its owner
            lost += int(bad.sum())
            groups = np.split(np.where(bad, -1, members), np.cumsum(sizes)[:-1]) \
                if len(sizes) else []
            per_tile[t] = [g[g >= 0] for g in groups if (g >= 0).any()]
    if lost and last:
        progress.issue(f"{lost} detection(s) of overlap images differed between ranks and "
                       "were left out of their objects")
    objects = claim_detections(per_tile, len(table))
    labels = labels_from_objects(objects, len(table))
    fused = fuse_objects(labels, places.pos, places.cam, places.bearing_deg, table.score,
                         table.label, table.image)
    packages = [_rank_labels(table, labels, fused, plan.images_of(r))
                for r in range(plan.world_size)]
    merged = {"labels": labels, "fused": fused, "table": table, "places": places}
    if not last:
        stats.add_time("merge", time.perf_counter() - t1)
        return merged, packages

    for reason in failed.values():
        stats.skipped[reason] += 1
    stats.mapped_images = int(ok.sum())
    stats.nested_duplicates = main["nested"]
    stats.detections = len(table)
    scenes_ok = [[i for i in s if ok[i]] for s in inputs.scenes]
    stats.scenes = sum(1 for s in scenes_ok if s)
    stats.single_view_scenes = sum(1 for s in scenes_ok if len(s) == 1)
    stats.capped = sum(p["capped"] for p in payloads)
    own = next(value["report"] for _, value in gathered if value["report"].rank == 0)
    for stage in ("detect", "associate"):
        stats.add_time(stage, own.seconds.get(stage, 0.0))
    stats.add_time("read", own.seconds.get("read", 0.0))
    if stats.capped:
        progress.issue(f"{stats.capped} association window(s) held more than --max-nodes "
                       f"({options.max_nodes}) detections: the nearest cameras were kept")
    merged.update(scenes_ok=scenes_ok, seconds=time.perf_counter() - t1)
    return merged, packages


def _merge_and_write(merged: dict[str, Any], tile_results: list[Any], setup: Any,
                     frame: Any, ok: np.ndarray, stats: MapStats, src: Path, out: Path,
                     progress: MapProgress) -> MapRun:
    """Rank 0: the resolved map and the ranks' refined tiles -> the one map, written."""
    from geograph_cli.export.vector import write_layers
    from geograph_cli.mapping.layers import map_layers
    from geograph_cli.mapping.provenance import map_tables
    from geograph_cli.mapping.run import complete_map, single_view_messages

    options, images, inputs = setup.options, setup.images, setup.inputs
    # complete_map counts from t1 to refinement as merge time: the resolve step's.
    t1 = time.perf_counter() - merged["seconds"]
    result = complete_map(merged["labels"], merged["fused"], merged["table"],
                          merged["places"], images, ok, frame, setup.loaded.classes, options,
                          stats, progress.issue, t1, progress, tile_results)
    for message in single_view_messages(merged["scenes_ok"], inputs.scene_names, images):
        progress.issue(message)
    t2 = time.perf_counter()
    progress.begin("write")
    written = write_layers(out, map_layers(result), overwrite=options.overwrite or
                           options.resume, all_layers=options.all_layers,
                           tables=map_tables(src, setup.loaded.path, options,
                                             setup.loaded.classes, result.stats.score_cut))
    stats.add_time("write", time.perf_counter() - t2)
    progress.end("write", f"{stats.objects} object(s) to {', '.join(str(p) for p in written)}")
    return MapRun(result, written, None, stats)
