"""Batch inference building blocks for ``geograph map``: load a model, detect, score scenes.

Stage A (``detect_images``) decodes and resizes every image once in DataLoader workers and
keeps, per kept detection, its boxes, score, label and the node feature at its anchor cell
(float16). Stage B (``ModelEdgeScorer``) turns a scene's cached detections into node inputs
exactly as the model was trained (feature || metadata || box / size) and returns the GNN's
same-object probabilities; ``localise_detections`` gives each detection's refined
flat-ground position, bearing and camera position in the map's metric frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from geograph_cli.data.records import CameraRecord
from geograph_cli.engine.batch import SceneBatch
from geograph_cli.engine.checkpoint import load_checkpoint, resolve_checkpoint
from geograph_cli.engine.samples import read_image_rgb, scaled_camera, to_tensor_image
from geograph_cli.errors import DataError, RunError
from geograph_cli.geometry import LocalFrame
from geograph_cli.model.detector import DetectionDecoder, fuse_for_inference
from geograph_cli.model.geograph import GeoGraphModel, node_geometry, node_inputs_from_features
from geograph_cli.model.geonet import refine_positions
from geograph_cli.model.graph import flatten_pyramid, gather_node_features

# ----------------------------------------------------------------------------- model

@dataclass
class LoadedModel:
    """A GeoGraph model ready for inference, its class names and the checkpoint it came from."""

    model: GeoGraphModel
    classes: list[str]
    path: Path


def load_map_model(source: Path, device: torch.device) -> LoadedModel:
    """A run folder or .pt -> eval-mode GeoGraphModel on device; RunError naming the file.

    A detector-only checkpoint is refused: mapping needs the GNN and the geo net.
    """
    from geograph_cli.engine.tasks import GEOGRAPH_KIND, build_task

    path = resolve_checkpoint(Path(source))
    ckpt = load_checkpoint(path)
    if ckpt.model_kind != GEOGRAPH_KIND:
        raise RunError(f"{path}: a {ckpt.model_kind!r}-only checkpoint; map needs a model "
                       "trained end to end (geograph train --stage all)")
    try:
        task = build_task(ckpt.model_kind, ckpt.model_config, list(ckpt.classes),
                          load_weights=False)
        task.model.load_state_dict(ckpt.model_state)
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RunError(f"{path}: checkpoint does not fit this geograph version ({first})"
                       ) from None
    model = task.model
    assert isinstance(model, GeoGraphModel)
    classes = list(ckpt.classes) or [f"class{i}" for i in range(model.config.detector.num_classes)]
    if len(classes) != model.config.detector.num_classes:
        raise RunError(f"{path}: {len(classes)} class names for "
                       f"{model.config.detector.num_classes} model classes")
    return LoadedModel(model.to(device).eval(), classes, path)


# ----------------------------------------------------------------------------- images

@dataclass
class MapImages:
    """The posed images of a map run, (M,) each; camera dicts at model-input size."""

    ids: list[str]
    paths: list[Path]
    lat: np.ndarray
    lon: np.ndarray
    heading_deg: np.ndarray
    height_m: np.ndarray
    cameras: list[dict[str, Any]]

    def __len__(self) -> int:
        return len(self.ids)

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


def _jpeg_is_complete(data: np.ndarray, path: Path) -> bool:
    """False for a JPEG cut short (no end-of-image marker where the decoder stops)."""
    raw = data.tobytes()
    if not raw.startswith(b"\xff\xd8"):
        return True
    if raw.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
        return True
    # Some cameras append data after the end marker; let Pillow decide (it stops there).
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
    except OSError:
        return False
    return True


def read_model_input(path: Path, input_hw: tuple[int, int]) -> tuple[torch.Tensor, int, int]:
    """Decode and resize one image to (3, H, W) normalised; also its (width, height) pixels.

    DataError naming the file for a missing, unreadable or truncated image.
    """
    rgb = read_image_rgb(path)
    if not _jpeg_is_complete(np.fromfile(str(path), dtype=np.uint8), path):
        raise DataError("truncated image (the file ends before the picture does)",
                        path=path, reason="unreadable image")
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
                 input_hw: tuple[int, int]) -> None:
        self.paths = list(paths)
        self.indices = list(indices)
        self.input_hw = input_hw

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> LoadedImage:
        index = self.indices[k]
        try:
            tensor, width, height = read_model_input(self.paths[index], self.input_hw)
        except DataError as exc:
            return LoadedImage(index, None, 0, 0, str(exc), exc.reason)
        return LoadedImage(index, tensor, width, height)


def _keep_list(items: list[LoadedImage]) -> list[LoadedImage]:
    return items


def image_batches(paths: Sequence[Path], indices: Sequence[int], input_hw: tuple[int, int],
                  batch_size: int, workers: int) -> Iterator[list[LoadedImage]]:
    """Batches of loaded images (in order), decoded by `workers` background processes."""
    loader = torch.utils.data.DataLoader(
        ImageReader(paths, indices, input_hw), batch_size=batch_size, shuffle=False,
        num_workers=workers, collate_fn=_keep_list,
        prefetch_factor=4 if workers > 0 else None, persistent_workers=False)
    yield from loader


# ----------------------------------------------------------------------------- stage A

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
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("image", "boxes_model", "boxes_image", "score", "label",
                               "features")))

    def to_arrays(self, prefix: str = "det_") -> dict[str, np.ndarray]:
        return {prefix + k: getattr(self, k) for k in
                ("image", "boxes_model", "boxes_image", "score", "label", "features")}

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str = "det_") -> DetectionTable:
        return cls(*(np.asarray(arrays[prefix + k]) for k in
                     ("image", "boxes_model", "boxes_image", "score", "label", "features")))


class BatchDetector:
    """The detector, BN-folded for inference, + decoding + anchor-cell features."""

    def __init__(self, model: GeoGraphModel, score_thr: float, nms_iou: float,
                 keep_labels: Sequence[int] | None = None) -> None:
        self.config = model.config.detector
        self.net = fuse_for_inference(model.detector)
        self.device = next(model.parameters()).device
        if self.device.type == "cpu":
            self.net = self.net.to(memory_format=torch.channels_last)
        self.decoder = DetectionDecoder(self.config, score_threshold=score_thr,
                                        iou_threshold=nms_iou)
        self.keep_labels = None if keep_labels is None else torch.as_tensor(list(keep_labels))

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor) -> list[tuple[np.ndarray, ...]]:
        """(B, 3, H, W) -> per image (boxes (d, 4) model px, scores, labels, features)."""
        x = images.to(self.device, non_blocking=True)
        if self.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        output = self.net(x)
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
                  timer: Callable[[str, float], None] | None = None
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
    for batch in image_batches(images.paths, indices, in_hw, batch_size, workers):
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


# ----------------------------------------------------------------------------- stage B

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


EdgeScorer = Callable[[list[np.ndarray]], list[np.ndarray]]
"""Scenes' detection indices (n_s,) into the DetectionTable -> (n_s, n_s) probabilities."""


class ModelEdgeScorer:
    """The GNN's edge probabilities for scenes of cached detections."""

    def __init__(self, model: GeoGraphModel, images: MapImages, table: DetectionTable,
                 frame: LocalFrame) -> None:
        self.model = model
        self.images = images
        self.table = table
        self.frame = frame
        self.device = next(model.parameters()).device

    @torch.inference_mode()
    def __call__(self, scenes: list[np.ndarray]) -> list[np.ndarray]:
        if not scenes:
            return []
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
        probs = torch.sigmoid(logits).double().cpu().numpy()
        return [probs[s, :n, :n] for s, n in enumerate(sizes)]


@dataclass
class DetectionPlaces:
    """Per detection (N,): refined (east, north) metres in the map frame, the camera's
    (east, north), and the absolute bearing of the box's ground point in degrees."""

    pos: np.ndarray
    cam: np.ndarray
    bearing_deg: np.ndarray


@torch.inference_mode()
def localise_detections(model: GeoGraphModel, images: MapImages, table: DetectionTable,
                        frame: LocalFrame, chunk: int = 65536) -> DetectionPlaces:
    """Flat-ground projection + geo-net refinement of every detection, in chunks."""
    device = next(model.parameters()).device
    pos, cam, bearing = [], [], []
    for start in range(0, len(table), chunk):
        rows = slice(start, start + chunk)
        imgs, local = np.unique(table.image[rows], return_inverse=True)
        batch = cached_scene_batch(images, imgs, np.zeros(len(imgs), np.int64), 1, frame, device)
        view = torch.as_tensor(local.reshape(-1), device=device)
        geometry = node_geometry(model, batch, view,
                                 torch.as_tensor(table.boxes_model[rows], device=device))
        refined = refine_positions(model.geonet, geometry.cam_local, geometry.ground,
                                   geometry.boxes_norm, model.config.metric_scale_m)
        pos.append(refined.double().cpu().numpy())
        cam.append(geometry.cam_local.double().cpu().numpy())
        bearing.append(geometry.ground[2].double().cpu().numpy())
    if not pos:
        return DetectionPlaces(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    return DetectionPlaces(np.concatenate(pos), np.concatenate(cam), np.concatenate(bearing))


def set_cpu_threads(threads: int | None = None) -> None:
    """Use every core for the model's intra-op work (the default may be fewer)."""
    import os

    count = threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, count))
