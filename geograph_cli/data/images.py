"""Image files to arrays and model-input tensors, shared by training, evaluation and mapping.

``read_image_rgb`` decodes a file to (H, W, 3) uint8 RGB and refuses a missing,
undecodable or too large file with a DataError naming it (the guarded decoder
``data.imageinfo.decode_image_rgb``: pixel cap from the header before any decode, OpenCV
and Pillow errors turned into DataError); ``to_tensor_image`` turns (H, W, 3) float RGB
in [0, 1] into a (3, H, W) ImageNet-normalised tensor; ``scaled_camera`` is a camera model
dict for the image resized to width x height (fields of view kept).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS, decode_image_rgb

# OpenCV's own threads would fight the DataLoader workers and the model for the 2 cores.
cv2.setNumThreads(1)


IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def read_image_rgb(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS,
                   require_complete: bool = False) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB; DataError naming the file if it cannot.

    reasons: 'missing image', 'unreadable image' (also a JPEG cut short, with
    require_complete), 'image too large' (over max_pixels; None: no cap of ours).
    """
    return decode_image_rgb(Path(path), max_pixels, require_complete)


def scaled_camera(camera: dict, width: int, height: int) -> dict:
    """The camera model dict for the image resized to width x height (fields of view kept)."""
    out = dict(camera)
    out["width"], out["height"] = int(width), int(height)
    return out


def to_tensor_image(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) float RGB in [0, 1] -> (3, H, W) ImageNet-normalised tensor."""
    return torch.from_numpy(((image - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).copy())
