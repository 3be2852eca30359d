"""What the dataset readers share: image sizes from file headers, limits, the skip log.

Image sizes come from the JPEG/PNG header (a few hundred bytes read), because decoding a
1664 x 832 panorama just to learn its size would make ``prepare`` decode every image.
Other formats are opened lazily with Pillow (header only, nothing decoded).

Hostile input is refused here, before it costs anything:
- an image whose header claims more than ``max_pixels`` pixels (default
  ``DEFAULT_MAX_PIXELS``, 100 million) is "image too large", judged from the header before
  any decode; ``decode_image_rgb`` is the one guarded decoder (pixel cap, then OpenCV,
  whose errors become DataError);
- a path taken from an annotation file (COCO ``file_name``, VOC ``<filename>``) or found
  by walking a folder must resolve inside the folder it is looked up in: no absolute path,
  no ``..`` and no symlink leading out, unless ``ReadLimits.allow_absolute_paths``;
- ``PARSE_ERRORS`` is what a third-party parser (Pillow, json, expat, OpenCV) may raise
  on a crafted file; each reader catches it once, at its per-file boundary.
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geograph_cli.data.records import SkippedItem
from geograph_cli.errors import DataError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")

# 100 million pixels: a 14,142 x 7,071 panorama, about 300 MB decoded (RGB uint8).
DEFAULT_MAX_PIXELS = 100_000_000

# What parsers of untrusted bytes raise besides their own documented errors: Pillow plugins
# (ValueError "Decompressed Data Too Large", struct.error, EOFError, SyntaxError), json
# (RecursionError on deep nesting, ValueError past 4300 digits), expat (LookupError for
# an unknown encoding), float(int) (OverflowError) and a list where a key was expected
# (TypeError). Caught once per file by each reader and turned into a skip.
PARSE_ERRORS: tuple[type[BaseException], ...] = (
    ValueError, TypeError, LookupError, ArithmeticError, OSError, EOFError, SyntaxError,
    RecursionError, AttributeError, struct.error, MemoryError,
)  # fmt: skip


@dataclass(frozen=True)
class ReadLimits:
    """Limits the dataset readers apply to untrusted input.

    max_pixels: the largest image (width x height, from the header) that is read at all;
    allow_absolute_paths: accept absolute annotation paths and paths or symlinks that lead
    outside the dataset folder (off by default: a dataset names only its own files).
    """

    max_pixels: int = DEFAULT_MAX_PIXELS
    allow_absolute_paths: bool = False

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


def check_pixels(path: Path | str, width: int, height: int,
                 max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """DataError 'image too large' when width x height exceeds max_pixels."""
    if width * height > max_pixels:
        raise DataError(
            f"image too large: {width}x{height} = {width * height / 1e6:.1f} Mpx, "
            f"over the {max_pixels / 1e6:g} Mpx limit (--max-pixels)", path=path,
            reason="image too large")


def image_size(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) in pixels from the file header; DataError if it is not an image.

    max_pixels: refuse a header that claims more pixels ('image too large'); None: no cap.
    """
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
    if max_pixels is not None:
        check_pixels(path, size[0], size[1], max_pixels)
    return size


def _decoded_size(path: Path) -> tuple[int, int] | None:
    """The size of a TIFF, BMP or WebP from Pillow's lazy open (the pixels are not decoded)."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # DecompressionBombWarning: the cap is ours
            with Image.open(path) as img:
                width, height = img.size
    except Image.DecompressionBombError:
        # Over twice Pillow's own limit: far beyond any cap worth decoding; say how large.
        return _bomb_size(path)
    except PARSE_ERRORS:
        return None
    return (int(width), int(height)) if width > 0 and height > 0 else None


def _bomb_size(path: Path) -> tuple[int, int] | None:
    from PIL import Image

    saved = Image.MAX_IMAGE_PIXELS
    try:
        Image.MAX_IMAGE_PIXELS = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(path) as img:
                return int(img.size[0]), int(img.size[1])
    except PARSE_ERRORS:
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def jpeg_is_complete(raw: bytes, path: Path) -> bool:
    """False for a JPEG cut short (no end-of-image marker where the decoder stops).

    Other formats are True (OpenCV reports their truncation itself).
    """
    if not raw.startswith(b"\xff\xd8"):
        return True
    if raw.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
        return True
    # Some cameras append data after the end marker; let Pillow decide (it stops there).
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(path) as im:
                im.load()
    except Image.DecompressionBombError:
        return True  # over Pillow's own limit but within ours: OpenCV decoded it already
    except PARSE_ERRORS:
        return False
    return True


def decode_image_rgb(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS,
                     require_complete: bool = False) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB, guarded against hostile files.

    The size is read from the header first and an image over max_pixels is refused before
    any decode (DataError 'image too large'); OpenCV's own errors (cv2.error, e.g. its
    2^30-pixel limit) and an undecodable file become DataError 'unreadable image', a
    missing file DataError 'missing image'. The image is decoded straight to RGB (no
    second full-size copy). require_complete: refuse a JPEG cut short (OpenCV would fill
    the missing rows with grey).
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DataError("image file not found", path=path, reason="missing image")
    try:
        image_size(path, max_pixels)
    except DataError as exc:
        if exc.reason == "image too large":
            raise
        # No header we know (or an unreadable one): OpenCV decides, under its own limit.
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as exc:
        raise DataError(f"cannot read image ({exc.strerror})", path=path,
                        reason="missing image") from exc
    flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            image = cv2.imdecode(data, cv2.IMREAD_COLOR if flag is None else flag)
    except (cv2.error, MemoryError) as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise DataError(f"cannot decode image ({first[:200]})", path=path,
                        reason="unreadable image") from None
    if image is None or image.ndim != 3 or image.shape[2] != 3:
        raise DataError("not a readable image", path=path, reason="unreadable image")
    if max_pixels is not None:
        check_pixels(path, int(image.shape[1]), int(image.shape[0]), max_pixels)
    if require_complete and not jpeg_is_complete(data.tobytes(), path):
        raise DataError("truncated image (the file ends before the picture does)",
                        path=path, reason="unreadable image")
    if flag is None:
        cv2.cvtColor(image, cv2.COLOR_BGR2RGB, dst=image)  # in place
    return image


def resolve_inside(base: Path, name: str, limits: ReadLimits | None = None) -> Path:
    """base / name resolved, refused unless it stays inside base (symlinks followed).

    name comes from an annotation file (COCO file_name, VOC <filename>) or a folder walk.
    DataError 'path outside dataset' for an absolute name, a '..' that climbs out of base
    or a symlink that leads out, unless limits.allow_absolute_paths; 'bad path' for a
    name with a NUL byte.
    """
    limits = limits or ReadLimits()
    if "\x00" in name:
        raise DataError(f"bad path: file name {name[:80]!r} holds a NUL byte", path=base,
                        reason="bad path")
    relative = Path(name)
    if relative.is_absolute() and not limits.allow_absolute_paths:
        raise DataError(f"path outside dataset: {name[:120]!r} is an absolute path (paths must "
                        "stay inside the dataset; --allow-absolute-paths accepts them)",
                        path=base, reason="path outside dataset")
    root = Path(base).resolve()
    try:
        resolved = (root / relative).resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a symlink loop, a name too long
        raise DataError(f"bad path: {name[:80]!r} does not resolve ({exc})", path=base,
                        reason="bad path") from None
    if not limits.allow_absolute_paths and not resolved.is_relative_to(root):
        raise DataError(f"path outside dataset: {name[:120]!r} resolves to {resolved}, outside "
                        f"{root} (--allow-absolute-paths accepts it)", path=base,
                        reason="path outside dataset")
    return resolved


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


def skip_reason(exc: DataError) -> str:
    """A DataError as a skip reason: its category, then ': ' and the details if any."""
    message = str(exc)
    if exc.path and message.startswith(f"{exc.path}: "):
        message = message[len(exc.path) + 2:]
    if message == exc.reason or message.startswith(f"{reason_category(exc.reason)}: "):
        return message
    return f"{reason_category(exc.reason)}: {message}"


def reason_category(reason: str) -> str:
    """The category part of a skip reason (before the first ': ')."""
    return reason.split(": ", 1)[0]
