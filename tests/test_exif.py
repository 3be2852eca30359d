"""EXIF / XMP pose reading on small synthetic photos, one field changed at a time."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from geograph_cli.data import exif as exif_module
from geograph_cli.data.exif import DEFAULT_HFOV_DEG, read_image_pose, read_image_pose_notes
from geograph_cli.data.xmp import XmpError, parse_xmp_coordinate, parse_xmp_number, parse_xmp_pose
from geograph_cli.errors import DataError
from geograph_cli.geometry import Pinhole

R = IFDRational


def dms(degrees: float, minutes: float, seconds: float) -> tuple[IFDRational, ...]:
    return (R(degrees), R(minutes), R(seconds))


# 43°28'2.814"N 11°53'6.456"W: the exif-py Nikon position with the longitude flipped west.
BASE_GPS: dict[int, Any] = {
    0x01: "N",
    0x02: (R(43), R(28), R(2814, 1000)),
    0x03: "W",
    0x04: (R(11), R(53), R(6456, 1000)),
}
BASE_LAT = 43 + 28 / 60 + 2.814 / 3600
BASE_LON = -(11 + 53 / 60 + 6.456 / 3600)


def exif_bytes(
    gps: dict[int, Any] | None = None,
    exif_ifd: dict[int, Any] | None = None,
    ifd0: dict[int, Any] | None = None,
    endian: str = "<",
) -> bytes:
    exif = Image.Exif()
    exif.endian = endian
    for tag, value in (ifd0 or {}).items():
        exif[tag] = value
    if exif_ifd:
        exif[0x8769] = dict(exif_ifd)
    if gps is not None:
        exif.get_ifd(0x8825).update(gps)
    return exif.tobytes()


def write_photo(
    path: Path,
    gps: dict[int, Any] | None = None,
    exif_ifd: dict[int, Any] | None = None,
    ifd0: dict[int, Any] | None = None,
    xmp: str | None = None,
    size: tuple[int, int] = (64, 48),
    endian: str = "<",
    raw_exif: bytes | None = None,
) -> Path:
    """A tiny JPEG (or PNG, by suffix) with the given EXIF tags and XMP packet."""
    kwargs: dict[str, Any] = {}
    if raw_exif is not None:
        kwargs["exif"] = raw_exif
    elif gps is not None or exif_ifd or ifd0:
        kwargs["exif"] = exif_bytes(gps, exif_ifd, ifd0, endian)
    fmt = "PNG" if path.suffix.lower() == ".png" else "JPEG"
    if xmp is not None and fmt == "JPEG":
        kwargs["xmp"] = xmp.encode()
    Image.new("RGB", size, (90, 120, 60)).save(path, fmt, **kwargs)
    return path


def gpano_xmp(heading: str | None = "123.4", extra: str = "", as_elements: bool = False) -> str:
    fields = {
        "ProjectionType": "equirectangular",
        "FullPanoWidthPixels": "128",
        "FullPanoHeightPixels": "64",
        "CroppedAreaImageWidthPixels": "128",
        "CroppedAreaImageHeightPixels": "64",
        "CroppedAreaLeftPixels": "0",
        "CroppedAreaTopPixels": "0",
    }
    if heading is not None:
        fields["PoseHeadingDegrees"] = heading
    if as_elements:
        body = "".join(f"<GPano:{k}>{v}</GPano:{k}>" for k, v in fields.items())
        attrs, children = "", body
    else:
        attrs = " ".join(f'GPano:{k}="{v}"' for k, v in fields.items())
        children = ""
    return (
        '<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?>'
        '<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF '
        'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#">'
        '<rdf:Description rdf:about="" xmlns:GPano="http://ns.google.com/photos/1.0/panorama/" '
        f'xmlns:exif="http://ns.adobe.com/exif/1.0/" {attrs} {extra}>{children}'
        '</rdf:Description></rdf:RDF></x:xmpmeta><?xpacket end="w"?>'
    )


def refused(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        read_image_pose(path)
    assert path.name in str(info.value)
    return info.value


# --- position -------------------------------------------------------------------------


@pytest.mark.parametrize("endian", ["<", ">"])
def test_dms_position_with_refs_in_both_byte_orders(tmp_path: Path, endian: str) -> None:
    path = write_photo(tmp_path / "a.jpg", gps=BASE_GPS, endian=endian)
    with open(path, "rb") as handle:
        assert (b"II*\x00" if endian == "<" else b"MM\x00*") in handle.read(64)
    record = read_image_pose(path)
    assert record.lat == pytest.approx(BASE_LAT, abs=1e-9)
    assert record.lon == pytest.approx(BASE_LON, abs=1e-9)
    assert record.source == "exif"
    assert record.image_id == "a"
    assert (record.camera["width"], record.camera["height"]) == (64, 48)


def test_south_latitude_and_degrees_decimal_minutes(tmp_path: Path) -> None:
    gps = {0x01: "S", 0x02: (R(0), R(11139, 500), R(0)), 0x03: "E", 0x04: dms(36, 3.385, 0)}
    record = read_image_pose(write_photo(tmp_path / "k.jpg", gps=gps))
    assert record.lat == pytest.approx(-(11139 / 500) / 60, abs=1e-9)
    assert record.lon == pytest.approx(36 + 3.385 / 60, abs=1e-9)


def test_png_with_exif_chunk(tmp_path: Path) -> None:
    record = read_image_pose(write_photo(tmp_path / "p.png", gps=BASE_GPS))
    assert record.lat == pytest.approx(BASE_LAT, abs=1e-9)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({0x02: (R(43), R(28, 0), R(2))}, "zero denominator"),
        ({0x02: dms(43, 75, 0)}, "out-of-range"),
        ({0x02: dms(95, 0, 0)}, "beyond 90"),
        ({0x04: dms(181, 0, 0)}, "beyond 180"),
        ({0x01: "X"}, "GPSLatitudeRef"),
        ({0x03: ""}, "GPSLongitudeRef"),
        ({0x02: R(4294967295)}, "3 rationals"),
        ({0x11: R(400), 0x10: "T"}, "outside 0..360"),
        ({0x11: R(1, 0), 0x10: "T"}, "zero denominator"),
    ],
)
def test_malformed_gps_one_field_at_a_time(
    tmp_path: Path, change: dict[int, Any], words: str
) -> None:
    error = refused(write_photo(tmp_path / "bad.jpg", gps={**BASE_GPS, **change}))
    assert error.reason == "malformed gps"
    assert words in str(error)


def test_missing_ref_and_missing_longitude_are_malformed(tmp_path: Path) -> None:
    no_ref = {k: v for k, v in BASE_GPS.items() if k != 0x01}
    assert refused(write_photo(tmp_path / "r.jpg", gps=no_ref)).reason == "malformed gps"
    lat_only = {0x01: "N", 0x02: BASE_GPS[0x02]}
    error = refused(write_photo(tmp_path / "l.jpg", gps=lat_only))
    assert error.reason == "malformed gps" and "GPSLongitude is missing" in str(error)


def test_no_exif_and_null_island_are_no_pose(tmp_path: Path) -> None:
    assert refused(write_photo(tmp_path / "plain.jpg")).reason == "no pose"
    zero = {0x01: "N", 0x02: dms(0, 0, 0), 0x03: "E", 0x04: dms(0, 0, 0)}
    error = refused(write_photo(tmp_path / "zero.jpg", gps=zero))
    assert error.reason == "no pose" and "0,0" in str(error)
    only_time = {0x1D: "2024:01:01"}
    assert refused(write_photo(tmp_path / "t.jpg", gps=only_time)).reason == "no pose"


def test_wrong_tag_type_and_truncated_block_are_corrupt_exif(tmp_path: Path) -> None:
    # GPSAltitudeRef must be a BYTE; mapillary_tools' corrupt_exif.jpg has it as a RATIONAL.
    # Pillow writes every known tag with its proper type, so the bad entry is made by
    # renumbering the GPSAltitude (RATIONAL, count 1) entry to tag 5 in the TIFF bytes.
    good = exif_bytes({**BASE_GPS, 0x06: R(703, 10)})
    altitude_entry = b"\x06\x00\x05\x00\x01\x00\x00\x00"
    assert good.count(altitude_entry) == 1
    wrong_type = good.replace(altitude_entry, b"\x05" + altitude_entry[1:])
    error = refused(write_photo(tmp_path / "type.jpg", raw_exif=wrong_type))
    assert error.reason == "corrupt exif" and "GPSAltitudeRef" in str(error)
    truncated = exif_bytes(BASE_GPS)[:40]
    error = refused(write_photo(tmp_path / "cut.jpg", raw_exif=truncated))
    assert error.reason == "corrupt exif"


def test_not_an_image(tmp_path: Path) -> None:
    text = tmp_path / "notes.jpg"
    text.write_text("not a photo")
    assert refused(text).reason == "not an image"
    gif = tmp_path / "anim.jpg"
    Image.new("P", (8, 8)).save(gif, "GIF")
    error = refused(gif)
    assert error.reason == "not an image" and "GIF" in str(error)


def test_truncated_image_data_still_gives_the_pose(tmp_path: Path) -> None:
    full = write_photo(tmp_path / "full.jpg", gps=BASE_GPS, size=(256, 128))
    data = full.read_bytes()
    cut = tmp_path / "cut.jpg"
    start_of_scan = data.index(b"\xff\xda")
    cut.write_bytes(data[: start_of_scan + 20])  # headers intact, compressed pixels cut off
    with Image.open(cut) as image, pytest.raises(OSError):
        image.load()  # the pixels really are broken
    record = read_image_pose(cut)
    assert record.lat == pytest.approx(BASE_LAT, abs=1e-9)
    assert (record.width, record.height) == (256, 128)


# --- heading ------------------------------------------------------------------------


def test_true_heading(tmp_path: Path) -> None:
    gps = {**BASE_GPS, 0x10: "T", 0x11: R(21287, 100)}
    record = read_image_pose(write_photo(tmp_path / "t.jpg", gps=gps))
    assert record.heading_deg == pytest.approx(212.87)
    assert record.heading_ref == "true"


@pytest.mark.parametrize("ref", [None, "", "\x00"])
def test_heading_without_reference_is_unknown(tmp_path: Path, ref: str | None) -> None:
    gps = {**BASE_GPS, 0x11: R(1212087, 8192)}
    if ref is not None:
        gps[0x10] = ref
    record, notes = read_image_pose_notes(write_photo(tmp_path / "u.jpg", gps=gps))
    assert record.heading_deg == pytest.approx(1212087 / 8192)
    assert record.heading_ref == "unknown"
    assert any("no T/M reference" in n.text for n in notes)


def test_magnetic_heading_turned_to_true_north(tmp_path: Path) -> None:
    pygeomag = pytest.importorskip("pygeomag")
    gps = {**BASE_GPS, 0x10: "M", 0x11: R(99), 0x1D: "2024:05:07"}
    record, notes = read_image_pose_notes(write_photo(tmp_path / "m.jpg", gps=gps))
    year = 2024 + (4 * 30.4 + 6) / 365.25
    expected = pygeomag.GeoMag(base_year=2024).calculate(BASE_LAT, BASE_LON, 0.0, year).d
    assert 0.5 < abs(expected) < 10  # central Italy, 2024: a few degrees east
    assert record.heading_ref == "true"
    assert record.heading_deg == pytest.approx((99 + expected) % 360, abs=1e-6)
    declination_notes = [n for n in notes if n.value is not None]
    assert declination_notes and declination_notes[0].value == pytest.approx(expected)
    assert "WMM2020" in declination_notes[0].text


def test_magnetic_heading_kept_without_the_magnetic_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(exif_module, "magnetic_declination", lambda lat, lon, year: None)
    gps = {**BASE_GPS, 0x10: "M", 0x11: R(99)}
    record, notes = read_image_pose_notes(write_photo(tmp_path / "m.jpg", gps=gps))
    assert record.heading_deg == 99.0
    assert record.heading_ref == "magnetic"
    assert any("kept magnetic" in n.text for n in notes)


def test_track_is_the_fallback_heading(tmp_path: Path) -> None:
    gps = {**BASE_GPS, 0x0E: "T", 0x0F: R(27089, 100)}
    record, notes = read_image_pose_notes(write_photo(tmp_path / "d.jpg", gps=gps))
    assert record.heading_deg == pytest.approx(270.89)
    assert record.heading_ref == "track"
    assert any("course over ground" in n.text for n in notes)
    # A camera heading, when present, beats the track.
    both = {**gps, 0x10: "T", 0x11: R(10)}
    assert read_image_pose(write_photo(tmp_path / "e.jpg", gps=both)).heading_deg == 10.0


def test_position_without_heading_gives_nan(tmp_path: Path) -> None:
    record = read_image_pose(write_photo(tmp_path / "n.jpg", gps=BASE_GPS))
    assert math.isnan(record.heading_deg)
    assert record.heading_ref == "unknown"


def test_mapillary_json_heading(tmp_path: Path) -> None:
    description = json.dumps({"MAPCompassHeading": {"TrueHeading": 54.74, "MagneticHeading": 1}})
    path = write_photo(tmp_path / "j.jpg", gps=BASE_GPS, ifd0={0x010E: description})
    record = read_image_pose(path)
    assert record.heading_deg == pytest.approx(54.74)
    assert record.heading_ref == "true"
    other_json = json.dumps({"key_list": [1, 2]})
    path = write_photo(tmp_path / "o.jpg", gps=BASE_GPS, ifd0={0x010E: other_json})
    plain = read_image_pose(path)
    assert math.isnan(plain.heading_deg)


# --- camera ---------------------------------------------------------------------------


def test_focal_length_35mm_gives_the_pinhole(tmp_path: Path) -> None:
    record = read_image_pose(write_photo(tmp_path / "f.jpg", gps=BASE_GPS, exif_ifd={0xA405: 28}))
    assert record.camera == Pinhole.from_focal_35mm(64, 48, 28.0).to_dict()
    assert record.camera["hfov_deg"] == pytest.approx(2 * math.degrees(math.atan(18 / 28)))


def test_default_field_of_view_is_noted(tmp_path: Path) -> None:
    record, notes = read_image_pose_notes(write_photo(tmp_path / "g.jpg", gps=BASE_GPS))
    assert record.camera["kind"] == "pinhole"
    assert record.camera["hfov_deg"] == DEFAULT_HFOV_DEG
    assert any("FocalLengthIn35mmFilm" in n.text for n in notes)


@pytest.mark.parametrize("as_elements", [False, True])
def test_gpano_equirectangular_with_pose_heading(tmp_path: Path, as_elements: bool) -> None:
    path = write_photo(
        tmp_path / "pano.jpg", gps=BASE_GPS, xmp=gpano_xmp(as_elements=as_elements), size=(128, 64)
    )
    record = read_image_pose(path)
    assert record.camera == {"width": 128, "height": 64, "kind": "equirectangular"}
    assert record.heading_deg == pytest.approx(123.4)
    assert record.heading_ref == "true"


def test_gpano_zero_heading_is_a_placeholder(tmp_path: Path) -> None:
    path = write_photo(tmp_path / "z.jpg", gps=BASE_GPS, xmp=gpano_xmp("0.0"), size=(128, 64))
    record = read_image_pose(path)
    assert record.heading_deg == 0.0 and record.heading_ref == "unknown"
    # A real GPSImgDirection wins over the placeholder.
    gps = {**BASE_GPS, 0x10: "T", 0x11: R(45)}
    path = write_photo(tmp_path / "y.jpg", gps=gps, xmp=gpano_xmp("0.0"), size=(128, 64))
    assert read_image_pose(path).heading_deg == 45.0


def test_cropped_panorama_is_refused(tmp_path: Path) -> None:
    xmp = gpano_xmp().replace('CroppedAreaTopPixels="0"', 'CroppedAreaTopPixels="10"')
    error = refused(write_photo(tmp_path / "crop.jpg", gps=BASE_GPS, xmp=xmp, size=(128, 44)))
    assert error.reason == "unsupported camera"


def test_adobe_xmp_gps_when_exif_has_none(tmp_path: Path) -> None:
    extra = (
        'exif:GPSLatitude="0,4.21601S" exif:GPSLongitude="34,22.91611E" '
        'exif:GPSImgDirection="1763/10" exif:GPSImgDirectionRef="T"'
    )
    path = write_photo(tmp_path / "adobe.jpg", xmp=gpano_xmp(None, extra=extra), size=(128, 64))
    record = read_image_pose(path)
    assert record.source == "xmp"
    assert record.lat == pytest.approx(-(4.21601 / 60), abs=1e-9)
    assert record.lon == pytest.approx(34 + 22.91611 / 60, abs=1e-9)
    assert record.heading_deg == pytest.approx(176.3)
    bad = gpano_xmp(None, extra='exif:GPSLatitude="0,4.2Q" exif:GPSLongitude="34,22.9E"')
    error = refused(write_photo(tmp_path / "adobe_bad.jpg", xmp=bad, size=(128, 64)))
    assert error.reason == "malformed gps" and "exif:GPSLatitude" in str(error)
    # A broken XMP copy of the GPS is refused even beside a good EXIF GPS block.
    both = write_photo(tmp_path / "both.jpg", gps=BASE_GPS, xmp=bad, size=(128, 64))
    assert refused(both).reason == "malformed gps"


def test_xmp_with_doctype_is_ignored_not_parsed(tmp_path: Path) -> None:
    evil = '<!DOCTYPE x [<!ENTITY a "aaaa">]>' + gpano_xmp()
    record, notes = read_image_pose_notes(write_photo(tmp_path / "e.jpg", gps=BASE_GPS, xmp=evil))
    assert record.camera["kind"] == "pinhole"
    assert any("XMP packet ignored" in n.text for n in notes)


# --- XMP value parsers ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "axis", "expected"),
    [
        ("0,4.21601S", "lat", -0.0702668333),
        ("34,22.91611E", "lon", 34.3819351667),
        ("34,8,30N", "lat", 34.1416666667),
        ("122,34.5W", "lon", -122.575),
    ],
)
def test_adobe_coordinate_known_answers(text: str, axis: str, expected: float) -> None:
    assert parse_xmp_coordinate(text, axis) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    ("text", "axis"),
    [("34,8.1E", "lat"), ("34,8.1", "lat"), ("95,0N", "lat"), ("34,61N", "lat"), ("a,b,cN", "lat")],
)
def test_adobe_coordinate_refusals(text: str, axis: str) -> None:
    with pytest.raises(XmpError):
        parse_xmp_coordinate(text, axis)


def test_xmp_numbers_and_packet_errors() -> None:
    assert parse_xmp_number("1763/10") == pytest.approx(176.3)
    assert parse_xmp_number(" -0.0 ") == 0.0
    for bad in ("1/0", "abc", "nan"):
        with pytest.raises(XmpError):
            parse_xmp_number(bad)
    with pytest.raises(XmpError):
        parse_xmp_pose(b"<x:xmpmeta><unclosed></x:xmpmeta>")
    pose = parse_xmp_pose(gpano_xmp())
    assert pose.is_equirectangular and not pose.is_cropped
    assert (pose.full_width, pose.full_height) == (128, 64)


def test_exif_bytes_round_trip_through_pillow() -> None:
    # The helper itself: what it writes is what Pillow reads back.
    data = exif_bytes(BASE_GPS, endian=">")
    image = Image.new("RGB", (8, 8))
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", exif=data)
    buffer.seek(0)
    with Image.open(buffer) as reread:
        gps = reread.getexif().get_ifd(0x8825)
    assert gps[0x01] == "N" and float(gps[0x02][2]) == pytest.approx(2.814)


def test_declination_known_answer_and_extrapolation() -> None:
    pytest.importorskip("pygeomag")
    # NOAA / pygeomag documented value: Space Needle, Seattle, 2025.25 -> 15.0656 deg east.
    declination, model = exif_module.magnetic_declination(47.6205, -122.3493, 2025.25)
    assert declination == pytest.approx(15.0656296, abs=1e-6)
    assert model == "WMM2025"
    _, old_model = exif_module.magnetic_declination(43.0, 11.0, 2008.8)
    assert old_model == "WMM2010 extrapolated to 2009"
    pole, _ = exif_module.magnetic_declination(90.0, 0.0, 2024.5)
    assert math.isfinite(pole)
