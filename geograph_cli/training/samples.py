"""From prepared records to SceneBatch tensors: image decoding, resizing, augmentation.

Augmentation keeps the geometry honest: a panorama may be rolled horizontally, which
changes its heading by the same angle; colours may be jittered; nothing is flipped
(a mirror image would reverse the heading convention).

With ``skip_unreadable`` a view whose image is missing (deleted after prepare),
unreadable or over the pixel cap is left out of its scene and reported on the scene's
``SceneViews.skipped``; ``collate_with_skips`` passes those on with the batch so the
training loop can count them (a batch whose scenes all lost every view is None).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.data.images import read_image_rgb, scaled_camera, to_tensor_image
from geograph_cli.data.records import NO_INSTANCE, AnnotationRecord, CameraRecord, SceneRecord
from geograph_cli.errors import DataError
from geograph_cli.geometry import LocalFrame
from geograph_cli.model.batch import SceneBatch


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation; all off means evaluation."""

    roll: bool = True  # panoramas only: random horizontal roll, heading adjusted
    brightness: float = 0.2  # +- fraction
    contrast: float = 0.2  # +- fraction
    saturation: float = 0.2  # +- fraction
    # Real cameras differ from the renderer in white balance, focus, sensor noise and
    # compression; each is drawn per view so a detector cannot key on one look.
    white_balance: float = 0.1  # +- fraction of gain, per colour channel
    blur: float = 0.3  # probability of a Gaussian blur of sigma 0.5-1.5 px (model input)
    noise: float = 0.02  # largest sigma of additive Gaussian noise (image in [0, 1])
    jpeg: float = 0.3  # probability of a JPEG round trip at quality 30-90

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation", "white_balance", "noise"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"augmentation {name} must be in [0, 1), got {value!r}")
        for name in ("blur", "jpeg"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"augmentation {name} is a probability in [0, 1], "
                                 f"got {value!r}")

    @classmethod
    def off(cls) -> AugmentConfig:
        return cls(roll=False, brightness=0.0, contrast=0.0, saturation=0.0,
                   white_balance=0.0, blur=0.0, noise=0.0, jpeg=0.0)

    @classmethod
    def from_dict(cls, values: dict) -> AugmentConfig:
        """A saved config; a setting it lacks (saved before that setting existed) is off."""
        off = cls.off()
        return cls(**{f: values.get(f, getattr(off, f)) for f in off.__dataclass_fields__})

    def any(self) -> bool:
        """Whether any augmentation is on (an image then gives a different input each time)."""
        return self.roll or bool(self.brightness or self.contrast or self.saturation
                                 or self.white_balance or self.blur or self.noise or self.jpeg)


@dataclass
class ViewSample:
    """One view at model-input size: image (H, W, 3) float32 RGB in [0, 1], boxes (n, 4)."""

    image_id: str
    image: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray
    instance_ids: np.ndarray
    difficult: np.ndarray
    obj_latlon: np.ndarray  # (n, 2) degrees, NaN where unknown
    lat: float
    lon: float
    heading_deg: float
    height_m: float
    camera: dict


def roll_panorama(image: np.ndarray, boxes: np.ndarray, heading_deg: float, shift_px: int
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Roll a panorama right by shift_px columns; boxes move with it, heading turns by -shift.

    A pixel that moves from column x to x + s keeps its azimuth, so the heading (the
    azimuth of column W/2) decreases by s / W * 360 degrees. Boxes must not cross the seam
    after the roll (the caller picks such a shift).
    """
    width = image.shape[1]
    rolled = np.roll(image, shift_px, axis=1)
    new_boxes = boxes.copy()
    if len(boxes):
        offset = np.where(boxes[:, 0] + shift_px >= width, shift_px - width, shift_px)
        new_boxes[:, [0, 2]] += offset[:, None]
    return rolled, new_boxes, (heading_deg - shift_px / width * 360.0) % 360.0


def seam_safe_shift(boxes: np.ndarray, width: int, rng: np.random.Generator, tries: int = 20
                    ) -> int:
    """A random roll in [0, width) that leaves every box on one side of the seam, else 0."""
    for _ in range(tries):
        shift = int(rng.integers(0, width))
        start = (boxes[:, 0] + shift) % width
        if np.all(start + (boxes[:, 2] - boxes[:, 0]) <= width):
            return shift
    return 0


def jitter_colours(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
                   ) -> np.ndarray:
    """Brightness, contrast and saturation jitter on a float image in [0, 1]."""
    out = image
    if cfg.brightness:
        out = out * (1.0 + rng.uniform(-cfg.brightness, cfg.brightness))
    if cfg.contrast:
        mean = out.mean()
        out = (out - mean) * (1.0 + rng.uniform(-cfg.contrast, cfg.contrast)) + mean
    if cfg.saturation:
        grey = out.mean(axis=2, keepdims=True)
        out = (out - grey) * (1.0 + rng.uniform(-cfg.saturation, cfg.saturation)) + grey
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def degrade_photo(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator
                  ) -> np.ndarray:
    """White balance, blur, noise and JPEG artefacts on a float RGB image in [0, 1]."""
    out = image
    if cfg.white_balance:
        gains = 1.0 + rng.uniform(-cfg.white_balance, cfg.white_balance, size=3)
        out = out * gains.astype(np.float32)
    if cfg.blur and rng.random() < cfg.blur:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=float(rng.uniform(0.5, 1.5)))
    if cfg.noise:
        out = out + rng.normal(0.0, rng.uniform(0.0, cfg.noise), size=out.shape)
    out = np.clip(out, 0.0, 1.0).astype(np.float32)
    if cfg.jpeg and rng.random() < cfg.jpeg:
        quality = int(rng.integers(30, 91))
        bgr = cv2.cvtColor((out * 255.0 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            decoded = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
            out = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return out


def load_view(camera: CameraRecord, annotations: Sequence[AnnotationRecord], image_path: Path,
              input_hw: tuple[int, int], class_index: dict[str, int], augment: AugmentConfig,
              rng: np.random.Generator, max_pixels: int | None = DEFAULT_MAX_PIXELS
              ) -> ViewSample:
    """Decode, resize to input_hw = (H, W) and augment one view with its boxes.

    Annotations of classes not in class_index are dropped. DataError (naming the file)
    for an image that is missing, unreadable or over max_pixels.
    """
    rgb = read_image_rgb(image_path, max_pixels)
    src_h, src_w = rgb.shape[:2]
    in_h, in_w = input_hw
    image = cv2.resize(rgb, (in_w, in_h), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    kept = [a for a in annotations if a.class_name in class_index]
    sx, sy = in_w / src_w, in_h / src_h
    boxes = np.array([a.box for a in kept], dtype=np.float32).reshape(-1, 4)
    boxes *= np.array([sx, sy, sx, sy], dtype=np.float32)
    heading = float(camera.heading_deg)
    if augment.roll and camera.camera.get("kind") == "equirectangular":
        shift = seam_safe_shift(boxes, in_w, rng) if len(boxes) else int(rng.integers(0, in_w))
        image, boxes, heading = roll_panorama(image, boxes, heading, shift)
    image = degrade_photo(jitter_colours(image, augment, rng), augment, rng)
    return ViewSample(
        image_id=camera.image_id,
        image=image,
        boxes=boxes,
        labels=np.array([class_index[a.class_name] for a in kept], dtype=np.int64),
        instance_ids=np.array([a.instance_id for a in kept], dtype=np.int64),
        difficult=np.array([a.difficult for a in kept], dtype=bool),
        obj_latlon=np.array([[a.obj_lat, a.obj_lon] for a in kept],
                            dtype=np.float64).reshape(-1, 2),
        lat=float(camera.lat), lon=float(camera.lon), heading_deg=heading,
        height_m=float(camera.height_m), camera=scaled_camera(camera.camera, in_w, in_h),
    )


@dataclass
class SkippedView:
    """A view left out of its scene: the image, why (a DataError reason) and the message."""

    image_id: str
    reason: str
    message: str


class SceneViews(list):
    """The views of one scene that loaded (a list of ViewSample), and those that did not."""

    def __init__(self, views: Sequence[ViewSample] = (),
                 skipped: Sequence[SkippedView] = ()) -> None:
        super().__init__(views)
        self.skipped: list[SkippedView] = list(skipped)


class CollatedBatch(NamedTuple):
    """collate_with_skips' result: the batch (None when no view loaded) and the skips."""

    batch: SceneBatch | None
    skipped: list[SkippedView]


def collate_with_skips(scenes: Sequence[Sequence[ViewSample]]) -> CollatedBatch:
    """collate_scenes over the scenes that kept a view, with every skipped view reported."""
    skipped = [s for scene in scenes for s in getattr(scene, "skipped", [])]
    kept = [scene for scene in scenes if len(scene)]
    return CollatedBatch(collate_scenes(kept) if kept else None, skipped)


def collate_scenes(scenes: Sequence[Sequence[ViewSample]]) -> SceneBatch:
    """Stack scenes of views into one SceneBatch, each scene in its own local frame.

    Instance ids are renumbered so that they are unique across the batch (the same raw
    id in two scenes stays two objects); NO_INSTANCE stays -1. Scenes without a view are
    left out; DataError when none has one.
    """
    scenes = [scene for scene in scenes if len(scene)]
    if not scenes:
        raise DataError("no readable image in these scenes", reason="unreadable image")
    images, view_scene, boxes, labels, inst, diff, obj_local = [], [], [], [], [], [], []
    cam_local, headings, latlon, heights, cameras, origins, ids = [], [], [], [], [], [], []
    renumber: dict[tuple[int, int], int] = {}
    for s, views in enumerate(scenes):
        frame = LocalFrame.around([v.lat for v in views], [v.lon for v in views])
        origins.append((frame.lat0, frame.lon0))
        for v in views:
            images.append(to_tensor_image(v.image))
            view_scene.append(s)
            boxes.append(torch.from_numpy(v.boxes.astype(np.float32)))
            labels.append(torch.from_numpy(v.labels))
            ids_v = [NO_INSTANCE if i == NO_INSTANCE
                     else renumber.setdefault((s, int(i)), len(renumber))
                     for i in v.instance_ids]
            inst.append(torch.tensor(ids_v, dtype=torch.long))
            diff.append(torch.from_numpy(v.difficult))
            known = ~np.isnan(v.obj_latlon).any(axis=1)
            local = np.full((len(v.obj_latlon), 2), np.nan, dtype=np.float32)
            if known.any():
                e, n = frame.to_local(v.obj_latlon[known, 0], v.obj_latlon[known, 1])
                local[known] = np.stack([e, n], axis=1)
            obj_local.append(torch.from_numpy(local))
            ce, cn = frame.to_local(v.lat, v.lon)
            cam_local.append((float(ce), float(cn)))
            headings.append(v.heading_deg)
            latlon.append((v.lat, v.lon))
            heights.append(v.height_m)
            cameras.append(v.camera)
            ids.append(v.image_id)
    return SceneBatch(
        images=torch.stack(images), view_scene=torch.tensor(view_scene, dtype=torch.long),
        boxes=boxes, labels=labels, instance_ids=inst, difficult=diff, obj_local=obj_local,
        cam_local=torch.tensor(cam_local, dtype=torch.float32),
        cam_heading_deg=torch.tensor(headings, dtype=torch.float32),
        cam_latlon=torch.tensor(latlon, dtype=torch.float64),
        cam_height_m=torch.tensor(heights, dtype=torch.float32), cameras=cameras,
        scene_origin=torch.tensor(origins, dtype=torch.float64), image_ids=ids,
    )


class SceneDataset(torch.utils.data.Dataset):
    """Scenes as lists of ViewSample, decoded on demand (so DataLoader workers do the I/O).

    Each item's augmentation draws from a generator seeded by (seed, epoch, index), so a
    run is repeatable whatever the number of workers.
    """

    def __init__(self, scenes: Sequence[SceneRecord], cameras: dict[str, CameraRecord],
                 annotations: dict[str, list[AnnotationRecord]],
                 image_path: Callable[[str], Path], classes: Sequence[str],
                 input_hw: tuple[int, int], augment: AugmentConfig, seed: int = 0,
                 max_views: int | None = None, max_pixels: int | None = DEFAULT_MAX_PIXELS,
                 skip_unreadable: bool = False) -> None:
        self.scenes = [s for s in scenes if s.image_ids]
        self.max_pixels = max_pixels
        self.skip_unreadable = skip_unreadable
        self.cameras = cameras
        self.annotations = annotations
        self.image_path = image_path
        self.class_index = {c: i for i, c in enumerate(classes)}
        self.input_hw = input_hw
        self.augment = augment
        self.seed = seed
        self.max_views = max_views
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.scenes)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw for a new epoch."""
        self.epoch = epoch

    def __getitem__(self, index: int) -> SceneViews:
        """The scene's views; with skip_unreadable a bad image is left out (and reported
        on the result's .skipped) instead of raising its DataError."""
        rng = np.random.default_rng([self.seed, self.epoch, index])
        ids = self.scenes[index].image_ids
        if self.max_views is not None:
            ids = ids[: self.max_views]
        views = SceneViews()
        for i in ids:
            try:
                views.append(load_view(self.cameras[i], self.annotations.get(i, []),
                                       self.image_path(i), self.input_hw, self.class_index,
                                       self.augment, rng, self.max_pixels))
            except DataError as exc:
                if not self.skip_unreadable:
                    raise
                views.skipped.append(SkippedView(i, exc.reason, str(exc)))
        return views

