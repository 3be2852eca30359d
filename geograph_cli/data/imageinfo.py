"""What the dataset readers share: image sizes from file headers, and the skip log.

Image sizes come from the JPEG/PNG header (a few hundred bytes read), because decoding a
1664 x 832 panorama just to learn its size would make ``prepare`` decode every image.
Other formats fall back to a full OpenCV decode.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from geograph_cli.data.records import SkippedItem
from geograph_cli.errors import DataError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")

# JPEG start-of-frame markers that carry the frame size (not DHT 0xC4, JPG 0xC8, DAC 0xCC).
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(f) -> tuple[int, int] | None:
    if f.read(2) != b"\xff\xd8":
        return None
    while True:
        byte = f.read(1)
        while byte and byte != b"\xff":
            byte = f.read(1)
        while byte == b"\xff":  # fill bytes before a marker
            byte = f.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue  # markers without a length
        raw = f.read(2)
        if len(raw) < 2:
            return None
        (length,) = struct.unpack(">H", raw)
        if marker in _SOF_MARKERS:
            body = f.read(5)
            if len(body) < 5:
                return None
            height, width = struct.unpack(">HH", body[1:5])
            return (width, height) if width > 0 and height > 0 else None
        f.seek(length - 2, 1)


def _png_size(f) -> tuple[int, int] | None:
    head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", head[16:24])
    return (width, height) if width > 0 and height > 0 else None


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from the file header; DataError if it is not an image."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(0)
            if head[:2] == b"\xff\xd8":
                size = _jpeg_size(f)
            elif head[:8] == b"\x89PNG\r\n\x1a\n":
                size = _png_size(f)
            else:
                size = _decoded_size(path)
    except OSError as exc:
        raise DataError(f"cannot read image ({exc.strerror})", path=path,
                        reason="image unreadable") from exc
    if size is None:
        raise DataError("not an image (no JPEG/PNG header or image size)", path=path,
                        reason="not an image")
    return size


def _decoded_size(path: Path) -> tuple[int, int] | None:
    import cv2  # only for formats without a header parser here (TIFF, BMP, WebP)

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))


@dataclass
class SkipLog:
    """Skipped input items; with strict=True the first one raises DataError instead.

    reason: a short category ("box outside image"), optionally followed by ": details";
    the summary counts items by the category.
    """

    strict: bool = False
    items: list[SkippedItem] = field(default_factory=list)

    def skip(self, path: Path | str, reason: str) -> None:
        if self.strict:
            raise DataError(reason, path=path, reason=reason)
        self.items.append(SkippedItem(str(path), reason))


def reason_category(reason: str) -> str:
    """The category part of a skip reason (before the first ': ')."""
    return reason.split(": ", 1)[0]
