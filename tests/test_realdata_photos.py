"""Poses read from real photos of real cameras (shared/realdata), against their SOURCE.md /
VERIFY.json values (exifread / exiftool readings made by whoever collected the files)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from geograph_cli.data.exif import read_image_pose, read_image_pose_notes
from geograph_cli.data.folder import read_folder
from geograph_cli.errors import DataError

# (folder, file relative to it, heading, heading_ref, camera kind); heading None = NaN.
PHOTOS = [
    ("exif-py", "gps/DSCN0010.jpg", None, "unknown", "pinhole"),
    ("exif-py", "gps/DSCN0042.jpg", None, "unknown", "pinhole"),
    ("exif-py", "jpg/hdr/iphone_hdr_NO.jpg", 99837 / 469, "true", "pinhole"),
    ("exif-py", "jpg/Kodak_CX7530.jpg", None, "unknown", "pinhole"),
    ("exif-py", "jpg/tests/nikon_D3100_TypeError.jpg", None, "unknown", "pinhole"),
    ("mapillary_tools", "DSC00001.JPG", 270.89, "track", "pinhole"),
    ("mapillary_tools", "test_exif.jpg", 1.0, "true", "pinhole"),
    ("mapillary_tools", "fixed_exif.jpg", 1212087 / 8192, "unknown", "pinhole"),
    ("opensfm_berlin", "images/01.jpg", 54.74463, "true", "pinhole"),
    ("opensfm_berlin", "images/02.jpg", 60.50159, "true", "pinhole"),
    ("opensfm_berlin", "images/03.jpg", 61.76562, "true", "pinhole"),
    ("trek-view_360-camera-metadata", "GSAG2002.JPG", 0.0, "unknown", "equirectangular"),
    ("trek-view_360-camera-metadata", "R0014760.JPG", None, "unknown", "equirectangular"),
]


def verified(realdata: Path, folder: str, name: str) -> dict:
    entries = json.loads((realdata / folder / "VERIFY.json").read_text())
    return next(e for e in entries if e["file"] == name)


@pytest.mark.parametrize(("folder", "relative", "heading", "ref", "kind"), PHOTOS)
def test_real_photo_pose(
    realdata: Path, folder: str, relative: str, heading: float | None, ref: str, kind: str
) -> None:
    path = realdata / folder / relative
    expected = verified(realdata, folder, path.name)
    record = read_image_pose(path)
    # VERIFY.json rounds to 8 decimals (about 1 mm).
    assert record.lat == pytest.approx(expected["lat"], abs=2e-8)
    assert record.lon == pytest.approx(expected["lon"], abs=2e-8)
    assert [record.width, record.height] == expected["pixels"]
    assert record.camera["kind"] == kind
    assert record.heading_ref == ref
    if heading is None:
        assert math.isnan(record.heading_deg)
    else:
        assert record.heading_deg == pytest.approx(heading, abs=1e-4)


def test_iphone_4s_field_of_view_from_35mm_focal(realdata: Path) -> None:
    # FocalLengthIn35mmFilm 35 on a 3264 px long side: hfov = 2 atan(18 / 35) = 54.4 degrees.
    record = read_image_pose(realdata / "opensfm_berlin/images/01.jpg")
    assert record.camera["hfov_deg"] == pytest.approx(2 * math.degrees(math.atan(18 / 35)))


def test_gear_360_adobe_xmp_gps_and_gpano_heading(realdata: Path) -> None:
    # No EXIF GPS: the position is XMP "0,4.21601S" / "34,22.91611E" (mapillary_tools expects
    # -0.0702668, 34.3819352); the heading is GPano:PoseHeadingDegrees 176.3.
    record, notes = read_image_pose_notes(realdata / "mapillary_tools/adobe_coords.jpg")
    assert record.source == "xmp"
    assert record.lat == pytest.approx(-0.0702668, abs=1e-7)
    assert record.lon == pytest.approx(34.3819352, abs=1e-7)
    assert record.heading_deg == pytest.approx(176.3)
    assert record.heading_ref == "true"
    # The 32 x 28 thumbnail of a 7776 x 3888 panorama: angles follow the file's own pixels.
    assert record.camera == {"width": 32, "height": 28, "kind": "equirectangular"}
    assert any("differs from the file's pixels" in n.text for n in notes)


def test_magnetic_headings_turned_to_true_north(realdata: Path) -> None:
    pytest.importorskip("pygeomag")
    # Pixel 6, 2024-05-07, Zhejiang: GPSImgDirection 99 M; WMM declination there is about -6.
    record, notes = read_image_pose_notes(realdata / "pillow/ultrahdr.jpg")
    declination = next(n.value for n in notes if n.value is not None)
    assert -7.0 < declination < -5.0
    assert record.heading_ref == "true"
    assert record.heading_deg == pytest.approx(99.0 + declination)
    # Galaxy S7 in western Germany: 291.39 M, declination a couple of degrees east.
    record, notes = read_image_pose_notes(realdata / "exif-py/jpg/tests/67-0_length_string.jpg")
    declination = next(n.value for n in notes if n.value is not None)
    assert 0.5 < declination < 4.0
    assert record.heading_deg == pytest.approx(291.39 + declination)


def test_truncated_phone_jpeg_reads_from_its_header(realdata: Path) -> None:
    record = read_image_pose(realdata / "pillow/ultrahdr.jpg")
    assert (record.lat, record.lon) == pytest.approx((30.62765, 119.73876667), abs=2e-8)
    assert (record.width, record.height) == (1512, 2688)
    assert record.camera["kind"] == "pinhole"


@pytest.mark.parametrize(
    ("relative", "reason", "words"),
    [
        ("pillow/exif_gps.jpg", "malformed gps", "GPSLatitude must be 3 rationals"),
        ("mapillary_tools/corrupt_exif.jpg", "corrupt exif", "GPSAltitudeRef"),
    ],
)
def test_bad_real_files_refused_by_name(
    realdata: Path, relative: str, reason: str, words: str
) -> None:
    path = realdata / relative
    with pytest.raises(DataError) as info:
        read_image_pose(path)
    assert info.value.reason == reason
    assert path.name in str(info.value)
    assert words in str(info.value)


def test_real_folder_reads_good_photos_and_names_the_bad(realdata: Path) -> None:
    records = read_folder(realdata / "mapillary_tools")
    ids = {c.image_id for c in records.cameras}
    assert ids == {"DSC00001", "adobe_coords", "fixed_exif", "test_exif"}
    assert [Path(s.path).name for s in records.skipped] == ["corrupt_exif.jpg"]
    assert any("course over ground" in note for note in records.notes)
    with pytest.raises(DataError, match="corrupt_exif.jpg"):
        read_folder(realdata / "mapillary_tools", strict=True)


def test_berlin_folder_ignores_its_tracks_csv_and_mask_pngs(realdata: Path) -> None:
    records = read_folder(realdata / "opensfm_berlin")
    assert sorted(c.image_id for c in records.cameras) == ["images/01", "images/02", "images/03"]
    assert all(c.source == "exif" and c.heading_ref == "true" for c in records.cameras)
    assert any("tracks_example.csv is not a pose table" in n for n in records.notes)
    assert {Path(s.path).parent.name for s in records.skipped} == {"masks"}
    assert all(s.reason.startswith("no pose") for s in records.skipped)
