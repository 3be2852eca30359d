"""Plain folders of photos: recursion, skipping vs strict, sidecar CSV precedence and errors."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from PIL.TiffImagePlugin import IFDRational as R
from test_exif import BASE_GPS, BASE_LAT, BASE_LON, write_photo

from geograph_cli.data.folder import find_images, read_folder, read_sidecar
from geograph_cli.errors import DataError

TRUE_HEADING_GPS = {**BASE_GPS, 0x10: "T", 0x11: R(30)}


def photo_folder(root: Path) -> Path:
    """a.jpg (EXIF pose), sub/b.JPG (EXIF pose), sub/deep/c.png (no EXIF), .hidden/d.jpg."""
    (root / "sub" / "deep").mkdir(parents=True)
    (root / ".hidden").mkdir()
    write_photo(root / "a.jpg", gps=TRUE_HEADING_GPS)
    write_photo(root / "sub" / "b.JPG", gps=BASE_GPS, exif_ifd={0xA405: 28})
    write_photo(root / "sub" / "deep" / "c.png")
    write_photo(root / ".hidden" / "d.jpg", gps=BASE_GPS)
    (root / "readme.txt").write_text("not an image")
    return root


def test_recursive_case_insensitive_and_hidden_folders_skipped(tmp_path: Path) -> None:
    src = photo_folder(tmp_path)
    names = [p.relative_to(src).as_posix() for p in find_images(src)]
    assert names == ["a.jpg", "sub/b.JPG", "sub/deep/c.png"]


def test_default_skips_bad_items_and_says_why(tmp_path: Path) -> None:
    src = photo_folder(tmp_path)
    records = read_folder(src)
    assert [c.image_id for c in records.cameras] == ["a", "sub/b"]
    a, b = records.cameras
    assert a.heading_deg == 30.0 and a.heading_ref == "true" and a.source == "exif"
    assert (b.lat, b.lon) == pytest.approx((BASE_LAT, BASE_LON))
    assert math.isnan(b.heading_deg)
    assert len(records.skipped) == 1
    assert records.skipped[0].path.endswith("c.png")
    assert records.skipped[0].reason.startswith("no pose")
    assert any(n.startswith("1 image: GPS position but no heading") for n in records.notes)


def test_strict_raises_the_first_bad_item(tmp_path: Path) -> None:
    src = photo_folder(tmp_path)
    with pytest.raises(DataError) as info:
        read_folder(src, strict=True)
    assert info.value.reason == "no pose" and "c.png" in str(info.value)


def test_notes_count_images(tmp_path: Path) -> None:
    for i in range(3):
        write_photo(tmp_path / f"p{i}.jpg", gps=TRUE_HEADING_GPS)
    records = read_folder(tmp_path)
    assert any(n.startswith("3 images: no FocalLengthIn35mmFilm") for n in records.notes)


def test_empty_and_missing_folders(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no JPEG or PNG"):
        read_folder(tmp_path)
    with pytest.raises(DataError, match="not a folder"):
        read_folder(tmp_path / "nope")


def test_duplicate_image_ids_keep_the_first(tmp_path: Path) -> None:
    write_photo(tmp_path / "x.jpg", gps=TRUE_HEADING_GPS)
    write_photo(tmp_path / "x.png", gps=TRUE_HEADING_GPS)
    records = read_folder(tmp_path)
    assert [Path(c.image_path).name for c in records.cameras] == ["x.jpg"]
    assert records.skipped[0].reason.startswith("duplicate image id: 'x' is also x.jpg")


# --- sidecar CSV ----------------------------------------------------------------------


def test_poses_csv_wins_over_exif_and_fills_images_without_it(tmp_path: Path) -> None:
    src = photo_folder(tmp_path)
    (src / "poses.csv").write_text(
        "image,lat,lon,heading,camera,hfov_deg,height_m,split\n"
        "a.jpg,51.5,-0.1,360,,,,train\n"  # overrides a.jpg's EXIF; 360 wraps to 0
        "sub/deep/c.png,51.6,-0.2,-90,equirectangular,,2.5,val\n"
        "b.JPG,51.7,-0.3,45,pinhole,80,,\n"  # bare file name, unique in the tree
    )
    records = read_folder(src)
    by_id = {c.image_id: c for c in records.cameras}
    assert set(by_id) == {"a", "sub/b", "sub/deep/c"}
    a, b, c = by_id["a"], by_id["sub/b"], by_id["sub/deep/c"]
    assert (a.lat, a.lon, a.heading_deg, a.split, a.source) == (51.5, -0.1, 0.0, "train", "csv")
    assert a.heading_ref == "true"
    assert c.camera == {"width": 64, "height": 48, "kind": "equirectangular"}
    assert (c.heading_deg, c.height_m, c.split) == (270.0, 2.5, "val")
    assert b.camera == {"width": 64, "height": 48, "hfov_deg": 80.0, "kind": "pinhole"}
    assert not records.skipped
    assert any("3 of 3 images posed by the sidecar" in n for n in records.notes)


def test_csv_row_without_camera_takes_the_exif_focal_length(tmp_path: Path) -> None:
    write_photo(tmp_path / "f.jpg", exif_ifd={0xA405: 28})
    (tmp_path / "mine.csv").write_text("image,lat,lon,heading\nf.jpg,10,20,30\n")
    (camera,) = read_folder(tmp_path).cameras  # the lone CSV is the sidecar
    assert camera.camera["hfov_deg"] == pytest.approx(65.47, abs=0.01)
    assert (camera.lat, camera.lon, camera.heading_deg) == (10.0, 20.0, 30.0)


def test_explicit_sidecar_outside_the_folder(tmp_path: Path) -> None:
    src = tmp_path / "photos"
    src.mkdir()
    write_photo(src / "a.jpg")
    sidecar = tmp_path / "elsewhere.csv"
    sidecar.write_text("image,lat,lon,heading\na.jpg,1,2,3\n")
    (camera,) = read_folder(src, sidecar=sidecar).cameras
    assert (camera.lat, camera.lon, camera.source) == (1.0, 2.0, "csv")
    with pytest.raises(DataError, match="sidecar CSV not found"):
        read_folder(src, sidecar=tmp_path / "missing.csv")


BAD_ROWS = [
    ("a.jpg,abc,2,3", "lat 'abc' is not a number"),
    ("a.jpg,95,2,3", "lat 95 is outside"),
    ("a.jpg,1,200,3", "lon 200 is outside"),
    (",1,2,3", "image is empty"),
    ("a.jpg,1,2", "3 fields, the header has 4"),
    ("a.jpg,1,2,nan", "is not finite"),
    ("a.jpg,1,2,400", "heading 400 is outside"),
]


@pytest.mark.parametrize(("row", "words"), BAD_ROWS)
def test_bad_csv_rows_name_the_file_and_line(tmp_path: Path, row: str, words: str) -> None:
    write_photo(tmp_path / "a.jpg", gps=TRUE_HEADING_GPS)
    csv_path = tmp_path / "poses.csv"
    csv_path.write_text(f"image,lat,lon,heading\n\n{row}\n")
    records = read_folder(tmp_path)
    (skipped,) = records.skipped
    assert skipped.path == str(csv_path)
    assert skipped.reason.startswith("bad csv row: line 3: ") and words in skipped.reason
    # The image falls back to its own EXIF pose.
    assert [c.source for c in records.cameras] == ["exif"]
    with pytest.raises(DataError) as info:
        read_folder(tmp_path, strict=True)
    assert str(info.value).startswith(f"{csv_path}: line 3: ")


def test_bad_camera_and_optional_columns(tmp_path: Path) -> None:
    csv_path = tmp_path / "poses.csv"
    csv_path.write_text(
        "Image,Lat,Lon,Heading,Camera,hfov_deg,height_m\n"
        "a.jpg,1,2,3,fisheye,,\n"
        "a.jpg,1,2,3,pinhole,180,\n"
        "a.jpg,1,2,3,,,0\n"
    )
    rows, errors = read_sidecar(csv_path)
    assert rows == []
    lines = [str(e).split(": ", 1)[1].split(":")[0] for e in errors]
    assert lines == ["line 2", "line 3", "line 4"]
    assert "camera 'fisheye'" in str(errors[0])
    assert "hfov_deg 180" in str(errors[1])
    assert "height_m 0 must be positive" in str(errors[2])


def test_csv_rows_for_missing_images(tmp_path: Path) -> None:
    write_photo(tmp_path / "a.jpg", gps=TRUE_HEADING_GPS)
    (tmp_path / "poses.csv").write_text("image,lat,lon,heading\nghost.jpg,1,2,3\n")
    records = read_folder(tmp_path)
    reason = records.skipped[0].reason
    assert reason.startswith("image not found: line 2: ") and "ghost.jpg" in reason
    assert [c.image_id for c in records.cameras] == ["a"]


def test_poses_csv_without_required_columns_is_an_error(tmp_path: Path) -> None:
    write_photo(tmp_path / "a.jpg", gps=TRUE_HEADING_GPS)
    (tmp_path / "poses.csv").write_text("name,latitude\na.jpg,1\n")
    with pytest.raises(DataError, match=r"poses\.csv: missing column\(s\) image, lat, lon"):
        read_folder(tmp_path)


def test_lone_csv_that_is_not_a_pose_table_is_left_alone(tmp_path: Path) -> None:
    write_photo(tmp_path / "a.jpg", gps=TRUE_HEADING_GPS)
    (tmp_path / "tracks.csv").write_text("track,feature\n1,2\n")
    records = read_folder(tmp_path)
    assert [c.source for c in records.cameras] == ["exif"]
    assert any("tracks.csv is not a pose table" in n for n in records.notes)


def test_several_csvs_without_poses_csv_are_not_guessed(tmp_path: Path) -> None:
    write_photo(tmp_path / "a.jpg", gps=TRUE_HEADING_GPS)
    for name in ("one.csv", "two.csv"):
        (tmp_path / name).write_text("image,lat,lon,heading\na.jpg,1,2,3\n")
    records = read_folder(tmp_path)
    assert [c.source for c in records.cameras] == ["exif"]
    assert any("several CSV files" in n for n in records.notes)


def test_many_photos_read_quickly(tmp_path: Path) -> None:
    first = write_photo(tmp_path / "p0000.jpg", gps=TRUE_HEADING_GPS, size=(640, 480))
    data = first.read_bytes()
    for i in range(1, 300):
        (tmp_path / f"p{i:04d}.jpg").write_bytes(data)
    start = time.perf_counter()
    records = read_folder(tmp_path)
    elapsed = time.perf_counter() - start
    assert len(records.cameras) == 300
    assert elapsed < 10.0  # headers only: about 1 ms a photo on one core
