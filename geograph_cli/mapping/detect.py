"""Stage A: every image decoded once and run through the detector.

``MapImages`` holds the run's posed images, (M,) each, with camera dicts at model-input
size. ``detect_images`` decodes and resizes them in DataLoader workers (``ImageReader``;
a missing, unreadable or truncated file is a failure naming it, not an exception) and runs
the detector network through a backend (``BatchDetector``; torch, ONNX Runtime or
OpenVINO, model.backends) on batches, keeping per detection its boxes in model-input and
original pixels (xyxy), score, label and the node feature at its anchor cell (float16)
in a ``DetectionTable``, yielded in chunks so they can be stored as they come.
``cached_scene_batch`` rebuilds the camera part of a SceneBatch from the table's images
for the later stages. ``mapping_model`` takes a detector-only run's network into the
shape the stages read (``DetectorOnlyModel``: no GNN, no geo net).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.data.images import read_image_rgb, scaled_camera, to_tensor_image
from geograph_cli.data.records import CameraRecord
from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame
from geograph_cli.model.backends import DetectorBackend, TorchBackend
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.checkpoint import DETECTOR_KIND
from geograph_cli.model.detector import DetectionDecoder, DetectorOutput, EfficientDetNet
from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel
from geograph_cli.model.graph import flatten_pyramid, gather_node_features
from geograph_cli.model.loading import LoadedModel


@dataclass
class MapImages:
    """The posed images of a map run, (M,) each; camera dicts at model-input size.

    lat / lon are the positions the map works from; gps_lat / gps_lon the fixes as read
    where those differ (track smoothing, mapping.track), else None."""

    ids: list[str]
    paths: list[Path]
    lat: np.ndarray
    lon: np.ndarray
    heading_deg: np.ndarray
    height_m: np.ndarray
    cameras: list[dict[str, Any]]
    gps_lat: np.ndarray | None = None
    gps_lon: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def fixes(self) -> tuple[np.ndarray, np.ndarray]:
        """(lat, lon) (M,) each: the GPS fixes as read, smoothed or not."""
        return (self.lat if self.gps_lat is None else self.gps_lat,
                self.lon if self.gps_lon is None else self.gps_lon)

    @classmethod
    def from_records(cls, records: Sequence[CameraRecord], paths: Sequence[Path],
                     input_hw: tuple[int, int]) -> MapImages:
        """From camera records and their image files, for a model input (H, W)."""
        in_h, in_w = input_hw
        return cls(
            ids=[r.image_id for r in records], paths=[Path(p) for p in paths],
            lat=np.array([r.lat for r in records], dtype=float),
            lon=np.array([r.lon for r in records], dtype=float),
            heading_deg=np.array([r.heading_deg for r in records], dtype=float),
            height_m=np.array([r.height_m for r in records], dtype=float),
            cameras=[scaled_camera(r.camera, in_w, in_h) for r in records],
        )


def read_model_input(path: Path, input_hw: tuple[int, int],
                     max_pixels: int | None = DEFAULT_MAX_PIXELS
                     ) -> tuple[torch.Tensor, int, int]:
    """Decode and resize one image to (3, H, W) normalised; also its (width, height) pixels.

    DataError naming the file for a missing, unreadable, truncated or too large image
    (the guarded decoder: the pixel cap is judged from the header before decoding).
    """
    rgb = read_image_rgb(path, max_pixels, require_complete=True)
    src_h, src_w = rgb.shape[:2]
    in_h, in_w = input_hw
    resized = cv2.resize(rgb, (in_w, in_h), interpolation=cv2.INTER_AREA)
    return to_tensor_image(resized.astype(np.float32) / 255.0), src_w, src_h


@dataclass
class LoadedImage:
    """One image from the reader: its index, input tensor and size, or the error."""

    index: int
    tensor: torch.Tensor | None
    width: int
    height: int
    error: str = ""
    reason: str = ""


class ImageReader(torch.utils.data.Dataset):
    """Images decoded and resized on demand, so DataLoader workers do the I/O."""

    def __init__(self, paths: Sequence[Path], indices: Sequence[int],
                 input_hw: tuple[int, int], max_pixels: int | None = DEFAULT_MAX_PIXELS
                 ) -> None:
        self.paths = list(paths)
        self.indices = list(indices)
        self.input_hw = input_hw
        self.max_pixels = max_pixels

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> LoadedImage:
        index = self.indices[k]
        try:
            tensor, width, height = read_model_input(self.paths[index], self.input_hw,
                                                     self.max_pixels)
        except DataError as exc:
            return LoadedImage(index, None, 0, 0, str(exc), exc.reason)
        return LoadedImage(index, tensor, width, height)


def _keep_list(items: list[LoadedImage]) -> list[LoadedImage]:
    return items


def image_batches(paths: Sequence[Path], indices: Sequence[int], input_hw: tuple[int, int],
                  batch_size: int, workers: int, max_pixels: int | None = DEFAULT_MAX_PIXELS
                  ) -> Iterator[list[LoadedImage]]:
    """Batches of loaded images (in order), decoded by `workers` background processes."""
    loader = torch.utils.data.DataLoader(
        ImageReader(paths, indices, input_hw, max_pixels), batch_size=batch_size, shuffle=False,
        num_workers=workers, collate_fn=_keep_list,
        prefetch_factor=4 if workers > 0 else None, persistent_workers=False)
    yield from loader


@dataclass
class DetectionTable:
    """N detections, (N, ...) each: image index, boxes in model-input and original-image
    pixels (xyxy), score, class label, and the node feature at the anchor cell (float16)."""

    image: np.ndarray
    boxes_model: np.ndarray
    boxes_image: np.ndarray
    score: np.ndarray
    label: np.ndarray
    features: np.ndarray

    def __len__(self) -> int:
        return int(self.image.shape[0])

    @classmethod
    def empty(cls, feature_dim: int) -> DetectionTable:
        return cls(np.zeros(0, np.int64), np.zeros((0, 4), np.float32),
                   np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64),
                   np.zeros((0, feature_dim), np.float16))

    @classmethod
    def concat(cls, parts: Sequence[DetectionTable], feature_dim: int) -> DetectionTable:
        """Rows of every part in order."""
        if not parts:
            return cls.empty(feature_dim)
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.columns()))

    @classmethod
    def columns(cls) -> tuple[str, ...]:
        """The field names, in order (each an (N, ...) array)."""
        return tuple(f.name for f in fields(cls))

    def take(self, rows: np.ndarray) -> DetectionTable:
        """The rows `rows` (indices or a mask) of every column."""
        return type(self)(*(getattr(self, f)[rows] for f in self.columns()))

    def to_arrays(self, prefix: str = "det_") -> dict[str, np.ndarray]:
        return {prefix + k: getattr(self, k) for k in self.columns()}

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str = "det_") -> DetectionTable:
        return cls(*(np.asarray(arrays[prefix + k]) for k in cls.columns()))


class DetectorOnlyModel(torch.nn.Module):
    """A detector-only run's network as the map stages read a GeoGraph model: ``detector``
    and ``config`` (a GeoGraphConfig around its DetectorConfig, whose flat-ground settings
    the places use). ``gnn`` and ``geonet`` are None: pairs are scored by geometry
    (MapOptions.for_detector_only) and places are the flat-ground projections."""

    gnn: None = None
    geonet: None = None

    def __init__(self, detector: EfficientDetNet) -> None:
        super().__init__()
        self.detector = detector
        self.config = GeoGraphConfig(detector=detector.config)

    def forward(self, images: torch.Tensor) -> DetectorOutput:
        """Detection only: (V, 3, H, W) -> DetectorOutput."""
        return self.detector(images)


def is_detector_only(model: Any) -> bool:
    """Whether model has no GNN and no geo net (a DetectorOnlyModel)."""
    return isinstance(model, DetectorOnlyModel)


def mapping_model(loaded: LoadedModel) -> LoadedModel:
    """The model a map runs with: a GeoGraph run as it is; a detector-only run's network
    wrapped in a DetectorOnlyModel (eval mode, kind still 'detector'), whose options
    MapOptions.for_detector_only then sets."""
    if loaded.kind != DETECTOR_KIND:
        return loaded
    net = DetectorOnlyModel(loaded.model).eval()
    return replace(loaded, model=net, config=net.config)


class BatchDetector:
    """The detector network run by a backend (model.backends; default: torch, BN-folded)
    + decoding + anchor-cell features."""

    def __init__(self, model: GeoGraphModel | DetectorOnlyModel, score_thr: float,
                 nms_iou: float, keep_labels: Sequence[int] | None = None,
                 backend: DetectorBackend | None = None) -> None:
        self.config = model.config.detector
        self.device = next(model.parameters()).device
        self.net = backend or TorchBackend(model.detector, self.device)
        self.decoder = DetectionDecoder(self.config, score_threshold=score_thr,
                                        iou_threshold=nms_iou)
        self.keep_labels = None if keep_labels is None else torch.as_tensor(list(keep_labels))

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor) -> list[tuple[np.ndarray, ...]]:
        """(B, 3, H, W) -> per image (boxes (d, 4) model px, scores, labels, features)."""
        output = self.net(images)
        detections = self.decoder(output)
        flat = flatten_pyramid(output.features)
        out = []
        for v, det in enumerate(detections):
            keep = torch.ones_like(det.scores, dtype=torch.bool)
            if self.keep_labels is not None:
                keep = torch.isin(det.labels.cpu(), self.keep_labels).to(det.scores.device)
            anchor = det.anchor_index[keep]
            view = torch.full_like(anchor, v)
            feats = gather_node_features(flat, view, anchor, self.config.anchors_per_cell)
            out.append((det.boxes[keep].float().cpu().numpy(),
                        det.scores[keep].float().cpu().numpy(),
                        det.labels[keep].cpu().numpy().astype(np.int64),
                        feats.to(torch.float16).cpu().numpy()))
        return out


@dataclass
class DetectChunk:
    """What Stage A produced for a run of images: their detections and failures."""

    done: np.ndarray  # (m,) image indices handled (decoded or failed)
    table: DetectionTable
    failed: list[tuple[int, str, str]]  # (image index, reason, one-line message)


def detect_images(detector: BatchDetector, images: MapImages, indices: Sequence[int],
                  batch_size: int, workers: int, chunk_images: int,
                  on_progress: Callable[[int], None] | None = None,
                  timer: Callable[[str, float], None] | None = None,
                  max_pixels: int | None = DEFAULT_MAX_PIXELS
                  ) -> Iterator[DetectChunk]:
    """Run the detector once on each image of `indices`, yielding a chunk every
    `chunk_images` images (so the caller can store partial results as it goes)."""
    import time

    feature_dim = detector.config.fpn_channels
    in_hw = detector.config.image_size
    parts: list[DetectionTable] = []
    done: list[int] = []
    failed: list[tuple[int, str, str]] = []
    t_wait = time.perf_counter()
    for batch in image_batches(images.paths, indices, in_hw, batch_size, workers, max_pixels):
        t_got = time.perf_counter()
        if timer:
            timer("read", t_got - t_wait)
        good = [b for b in batch if b.tensor is not None]
        failed.extend((b.index, b.reason, b.error) for b in batch if b.tensor is None)
        done.extend(b.index for b in batch)
        if good:
            results = detector(torch.stack([b.tensor for b in good]))  # type: ignore[misc]
            for item, (boxes, scores, labels, feats) in zip(good, results, strict=True):
                scale = np.array([item.width / in_hw[1], item.height / in_hw[0]] * 2,
                                 dtype=np.float32)
                parts.append(DetectionTable(np.full(len(scores), item.index, np.int64), boxes,
                                            boxes * scale, scores, labels, feats))
        t_wait = time.perf_counter()
        if timer:
            timer("detect", t_wait - t_got)
        if on_progress:
            on_progress(len(batch))
        if len(done) >= chunk_images:
            yield DetectChunk(np.array(done, np.int64), DetectionTable.concat(parts, feature_dim),
                              failed)
            parts, done, failed = [], [], []
    if done:
        yield DetectChunk(np.array(done, np.int64), DetectionTable.concat(parts, feature_dim),
                          failed)


def cached_scene_batch(images: MapImages, view_image: np.ndarray, view_scene: np.ndarray,
                       num_scenes: int, frame: LocalFrame, device: torch.device) -> SceneBatch:
    """A SceneBatch of camera data only (no pixels): views are images of the map run.

    cam_local is in the map's one metric frame; every model input built from it is an
    offset from the scene's mean camera, so the frame's origin does not matter.
    """
    east, north = frame.to_local(images.lat[view_image], images.lon[view_image])
    v = len(view_image)
    return SceneBatch(
        images=torch.zeros(v, 3, 0, 0), view_scene=torch.as_tensor(view_scene, device=device),
        boxes=[], labels=[], instance_ids=[], difficult=[], obj_local=[],
        cam_local=torch.tensor(np.stack([east, north], axis=1).reshape(-1, 2),
                               dtype=torch.float32, device=device),
        cam_heading_deg=torch.tensor(images.heading_deg[view_image], dtype=torch.float32,
                                     device=device),
        cam_latlon=torch.tensor(np.stack([images.lat[view_image], images.lon[view_image]],
                                         axis=1).reshape(-1, 2), dtype=torch.float64),
        cam_height_m=torch.tensor(images.height_m[view_image], dtype=torch.float32,
                                  device=device),
        cameras=[images.cameras[i] for i in view_image],
        scene_origin=torch.tensor([[frame.lat0, frame.lon0]] * num_scenes, dtype=torch.float64),
        image_ids=[images.ids[i] for i in view_image],
    )




def nested_duplicates(table: DetectionTable, min_overlap: float) -> np.ndarray:
    """(N,) bool mask of the detections to keep: a box is dropped when a higher-scoring box
    of the same class in the same image covers at least min_overlap of the smaller one's
    area (intersection over the smaller area). min_overlap >= 1: keep all.

    The detector's NMS compares boxes by IoU, which lets a trunk box inside its tree's box
    survive; one object seen twice in one image then splits in two under cannot-link.
    """
    n = len(table)
    keep = np.ones(n, dtype=bool)
    if n < 2 or min_overlap >= 1.0:
        return keep
    order = np.lexsort((-table.score, table.label, table.image))
    image, label = table.image[order], table.label[order]
    bounds = np.flatnonzero(np.diff(image * (int(label.max()) + 1) + label)) + 1
    for group in np.split(order, bounds):
        if len(group) < 2:
            continue
        b = table.boxes_image[group].astype(np.float64)
        area = np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)
        w = np.clip(np.minimum(b[:, None, 2], b[None, :, 2])
                    - np.maximum(b[:, None, 0], b[None, :, 0]), 0, None)
        h = np.clip(np.minimum(b[:, None, 3], b[None, :, 3])
                    - np.maximum(b[:, None, 1], b[None, :, 1]), 0, None)
        cover = w * h / np.maximum(np.minimum(area[:, None], area[None, :]), 1e-9)
        alive = np.ones(len(group), dtype=bool)
        for k in range(len(group)):  # score order: a kept box suppresses the later ones
            if alive[k]:
                later = np.arange(len(group)) > k
                alive &= ~(later & (cover[k] >= min_overlap))
        keep[group[~alive]] = False
    return keep
