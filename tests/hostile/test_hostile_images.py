"""Image headers that claim too many pixels; decoder errors.

A header is judged before anything is decoded: over the pixel cap (--max-pixels, default
100 Mpx) the image is skipped and counted; decode_image_rgb turns OpenCV's and Pillow's
own errors into DataError.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_fixtures import (
    VocImage,
    assert_one_line,
    jpeg_claiming,
    make_voc,
    photo,
    png_claiming,
    snapshot,
    write_jpeg,
)

from geograph_cli.data.imageinfo import (
    DEFAULT_MAX_PIXELS,
    decode_image_rgb,
    image_size,
    jpeg_is_complete,
)
from geograph_cli.data.index import PreparedDataset
from geograph_cli.errors import DataError


def _voc_with_bomb(tmp_path: Path) -> Path:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("big", write_image=False)])
    xml = (src / "Annotations" / "big.xml").read_text()
    (src / "Annotations" / "big.xml").write_text(xml.replace("big.jpg", "big.png"))
    png_claiming(src / "Images" / "big.png", 50_000, 50_000)
    return src


def test_png_header_of_50000_squared_is_skipped_by_prepare(tmp_path, cli) -> None:
    src = _voc_with_bomb(tmp_path)
    before = snapshot(tmp_path)
    start = time.monotonic()
    res = cli("prepare", src, "--out", tmp_path / "data")
    assert time.monotonic() - start < 20  # nothing was decoded
    assert res.code == 0, res.stderr
    assert "skipped: image too large" in res.stdout and "big.png" in res.stderr
    assert list(PreparedDataset.open(tmp_path / "data").cameras) == ["p0"]
    assert snapshot(tmp_path, exclude=tmp_path / "data") == before
    res = cli("prepare", src, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "big.png", "image too large", "100 Mpx")


def test_pixel_cap_is_an_option_shown_in_help(tmp_path, cli, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # the help text on one line, whatever the terminal
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1")])
    res = cli("prepare", src, "--out", tmp_path / "data", "--max-pixels", "1000")
    assert res.code == 1 and "no usable image" in res.stderr  # 128 x 64 > 1000 px: all skipped
    assert not (tmp_path / "data").exists()
    res = cli("prepare", src, "--out", tmp_path / "data", "--max-pixels", "0")
    assert res.code == 2 and "--max-pixels" in res.stderr
    help_text = " ".join(cli("prepare", "--help").stdout.split())
    assert "--max-pixels" in help_text and "100 Mpx" in help_text
    assert "--allow-absolute-paths" in help_text


def test_folder_reader_refuses_huge_headers(tmp_path, cli) -> None:
    src = tmp_path / "photos"
    photo(src / "ok.jpg")
    png_claiming(src / "huge.png", 50_000, 50_000)  # over Pillow's own bomb limit too
    jpeg_claiming(src / "wide.jpg", 60_000, 2_000)  # 120 Mpx: over ours, under Pillow's
    res = cli("prepare", src, "--out", tmp_path / "data", "--format", "folder")
    assert res.code == 0, res.stderr
    assert "skipped: image too large" in res.stdout
    assert "huge.png" in res.stderr and "wide.jpg" in res.stderr


def test_guarded_decode_refuses_before_decoding_and_wraps_cv2_errors(tmp_path) -> None:
    bomb = png_claiming(tmp_path / "bomb.png", 50_000, 50_000)
    with pytest.raises(DataError, match="image too large") as err:
        decode_image_rgb(bomb)
    assert err.value.reason == "image too large" and "bomb.png" in str(err.value)
    # Without our cap OpenCV meets the file itself: its cv2.error becomes a DataError.
    with pytest.raises(DataError, match="bomb.png") as err:
        decode_image_rgb(bomb, max_pixels=None)
    assert err.value.reason == "unreadable image"
    garbage = tmp_path / "garbage.jpg"
    garbage.write_bytes(b"\xff\xd8\xff\xe0" + b"\x00" * 50)
    with pytest.raises(DataError, match="garbage.jpg"):
        decode_image_rgb(garbage)
    with pytest.raises(DataError, match="image file not found"):
        decode_image_rgb(tmp_path / "gone.jpg")
    good = tmp_path / "good.jpg"
    write_jpeg(good, 32, 16)
    rgb = decode_image_rgb(good)
    assert rgb.shape == (16, 32, 3) and rgb.dtype == np.uint8
    assert tuple(int(v) for v in rgb[0, 0]) == pytest.approx((120, 160, 200), abs=3)  # RGB
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(DataError, match="truncated|not a readable image"):
        decode_image_rgb(cut, require_complete=True)


def test_bmp_header_is_read_without_decoding(tmp_path) -> None:
    bmp = tmp_path / "big.bmp"
    header = struct.pack("<2sIHHI", b"BM", 54, 0, 0, 54)
    dib = struct.pack("<IiiHHIIiiII", 40, 40_000, 40_000, 1, 24, 0, 0, 2835, 2835, 0, 0)
    bmp.write_bytes(header + dib + b"\x00" * 64)
    with pytest.raises(DataError, match="image too large"):
        image_size(bmp)
    assert image_size(bmp, max_pixels=None) == (40_000, 40_000)
    assert DEFAULT_MAX_PIXELS == 100_000_000


def test_pillow_bomb_does_not_escape_the_truncation_check(tmp_path) -> None:
    big = jpeg_claiming(tmp_path / "big.jpg", 60_000, 60_000)  # 3.6 Gpx: a Pillow bomb
    raw = big.read_bytes()[:-2]  # no end-of-image marker: Pillow is asked
    assert jpeg_is_complete(raw, big) in (True, False)
