"""Pictures for a person to check a map: a scene's views with boxes coloured by object.

The same map object has the same colour in every view (like the paper's Fig. 5 and 6), so
a wrong association shows as one colour on two different trees.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from geograph_cli.files import write_bytes_atomically

GOLDEN = 0.618033988749895


def object_colour(object_id: int) -> tuple[int, int, int]:
    """A bright RGB colour per object id; neighbouring ids get distant hues; -1 is grey."""
    if object_id < 0:
        return (160, 160, 160)
    r, g, b = colorsys.hsv_to_rgb((object_id * GOLDEN) % 1.0, 0.85, 1.0)
    return int(r * 255), int(g * 255), int(b * 255)


def draw_view(rgb: np.ndarray, boxes: np.ndarray, object_ids: np.ndarray,
              caption: str = "") -> np.ndarray:
    """A copy of an (H, W, 3) uint8 RGB image with xyxy boxes (pixels) labelled by object."""
    out = rgb.copy()
    thickness = max(1, round(out.shape[1] / 512))
    for box, oid in zip(np.asarray(boxes).reshape(-1, 4), np.asarray(object_ids).reshape(-1),
                        strict=True):
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        colour = object_colour(int(oid))
        cv2.rectangle(out, (x0, y0), (x1, y1), colour, thickness)
        cv2.putText(out, str(int(oid)), (x0, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4 * thickness, colour, thickness, cv2.LINE_AA)
    if caption:
        cv2.putText(out, caption, (4, 14 * thickness), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45 * thickness, (255, 255, 255), thickness, cv2.LINE_AA)
    return out


def scene_sheet(views: Sequence[np.ndarray], max_width: int = 1024) -> np.ndarray:
    """Views stacked top to bottom, each scaled to one width (at most max_width pixels)."""
    width = min(max_width, max(v.shape[1] for v in views))
    rows = [cv2.resize(v, (width, max(1, round(v.shape[0] * width / v.shape[1]))),
                       interpolation=cv2.INTER_AREA) for v in views]
    return np.concatenate(rows, axis=0)


def write_jpeg(path: Path, rgb: np.ndarray, quality: int = 88) -> None:
    """Write an RGB image as JPEG atomically (temporary file + rename)."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"could not encode {path}")
    write_bytes_atomically(path, data.tobytes())


def safe_name(text: str) -> str:
    """A file name from a scene id (path separators and odd characters replaced)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text) or "scene"
