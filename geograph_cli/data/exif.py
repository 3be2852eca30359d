"""Camera poses from the metadata of real photos: EXIF GPS, XMP GPano, Mapillary JSON.

Only the file header is read (Pillow opens lazily and the pixels are never decoded), so a
folder of thousands of photos reads in seconds and a photo whose image data is truncated
still gives its pose; whoever decodes the pixels later meets that problem.

Where the heading comes from, best first:
- 360° photos: GPano:PoseHeadingDegrees (the compass heading of the panorama's centre
  column, our convention exactly), unless it is exactly 0, which GoPro Max and others write
  without having a compass;
- EXIF GPSImgDirection (Ref T: true north, M: magnetic, missing or empty: unknown);
- XMP exif:GPSImgDirection (the same tag copied into XMP by photo editors);
- MAPCompassHeading.TrueHeading in Mapillary JSON stored in EXIF ImageDescription;
- EXIF GPSTrack, the course over ground (heading_ref 'track'): only right for a camera
  looking along the direction of travel.
A photo with a position but none of these gets heading NaN with heading_ref 'unknown'.
Magnetic headings are turned to true north with the World Magnetic Model (pygeomag, offline
coefficients) at the photo's date and place when pygeomag is installed; otherwise they stay
magnetic and say so.
"""

from __future__ import annotations

import functools
import json
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from PIL import Image, UnidentifiedImageError
from PIL.TiffImagePlugin import IFDRational

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS, PARSE_ERRORS, check_pixels
from geograph_cli.data.records import CameraRecord
from geograph_cli.data.xmp import XmpError, XmpGpsError, XmpPose, parse_xmp_pose
from geograph_cli.errors import DataError
from geograph_cli.geometry import Equirectangular, Pinhole

# A phone's main camera (26-28 mm equivalent) sees about 65 degrees across the long side.
DEFAULT_HFOV_DEG = 65.0

GPS_IFD = 0x8825
EXIF_IFD = 0x8769
TAG_IMAGE_DESCRIPTION = 0x010E
TAG_MAKE = 0x010F
TAG_ORIENTATION = 0x0112
TAG_DATETIME = 0x0132
TAG_DATETIME_ORIGINAL = 0x9003
TAG_FOCAL_35MM = 0xA405

GPS_LAT_REF, GPS_LAT, GPS_LON_REF, GPS_LON = 0x01, 0x02, 0x03, 0x04
GPS_TRACK_REF, GPS_TRACK, GPS_DIRECTION_REF, GPS_DIRECTION = 0x0E, 0x0F, 0x10, 0x11
GPS_DATE = 0x1D

# EXIF 2.3 table of GPS tags -> (name, the Python type Pillow gives for the spec's type).
# BYTE and UNDEFINED come back as bytes, ASCII as str, SHORT as int, RATIONAL as IFDRational
# (a tuple of them when the count is above one).
_GPS_SPEC: dict[int, tuple[str, str]] = {
    0x00: ("GPSVersionID", "bytes"),
    0x01: ("GPSLatitudeRef", "str"),
    0x02: ("GPSLatitude", "rational"),
    0x03: ("GPSLongitudeRef", "str"),
    0x04: ("GPSLongitude", "rational"),
    0x05: ("GPSAltitudeRef", "bytes"),
    0x06: ("GPSAltitude", "rational"),
    0x07: ("GPSTimeStamp", "rational"),
    0x08: ("GPSSatellites", "str"),
    0x09: ("GPSStatus", "str"),
    0x0A: ("GPSMeasureMode", "str"),
    0x0B: ("GPSDOP", "rational"),
    0x0C: ("GPSSpeedRef", "str"),
    0x0D: ("GPSSpeed", "rational"),
    0x0E: ("GPSTrackRef", "str"),
    0x0F: ("GPSTrack", "rational"),
    0x10: ("GPSImgDirectionRef", "str"),
    0x11: ("GPSImgDirection", "rational"),
    0x12: ("GPSMapDatum", "str"),
    0x1D: ("GPSDateStamp", "str"),
    0x1E: ("GPSDifferential", "int"),
}
_POSITION_TAGS = {GPS_LAT_REF, GPS_LAT, GPS_LON_REF, GPS_LON}
_PARSE_ERRORS = PARSE_ERRORS  # what Pillow's EXIF and header parsers may raise


@dataclass
class PoseNote:
    """One remark about how a pose was read; read_folder counts equal texts.

    value: a number that differs between images (e.g. the declination in degrees) and is
    summarised as a range.
    """

    text: str
    value: float | None = None


@dataclass
class ImageMetadata:
    """What the header of one image file holds, parsed but not yet judged.

    width, height: stored pixel grid; exif_error / xmp_error: why that block could not be
    used (the caller decides whether that is fatal).
    """

    path: Path
    format: str
    width: int
    height: int
    ifd0: dict[int, Any] = field(default_factory=dict)
    exif_ifd: dict[int, Any] = field(default_factory=dict)
    gps_ifd: dict[int, Any] = field(default_factory=dict)
    xmp: XmpPose | None = None
    exif_error: DataError | None = None
    xmp_error: XmpError | None = None


def _clean_ascii(value: Any) -> str:
    """An EXIF ASCII value without the NUL and space padding cameras add."""
    if isinstance(value, bytes):
        value = value.decode("latin-1")
    return str(value).strip("\x00 \t\r\n")


def _read_exif_block(raw: bytes, path: Path) -> tuple[dict, dict, dict]:
    """Raw APP1 / eXIf bytes -> (IFD0, Exif IFD, GPS IFD) dicts; DataError 'corrupt exif'.

    Pillow skips broken tags with a warning ("Possibly corrupt EXIF data"); such a warning,
    or an exception while walking the IFDs, means the block cannot be trusted.
    """
    exif = Image.Exif()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            exif.load(raw)
            ifd0 = dict(exif)
            exif_ifd = dict(exif.get_ifd(EXIF_IFD))
            gps_ifd = dict(exif.get_ifd(GPS_IFD))
        except _PARSE_ERRORS as exc:
            raise DataError(
                f"corrupt exif: the EXIF block does not parse ({exc})", path, "corrupt exif"
            ) from exc
    problems = [str(w.message) for w in caught if not issubclass(w.category, ResourceWarning)]
    if problems:
        raise DataError(f"corrupt exif: {problems[0].strip()}", path, "corrupt exif")
    return ifd0, exif_ifd, gps_ifd


def _has_spec_type(value: Any, kind: str) -> bool:
    items = value if isinstance(value, tuple) else (value,)
    expected = {"bytes": bytes, "str": str, "rational": IFDRational, "int": int}[kind]
    if kind == "int":
        return all(isinstance(v, int) and not isinstance(v, bool) for v in items)
    return all(isinstance(v, expected) for v in items)


def check_gps_types(gps_ifd: dict[int, Any], path: Path) -> None:
    """Refuse a GPS IFD whose tags have other types than the EXIF spec gives them.

    A position tag of the wrong type is 'malformed gps' (e.g. GPSLatitude stored as one
    number); any other GPS tag of the wrong type is 'corrupt exif': the tool that wrote the
    block broke it, and we would rather say so than guess what else it got wrong.
    """
    for tag, value in gps_ifd.items():
        if tag not in _GPS_SPEC:
            continue
        name, kind = _GPS_SPEC[tag]
        if _has_spec_type(value, kind):
            continue
        reason = "malformed gps" if tag in _POSITION_TAGS else "corrupt exif"
        found = type(value).__name__ if not isinstance(value, IFDRational) else "a rational"
        raise DataError(
            f"{reason}: EXIF {name} is stored as {found}, the EXIF standard says {kind}",
            path,
            reason,
        )


def read_image_metadata(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS
                        ) -> ImageMetadata:
    """Open an image header only: size, EXIF IFDs and XMP pose tags.

    Raises DataError 'not an image' when Pillow cannot identify the file as a JPEG or PNG,
    'image too large' when its header claims more than max_pixels pixels (None: no cap),
    'corrupt metadata' when Pillow fails on a header chunk (e.g. a PNG text chunk that
    inflates past 1 MB); EXIF and XMP problems are recorded on the result, not raised.
    """
    try:
        with warnings.catch_warnings():
            # Opening warns for large panoramas (decompression bomb; nothing is decoded here)
            # and for broken EXIF, which _read_exif_block judges on its own.
            warnings.simplefilter("ignore")
            with Image.open(path) as image:
                fmt = image.format or ""
                width, height = image.size
                info = dict(image.info)
    except Image.DecompressionBombError as exc:
        raise DataError(f"image too large: {exc}", path, "image too large") from None
    except (UnidentifiedImageError, OSError, SyntaxError, EOFError) as exc:
        raise DataError(f"not an image: {exc}", path, "not an image") from None
    except _PARSE_ERRORS as exc:  # the one boundary around Pillow's header parsers
        raise DataError(f"corrupt metadata: {type(exc).__name__}: {str(exc)[:200]}", path,
                        "corrupt metadata") from None
    if fmt not in ("JPEG", "MPO", "PNG"):
        raise DataError(f"not an image: a {fmt} file, not a JPEG or PNG", path, "not an image")
    if max_pixels is not None:
        check_pixels(path, width, height, max_pixels)
    meta = ImageMetadata(path=path, format=fmt, width=width, height=height)
    raw_exif = info.get("exif")
    if raw_exif:
        try:
            meta.ifd0, meta.exif_ifd, meta.gps_ifd = _read_exif_block(raw_exif, path)
        except DataError as exc:
            meta.exif_error = exc
    packet = info.get("xmp") or info.get("XML:com.adobe.xmp")
    if packet:
        try:
            meta.xmp = parse_xmp_pose(packet)
        except XmpError as exc:
            meta.xmp_error = exc
        except _PARSE_ERRORS as exc:
            meta.xmp_error = XmpError(f"XMP packet does not parse ({type(exc).__name__})")
    return meta


def _as_float(value: Any, name: str, path: Path) -> float:
    """An EXIF rational -> float; zero denominators and non-finite values are malformed."""
    if isinstance(value, IFDRational) and value.denominator == 0:
        raise DataError(f"malformed gps: {name} has a zero denominator", path, "malformed gps")
    number = float(value)
    if not math.isfinite(number):
        raise DataError(f"malformed gps: {name} is not a finite number", path, "malformed gps")
    return number


def gps_coordinate(value: Any, ref: Any, axis: str, path: Path) -> float:
    """EXIF (degrees, minutes, seconds) rationals + Ref -> signed degrees (S and W negative).

    Also reads degrees + decimal minutes (seconds 0), as some cameras write.
    axis: 'lat' or 'lon'.
    """
    name = "GPSLatitude" if axis == "lat" else "GPSLongitude"
    hemispheres = ("N", "S") if axis == "lat" else ("E", "W")
    if not isinstance(value, tuple) or len(value) != 3:
        count = len(value) if isinstance(value, tuple) else 1
        raise DataError(
            f"malformed gps: {name} must be 3 rationals (degrees, minutes, seconds), "
            f"found {count} value(s)",
            path,
            "malformed gps",
        )
    degrees, minutes, seconds = (_as_float(v, name, path) for v in value)
    if min(degrees, minutes, seconds) < 0 or minutes >= 60 or seconds > 60:
        raise DataError(
            f"malformed gps: {name} {degrees:g} {minutes:g}' {seconds:g}\" has a negative or "
            "out-of-range part",
            path,
            "malformed gps",
        )
    magnitude = degrees + minutes / 60.0 + seconds / 3600.0
    limit = 90.0 if axis == "lat" else 180.0
    if magnitude > limit:
        raise DataError(
            f"malformed gps: {name} {magnitude:.6f} is beyond {limit:g} degrees",
            path,
            "malformed gps",
        )
    ref_text = _clean_ascii(ref).upper() if ref is not None else ""
    if ref_text not in hemispheres:
        shown = f"{ref_text!r}" if ref is not None else "missing"
        raise DataError(
            f"malformed gps: {name}Ref is {shown}, expected {' or '.join(hemispheres)}",
            path,
            "malformed gps",
        )
    return -magnitude if ref_text in ("S", "W") else magnitude


def _direction(value: Any, name: str, path: Path) -> float:
    """A direction in degrees in [0, 360]; 360 is wrapped to 0."""
    degrees = _as_float(value, name, path)
    if not 0.0 <= degrees <= 360.0:
        raise DataError(
            f"malformed gps: {name} {degrees:g} is outside 0..360 degrees", path, "malformed gps"
        )
    return degrees % 360.0


def _heading_ref(ref: Any) -> str:
    """EXIF direction Ref -> 'true', 'magnetic' or 'unknown' (missing, empty or other)."""
    text = _clean_ascii(ref).upper() if ref is not None else ""
    return {"T": "true", "M": "magnetic"}.get(text, "unknown")


def mapillary_true_heading(description: Any) -> float | None:
    """MAPCompassHeading.TrueHeading from Mapillary JSON in ImageDescription, if any."""
    if not isinstance(description, str) or not description.lstrip().startswith("{"):
        return None
    try:
        data = json.loads(description)
        heading = float(data["MAPCompassHeading"]["TrueHeading"])
    except (ValueError, KeyError, TypeError, OverflowError, RecursionError):
        # OverflowError: a 400-digit number; RecursionError: JSON nested thousands deep.
        return None
    return heading % 360.0 if math.isfinite(heading) and 0 <= heading <= 360 else None


_DATE = re.compile(r"^\s*(\d{4})[:\-](\d{2})[:\-](\d{2})")


def capture_year(meta: ImageMetadata) -> float | None:
    """Decimal year of capture: GPSDateStamp (UTC), else DateTimeOriginal, else DateTime."""
    for value in (
        meta.gps_ifd.get(GPS_DATE),
        meta.exif_ifd.get(TAG_DATETIME_ORIGINAL),
        meta.ifd0.get(TAG_DATETIME),
    ):
        match = _DATE.match(_clean_ascii(value)) if isinstance(value, str) else None
        if not match:
            continue
        year, month, day = (int(g) for g in match.groups())
        if 1990 <= year <= 2100 and 1 <= month <= 12 and 1 <= day <= 31:
            return year + ((month - 1) * 30.4 + (day - 1)) / 365.25
    return None


@functools.lru_cache(maxsize=8)
def _geomag_model(base_year: int) -> Any:
    from pygeomag import GeoMag

    return GeoMag(base_year=base_year)


def magnetic_declination(lat: float, lon: float, year: float) -> tuple[float, str] | None:
    """World Magnetic Model declination (degrees, east positive) and the model's name.

    None when pygeomag is not installed. Years outside 2010..2030 use the nearest model,
    extrapolated (the name says so).
    """
    try:
        import pygeomag  # noqa: F401
    except ImportError:
        return None
    base_year = min(max(int(year), 2010), 2029)
    model = _geomag_model(base_year)
    start, end = model.life_span
    # The model's spherical harmonics divide by cos(latitude): keep off the exact poles.
    glat = min(max(lat, -89.999), 89.999)
    result = model.calculate(
        glat=glat, glon=lon, alt=0.0, time=year, allow_date_outside_lifespan=True
    )
    name = f"WMM{int(start)}"
    if not start <= year <= end:
        name += f" extrapolated to {year:.0f}"
    return float(result.d), name


@dataclass
class _Heading:
    degrees: float
    ref: str
    note: str | None = None


def _choose_heading(meta: ImageMetadata, panorama: bool) -> _Heading | None:
    """The best heading the metadata offers (see the module docstring for the order)."""
    path, gps, xmp = meta.path, meta.gps_ifd, meta.xmp
    pano_heading = xmp.pose_heading_deg if xmp and panorama else None
    if pano_heading is not None and pano_heading != 0.0:
        return _Heading(pano_heading % 360.0, "true")
    if GPS_DIRECTION in gps:
        degrees = _direction(gps[GPS_DIRECTION], "GPSImgDirection", path)
        ref = _heading_ref(gps.get(GPS_DIRECTION_REF))
        note = None
        if ref == "unknown":
            note = "GPSImgDirection has no T/M reference: taken as is, heading_ref 'unknown'"
        return _Heading(degrees, ref, note)
    if xmp and xmp.img_direction_deg is not None:
        if not 0.0 <= xmp.img_direction_deg <= 360.0:
            raise DataError(
                f"malformed gps: XMP exif:GPSImgDirection {xmp.img_direction_deg:g} is outside "
                "0..360 degrees",
                path,
                "malformed gps",
            )
        ref = _heading_ref(xmp.img_direction_ref)
        return _Heading(xmp.img_direction_deg % 360.0, ref, "heading from XMP exif:GPSImgDirection")
    mapillary = mapillary_true_heading(meta.ifd0.get(TAG_IMAGE_DESCRIPTION))
    if mapillary is not None:
        return _Heading(
            mapillary, "true", "heading from Mapillary JSON (MAPCompassHeading.TrueHeading)"
        )
    if pano_heading == 0.0:
        return _Heading(
            0.0,
            "unknown",
            "GPano:PoseHeadingDegrees is exactly 0, which 360 cameras without a compass "
            "(e.g. GoPro Max) write: kept, heading_ref 'unknown'",
        )
    if GPS_TRACK in gps:
        degrees = _direction(gps[GPS_TRACK], "GPSTrack", path)
        return _Heading(
            degrees,
            "track",
            "no camera heading: GPSTrack (course over ground) used, heading_ref 'track'",
        )
    return None


def _to_true_north(heading: _Heading, lat: float, lon: float, meta: ImageMetadata) -> PoseNote:
    """Turn a magnetic heading to true north in place when the WMM is at hand."""
    year = capture_year(meta)
    dated = year is not None
    declination = magnetic_declination(lat, lon, year if dated else 2025.0)
    if declination is None:
        return PoseNote(
            "heading is magnetic (GPSImgDirectionRef M) and pygeomag is not installed: "
            "kept magnetic, heading_ref 'magnetic'"
        )
    degrees, model = declination
    heading.degrees = (heading.degrees + degrees) % 360.0
    heading.ref = "true"
    when = "at the capture date" if dated else "at 2025.0 (no capture date in the file)"
    return PoseNote(
        f"heading is magnetic (GPSImgDirectionRef M): turned to true north with the World "
        f"Magnetic Model ({model}) {when}; declination (deg, east +)",
        degrees,
    )


def _camera_from_metadata(meta: ImageMetadata, notes: list[PoseNote]) -> dict[str, Any]:
    """Equirectangular for GPano equirectangular photos, else a pinhole from the 35 mm focal."""
    xmp = meta.xmp
    if xmp is not None and xmp.is_equirectangular:
        if xmp.is_cropped:
            raise DataError(
                "unsupported camera: a partial panorama (GPano cropped area "
                f"{xmp.cropped_width}x{xmp.cropped_height} at {xmp.cropped_left},"
                f"{xmp.cropped_top} of {xmp.full_width}x{xmp.full_height}); only full "
                "360x180 panoramas are supported",
                meta.path,
                "unsupported camera",
            )
        if (xmp.full_width, xmp.full_height) not in ((None, None), (meta.width, meta.height)):
            notes.append(
                PoseNote(
                    "GPano panorama size differs from the file's pixels (resized copy): "
                    "angles use the file's own size"
                )
            )
        return Equirectangular(meta.width, meta.height).to_dict()
    focal_35mm = meta.exif_ifd.get(TAG_FOCAL_35MM)
    if isinstance(focal_35mm, int) and focal_35mm > 0:
        return Pinhole.from_focal_35mm(meta.width, meta.height, float(focal_35mm)).to_dict()
    notes.append(
        PoseNote(
            f"no FocalLengthIn35mmFilm: pinhole with a default {DEFAULT_HFOV_DEG:g} degree "
            "horizontal field of view"
        )
    )
    return Pinhole(meta.width, meta.height, DEFAULT_HFOV_DEG).to_dict()


def camera_for_image(meta: ImageMetadata, notes: list[PoseNote]) -> dict[str, Any]:
    """The camera model of one image (a to_dict()), noting EXIF rotation where present."""
    camera = _camera_from_metadata(meta, notes)
    orientation = meta.ifd0.get(TAG_ORIENTATION)
    if isinstance(orientation, int) and orientation not in (0, 1):
        notes.append(
            PoseNote(
                f"EXIF Orientation {orientation} (rotated or mirrored display): the camera "
                "describes the stored pixel grid, before any rotation"
            )
        )
    return camera


def _position(meta: ImageMetadata) -> tuple[float, float, str] | None:
    """(lat, lon, source) from the EXIF GPS IFD, else from XMP exif:GPS*; None if neither."""
    gps, path = meta.gps_ifd, meta.path
    if GPS_LAT in gps or GPS_LON in gps:
        # Judge whichever coordinate is present first, so the message names the real fault.
        lat = lon = None
        if GPS_LAT in gps:
            lat = gps_coordinate(gps[GPS_LAT], gps.get(GPS_LAT_REF), "lat", path)
        if GPS_LON in gps:
            lon = gps_coordinate(gps[GPS_LON], gps.get(GPS_LON_REF), "lon", path)
        if lat is None or lon is None:
            missing = "GPSLongitude" if lon is None else "GPSLatitude"
            raise DataError(f"malformed gps: {missing} is missing", path, "malformed gps")
        return lat, lon, "exif"
    if meta.xmp is not None and meta.xmp.lat is not None and meta.xmp.lon is not None:
        return meta.xmp.lat, meta.xmp.lon, "xmp"
    return None


def _no_pose_error(meta: ImageMetadata) -> DataError:
    where = "no EXIF block" if not (meta.ifd0 or meta.gps_ifd) else "no GPS position in EXIF"
    return DataError(
        f"no pose: {where} and no XMP GPS; give its position and heading in a sidecar CSV "
        "(image,lat,lon,heading)",
        meta.path,
        "no pose",
    )


def read_image_pose_notes(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS
                          ) -> tuple[CameraRecord, list[PoseNote]]:
    """read_image_pose, also returning remarks on how the pose was read."""
    path = Path(path)
    meta = read_image_metadata(path, max_pixels)
    if meta.exif_error is not None:
        raise meta.exif_error
    check_gps_types(meta.gps_ifd, path)
    if isinstance(meta.xmp_error, XmpGpsError):
        raise DataError(f"malformed gps: {meta.xmp_error}", path, "malformed gps")
    notes: list[PoseNote] = []
    if meta.xmp_error is not None:
        notes.append(PoseNote(f"XMP packet ignored: {meta.xmp_error}"))
    position = _position(meta)
    if position is None:
        raise _no_pose_error(meta)
    lat, lon, source = position
    if lat == 0.0 and lon == 0.0:
        raise DataError(
            "no pose: GPS position is exactly 0,0, which cameras write without a fix",
            path,
            "no pose",
        )
    camera = camera_for_image(meta, notes)
    heading = _choose_heading(meta, camera["kind"] == "equirectangular")
    if heading is None:
        heading = _Heading(
            math.nan,
            "unknown",
            "GPS position but no heading (no GPSImgDirection, GPano pose or GPSTrack): "
            "heading NaN, heading_ref 'unknown'",
        )
    if heading.note:
        notes.append(PoseNote(heading.note))
    if heading.ref == "magnetic":
        notes.append(_to_true_north(heading, lat, lon, meta))
    record = CameraRecord(
        image_id=path.stem,
        image_path=str(path),
        lat=lat,
        lon=lon,
        heading_deg=heading.degrees,
        camera=camera,
        heading_ref=heading.ref,
        source=source,
    )
    return record, notes


def read_image_pose(path: Path, max_pixels: int | None = DEFAULT_MAX_PIXELS) -> CameraRecord:
    """The pose of one photo from its own metadata (EXIF GPS, XMP GPano / GPS, Mapillary JSON).

    Returns a CameraRecord: lat, lon in degrees; heading_deg clockwise from true north (NaN
    when the file has none); heading_ref 'true', 'magnetic', 'track' or 'unknown'; camera an
    Equirectangular or Pinhole to_dict() in the file's stored pixels; source 'exif' or 'xmp'
    (where the position came from). Raises DataError with reason 'not an image',
    'corrupt exif', 'corrupt metadata', 'image too large', 'malformed gps', 'no pose' or
    'unsupported camera'.
    """
    return read_image_pose_notes(path, max_pixels)[0]
