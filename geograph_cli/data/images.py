"""Image files to arrays and model-input tensors, shared by training, evaluation and mapping.

``read_image_rgb`` decodes a file to (H, W, 3) uint8 RGB and refuses a missing or
undecodable file with a DataError naming it; ``to_tensor_image`` turns (H, W, 3) float RGB
in [0, 1] into a (3, H, W) ImageNet-normalised tensor; ``scaled_camera`` is a camera model
dict for the image resized to width x height (fields of view kept).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from geograph_cli.errors import DataError

# OpenCV's own threads would fight the DataLoader workers and the model for the 2 cores.
cv2.setNumThreads(1)


IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def read_image_rgb(path: Path) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB; DataError naming the file if it cannot."""
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise DataError("image file not found", path=path, reason="missing image")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if image is None:
        raise DataError("not a readable image", path=path, reason="unreadable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def scaled_camera(camera: dict, width: int, height: int) -> dict:
    """The camera model dict for the image resized to width x height (fields of view kept)."""
    out = dict(camera)
    out["width"], out["height"] = int(width), int(height)
    return out


def to_tensor_image(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) float RGB in [0, 1] -> (3, H, W) ImageNet-normalised tensor."""
    return torch.from_numpy(((image - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).copy())
