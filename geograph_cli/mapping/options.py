"""The settings of a map run, and its counts: one MapOptions holds every setting.

Thresholds are probabilities in (0, 1); ``merge_radius_m`` and ``radius_m`` are metres.
``edge_thr`` left None is WINDOW_EDGE_THRESHOLD for window association and the model's own
for scenes; ``cluster`` left None is the model's; ``fingerprint`` lists only
the settings that change the map, which a resumed run must share with the interrupted one.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.errors import UsageError
from geograph_cli.mapping.merge import JOIN_RADIUS_M
from geograph_cli.model.geograph import GeoGraphConfig

STAGES = ("read", "detect", "associate", "refine", "merge", "write")
ASSOCIATIONS = ("windows", "scenes")
OBJECT_SCORES = ("evidence", "detections")
# The edge threshold of window association. Window scores are means over windows of the
# GNN's and geometry's probabilities (edges 'mean'), not the GNN's scene probabilities the
# model's own threshold is for; 0.25 was best of 0.15-0.5 at 2 and 4 m on four fresh
# synthetic cities (docs/results-synthetic.md).
WINDOW_EDGE_THRESHOLD = 0.25
# Association rounds of a windows map, one process or torchrun (the second scores
# geometry on the cameras refined after the first).
DEFAULT_ASSOCIATION_ROUNDS = 2


# What a map made with a detector-only run says of itself (one note on stderr).
DETECTOR_ONLY_NOTE = "a detector-only run: objects associated by geometry alone (no GNN)"


# The GPS sigma (m per axis) where it is neither given nor read from drives.
DEFAULT_GPS_SIGMA_M = 2.0


# The settings that change the map; a resumed run must share them with the interrupted one.
RESULT_SETTINGS = ("score_thr", "nms_iou", "edge_thr", "cluster", "merge_radius_m", "classes",
                   "association", "window_radius_m", "edge_aggregate", "max_nodes",
                   "tile_size_m", "tile_margin_m", "min_views", "min_score", "object_score",
                   "refine", "gps_sigma_m", "heading_sigma_deg", "edges", "nested_overlap",
                   "association_rounds", "register", "smooth_track", "join_radius_m")


@dataclass(frozen=True)
class MapOptions:
    """Every setting of a map run, from the command line or the demo.

    Input: split (only its images / scenes), limit (the first N images by id), radius_m
    and views (regroup the scenes; defaults 30 m and 4 views for a photo folder).
    Model: device ('auto' | 'cpu' | 'cuda' | 'cuda:N' | 'mps', runtime.pick_device), amp
    (mixed precision on CUDA, runtime.amp_dtype), all_cores (every CPU core for the model),
    backend for the detector network ('auto' | 'torch' | 'onnxruntime' | 'openvino',
    model.backends; auto: the fastest installed), threads (CPU threads for it; None: every
    core), precision ('fp32' | 'bf16', the detector's arithmetic).
    Stages: batch_size images per detector batch, workers decoding processes, score_thr
    and nms_iou for the detector, edge_thr and cluster for association (None: the model's;
    edge_thr None with windows: WINDOW_EDGE_THRESHOLD),
    merge_radius_m for the merge, classes (None: all the model's), chunk_images / scene_batch
    (how often partial results are stored). Association: 'windows' (default: every camera
    with the cameras within window_radius_m, edge scores aggregated over windows by
    edge_aggregate 'mean' | 'max', one global clustering, tile by tile when tile_size_m > 0
    with tile_margin_m of overlap, None: 2 * window radius + 40 m; association_rounds
    rounds, each after the first scoring geometry on the cameras the previous round's
    refinement moved, the GNN's scores reused; None: DEFAULT_ASSOCIATION_ROUNDS, in one
    process and under torchrun) or 'scenes' (each scene
    alone, then scene objects merged within merge_radius_m); max_nodes caps the detections
    of one window or scene (the GNN is quadratic in them). Objects seen in fewer than
    min_views images are dropped (after objects of one class within join_radius_m that
    are seldom seen together are joined, mapping.merge.join_split_objects; 0: none),
    then those scoring under min_score (None: under
    evidence.MIN_SCORE_SHARE x the median score of the map's objects of their class;
    0 keeps all).
    object_score: 'evidence' (detection scores x views seen
    against views expected x ray consistency, mapping.evidence) or 'detections' (the mean
    detection score alone). refine: cameras and objects adjusted together after
    association (mapping.refine) with GPS sigma gps_sigma_m (m per axis; None: estimated
    from the drives as the images are read, mapping.track.estimate_gps_sigma, else
    DEFAULT_GPS_SIGMA_M) and compass sigma heading_sigma_deg; register: round 1's
    geometry on cameras registered on each other first (mapping.register, see
    registers); smooth_track: cameras' GPS fixes smoothed along their drive (the image
    names' order where that is one, else an order rebuilt from the GPS) as they are read,
    before anything uses them (mapping.track). edges: where pair scores come from: 'gnn'
    (the model), 'geometry' (per-view positions alone,
    mapping.associate.GeometryEdgeScorer), or their 'mean' or 'max'. nested_overlap: a
    box covered this much (intersection over its area) by a higher-scoring box of its
    class in its image is dropped before association (1: none).
    Output: all_layers (GeoJSON: a file per layer), viz (a folder of scene pictures),
    resume (continue OUT.partial/), overwrite.
    max_pixels: images whose header claims more pixels are skipped and counted.
    command_line: the command that asked for the run, recorded in the map (None: this
    process's arguments).
    """

    batch_size: int = 4
    workers: int = 1
    score_thr: float = 0.3
    nms_iou: float = 0.5
    edge_thr: float | None = None
    cluster: str | None = None
    merge_radius_m: float = 1.5
    classes: tuple[str, ...] | None = None
    chunk_images: int = 256
    scene_batch: int = 32
    association: str = "windows"
    window_radius_m: float = 30.0
    edge_aggregate: str = "mean"
    max_nodes: int = 256
    tile_size_m: float = 0.0
    tile_margin_m: float | None = None
    min_views: int = 2
    min_score: float | None = None
    join_radius_m: float = JOIN_RADIUS_M
    object_score: str = "evidence"
    refine: bool = True
    edges: str = "mean"
    nested_overlap: float = 0.6
    association_rounds: int | None = None
    register: bool = False
    smooth_track: bool = True
    gps_sigma_m: float | None = DEFAULT_GPS_SIGMA_M
    heading_sigma_deg: float = 2.0
    split: str | None = None
    limit: int | None = None
    radius_m: float | None = None
    views: int | None = None
    device: str = "auto"
    amp: bool = False
    all_cores: bool = True
    backend: str = "auto"
    threads: int | None = None
    precision: str = "fp32"
    all_layers: bool = False
    viz: Path | None = None
    resume: bool = False
    overwrite: bool = False
    max_pixels: int = DEFAULT_MAX_PIXELS
    command_line: str | None = None  # provenance only (the map's meta table)

    def for_model(self, config: GeoGraphConfig | None = None) -> MapOptions:
        """These options with edge_thr and cluster that were left None set to the model's
        (GeoGraphConfig's defaults when there is no model; edge_thr for windows:
        WINDOW_EDGE_THRESHOLD)."""
        config = config or GeoGraphConfig()
        default_thr = (WINDOW_EDGE_THRESHOLD if self.association == "windows"
                       else config.edge_threshold)
        return replace(
            self, edge_thr=default_thr if self.edge_thr is None else self.edge_thr,
            cluster=config.cluster if self.cluster is None else self.cluster)

    def for_detector_only(self, model: Path) -> tuple[MapOptions, str]:
        """These options for a detector-only run (no GNN, no geo net) and the note that
        says so. Pairs are scored by geometry: 'mean' and 'max' (the GNN's scores with
        geometry's) come to geometry alone without a GNN, so they fall back to it, said in
        the note; 'gnn' asks for the very scores the run lacks: UsageError naming model."""
        if self.edges == "gnn":
            raise UsageError(f"--edges gnn: {model} is a detector-only run (no GNN to score "
                             "pairs): use --edges geometry, or a run trained end to end "
                             "(geograph train --stage all)")
        taken = "" if self.edges == "geometry" else f"; --edges {self.edges} taken as geometry"
        return (replace(self, edges="geometry"),
                f"{DETECTOR_ONLY_NOTE}, placed from flat-ground ranges and triangulation "
                f"(no geo net){taken}")

    def one_round_reason(self) -> str | None:
        """Why only one association round can run (the setting, in words), or None: the
        later rounds rescore geometry on refined cameras, which needs windows, refinement
        and geometry in the edges."""
        if self.association != "windows":
            return "scenes association"
        if not self.refine:
            return "--no-refine"
        if self.edges == "gnn":
            return "--edges gnn"
        return None

    def register_unused_reason(self) -> str | None:
        """Why register would change nothing (the setting, in words), or None: it moves the
        cameras that window association's geometry is scored on."""
        if self.association != "windows":
            return "scenes association"
        if self.edges == "gnn":
            return "--edges gnn"
        return None

    def registers(self) -> bool:
        """Whether round 1 scores geometry on registered cameras: register, unless
        register_unused_reason says it would change nothing."""
        return self.register and self.register_unused_reason() is None

    def rounds(self) -> int:
        """How many association rounds a map runs (one process or torchrun): 1 where
        one_round_reason says why, else association_rounds (None: the default)."""
        if self.one_round_reason() is not None:
            return 1
        return (DEFAULT_ASSOCIATION_ROUNDS if self.association_rounds is None
                else self.association_rounds)

    def fingerprint(self) -> dict[str, Any]:
        """The options that change the result (not speed, input or output settings)."""
        data = {k: getattr(self, k) for k in RESULT_SETTINGS}
        data["classes"] = None if self.classes is None else list(self.classes)
        data["register"] = self.registers()  # what the run does
        return data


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
    refine_outliers: int = 0
    few_views_dropped: int = 0  # objects seen in fewer than min_views images
    low_score_dropped: int = 0  # objects under the score cut
    joined_objects: int = 0  # objects absorbed by a split object's other part
    join_released: int = 0  # detections that left a joined object (its image twice)
    score_cut: dict[str, float] = field(default_factory=dict)  # class -> the cut applied
    nested_duplicates: int = 0
    capped: int = 0
    refine_moved_beyond_4sigma: int = 0
    camera_shift_m: float = float("nan")
    smoothed: int = 0  # cameras moved onto their track (MapOptions.smooth_track)
    smooth_shift_m: float = float("nan")  # their mean move, metres
    smooth_by_names: bool = True  # the drive order came from the image names (else GPS)
    registered: int = 0  # cameras registered before association (MapOptions.register)
    register_shift_m: float = float("nan")  # their mean move, metres
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    def score_cut_text(self) -> str:
        """The score cuts in words: '0.43', or 'tree 0.43, sign 0.31' for several classes
        ('-' before scoring)."""
        if len(self.score_cut) == 1:
            return f"{next(iter(self.score_cut.values())):.2f}"
        return ", ".join(f"{k} {v:.2f}" for k, v in self.score_cut.items()) or "-"

    def add_time(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds
