"""Helpers for the hostile-input tests: crafted files, and checks that a run kept to OUT.

Every test builds its crafted file in a tmp_path, runs the command, and checks the exit
code, the one-line message (naming the file, no traceback), that nothing appeared or
changed outside OUT and that no input was lost (``snapshot`` before and after).
"""

from __future__ import annotations

import json
import struct
import sys
import zlib
from pathlib import Path
from typing import Any

from dataset_fixtures import VocImage, make_coco, make_voc, voc_xml, write_jpeg
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

__all__ = ["VocImage", "make_coco", "make_voc", "voc_xml", "write_jpeg"]

PYTHON = sys.executable
REPO_ROOT = Path(__file__).resolve().parents[2]


def snapshot(root: Path, exclude: Path | None = None) -> dict[str, tuple[int, int, int]]:
    """Every file and symlink under root but outside exclude: relative path -> (size,
    mtime_ns, mode). Compare two snapshots to see what a run wrote or removed."""
    found = {}
    for path in sorted(root.rglob("*")):
        if exclude is not None and (path == exclude or exclude in path.parents):
            continue
        if path.is_symlink() or path.is_file():
            st = path.lstat()
            found[path.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns, st.st_mode)
    return found


def hidden_leftovers(folder: Path) -> list[str]:
    """Hidden staging or backup folders a command may have left beside its output."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def assert_one_line(stderr: str, *names: str) -> str:
    """The last stderr line is the error: one line, naming names, without a traceback."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert lines, "no message on stderr"
    error = lines[-1]
    assert "error:" in error, stderr
    for name in names:
        assert name in error, (name, error)
    return error


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(
        ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_claiming(path: Path, width: int, height: int) -> Path:
    """A PNG whose valid IHDR claims width x height, with one tiny IDAT (no real pixels)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 16)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat)
                     + png_chunk(b"IEND", b""))
    return path


def jpeg_claiming(path: Path, width: int, height: int) -> Path:
    """A small real JPEG whose SOF0 frame header is rewritten to claim width x height."""
    write_jpeg(path, 16, 8)
    data = bytearray(path.read_bytes())
    sof = data.find(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    path.write_bytes(bytes(data))
    return path


R = IFDRational


def gps_exif(lat: float = 34.1478, lon: float = -118.1445, heading: float | None = 90.0,
             description: str | None = None) -> bytes:
    """An EXIF block with a GPS position (and heading, and an ImageDescription)."""
    exif = Image.Exif()
    if description is not None:
        exif[0x010E] = description
    gps: dict[int, Any] = {
        0x01: "N" if lat >= 0 else "S", 0x02: (R(int(abs(lat))), R(0), R(0)),
        0x03: "E" if lon >= 0 else "W", 0x04: (R(int(abs(lon))), R(0), R(0)),
    }
    if heading is not None:
        gps[0x10], gps[0x11] = "T", R(int(heading))
    exif.get_ifd(0x8825).update(gps)
    return exif.tobytes()


def photo(path: Path, exif: bytes | None = None, size: tuple[int, int] = (64, 48),
          **kwargs: Any) -> Path:
    """A tiny geotagged JPEG (or PNG by suffix) with the given EXIF block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = "PNG" if path.suffix.lower() == ".png" else "JPEG"
    Image.new("RGB", size, (90, 120, 60)).save(path, fmt, exif=exif or gps_exif(), **kwargs)
    return path


def coco_folder(root: Path, doc: dict[str, Any], text: str | None = None) -> Path:
    """make_coco, then (optionally) the json replaced by the given text."""
    make_coco(root, doc)
    if text is not None:
        (root / "annotations" / "instances.json").write_text(text)
    return root


def dumps(doc: Any) -> str:
    return json.dumps(doc)


def tiny_city_with_random_model(root: Path) -> Path:
    """root/data: a prepared city of 8 panoramas (256x128, seed 3, every image in train),
    with an untrained tiny model at root/random.pt."""
    import pytest
    from map_fixtures import save_tiny_checkpoint, tiny_model

    from geograph_cli.cli.main import run

    for args in (["synth", root / "world", "--cameras", "8", "--width", "256", "--height",
                  "128", "--seed", "3", "--val-fraction", "0", "--test-fraction", "0"],
                 ["prepare", root / "world", "--out", root / "data"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return root / "data"
