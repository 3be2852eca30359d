"""XMP packets: Google Photo Sphere (GPano) tags and Adobe-style XMP GPS.

360° cameras (Ricoh THETA, GoPro Max, Samsung Gear 360, Insta360) mark their equirectangular
photos with GPano tags, and photo editors (Lightroom, GIMP, exiv2) copy the EXIF GPS block into
XMP as text: latitude "34,8.123N" (degrees, decimal minutes, hemisphere) or "34,8,7.4N", and
directions as rationals "1763/10". The packet is parsed with the standard library's
xml.etree; a packet with a DOCTYPE is refused because XMP never needs one and entity
definitions are the usual way to attack XML parsers.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

GPANO_NS = "http://ns.google.com/photos/1.0/panorama/"
EXIF_NS = "http://ns.adobe.com/exif/1.0/"
RDF_NS = "http://www.w3.org/1999/02/22-rdf-syntax-ns#"


class XmpError(ValueError):
    """An XMP packet or one of its values that cannot be used (the message says which)."""


class XmpGpsError(XmpError):
    """An XMP exif:GPS* position or direction that is present but malformed."""


@dataclass
class XmpPose:
    """What an XMP packet says about the camera; None where the packet is silent.

    lat, lon: degrees (S and W negative); headings: degrees clockwise from north;
    pano sizes: pixels of the full panorama and of the part the file holds.
    """

    projection: str | None = None
    pose_heading_deg: float | None = None
    full_width: int | None = None
    full_height: int | None = None
    cropped_width: int | None = None
    cropped_height: int | None = None
    cropped_left: int | None = None
    cropped_top: int | None = None
    lat: float | None = None
    lon: float | None = None
    img_direction_deg: float | None = None
    img_direction_ref: str | None = None

    @property
    def is_equirectangular(self) -> bool:
        return (self.projection or "").strip().lower() == "equirectangular"

    @property
    def is_cropped(self) -> bool:
        """True when the file holds only part of the full 360 x 180 degree panorama."""
        if self.full_width is None or self.full_height is None:
            return False
        width = self.cropped_width if self.cropped_width is not None else self.full_width
        height = self.cropped_height if self.cropped_height is not None else self.full_height
        return (
            width != self.full_width
            or height != self.full_height
            or (self.cropped_left or 0) != 0
            or (self.cropped_top or 0) != 0
        )


def _packet_xml(packet: bytes | str) -> bytes:
    """The x:xmpmeta (or rdf:RDF) element of a packet, without xpacket wrapper or padding."""
    data = packet.encode("utf-8") if isinstance(packet, str) else bytes(packet)
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise XmpError("XMP packet declares a DOCTYPE or entities, which XMP never uses")
    for start_tag, end_tag in ((b"<x:xmpmeta", b"</x:xmpmeta>"), (b"<rdf:RDF", b"</rdf:RDF>")):
        start = data.find(start_tag)
        end = data.rfind(end_tag)
        if start >= 0 and end > start:
            return data[start : end + len(end_tag)]
    raise XmpError("XMP packet has no x:xmpmeta or rdf:RDF element")


def xmp_properties(packet: bytes | str, namespace: str) -> dict[str, str]:
    """Simple properties of one namespace: local name -> text.

    XMP writes a simple property either as an attribute of rdf:Description or as a child
    element with text; both forms are read. Structured values (rdf:Seq, nested resources)
    are skipped: none of the tags read here use them.
    """
    try:
        root = ET.fromstring(_packet_xml(packet))
    except (ET.ParseError, LookupError, ValueError, RecursionError) as exc:
        raise XmpError(f"XMP packet is not well-formed XML ({exc})") from exc
    prefix = "{" + namespace + "}"
    found: dict[str, str] = {}
    for description in root.iter("{" + RDF_NS + "}Description"):
        for key, value in description.attrib.items():
            if key.startswith(prefix):
                found.setdefault(key[len(prefix) :], value.strip())
        for child in description:
            if child.tag.startswith(prefix) and len(child) == 0 and child.text:
                found.setdefault(child.tag[len(prefix) :], child.text.strip())
    return found


def parse_xmp_number(text: str) -> float:
    """An XMP real or rational ("176.3", "1763/10") -> float; XmpError when unusable."""
    value = text.strip()
    try:
        if "/" in value:
            numerator, denominator = value.split("/", 1)
            if float(denominator) == 0.0:
                raise XmpError(f"rational {text!r} has a zero denominator")
            number = float(numerator) / float(denominator)
        else:
            number = float(value)
    except ValueError as exc:
        raise XmpError(f"{text!r} is not a number") from exc
    if not math.isfinite(number):
        raise XmpError(f"{text!r} is not a finite number")
    return number


def parse_xmp_coordinate(text: str, axis: str) -> float:
    """Adobe XMP GPS coordinate "DDD,MM.mmmmK" or "DDD,MM,SSK" -> signed degrees.

    axis: "lat" (K in N/S, |value| <= 90) or "lon" (K in E/W, |value| <= 180).
    """
    value = text.strip().upper()
    hemispheres = "NS" if axis == "lat" else "EW"
    if not value or value[-1] not in hemispheres:
        raise XmpError(f"{text!r} does not end in {' or '.join(hemispheres)}")
    parts = value[:-1].split(",")
    if len(parts) not in (2, 3):
        raise XmpError(f"{text!r} is not 'degrees,minutes[,seconds]{hemispheres[0]}'")
    try:
        numbers = [float(p) for p in parts]
    except ValueError as exc:
        raise XmpError(f"{text!r} has a part that is not a number") from exc
    degrees, minutes = numbers[0], numbers[1]
    seconds = numbers[2] if len(numbers) == 3 else 0.0
    if not all(math.isfinite(n) and n >= 0 for n in numbers) or minutes >= 60 or seconds >= 60:
        raise XmpError(f"{text!r} has negative or out-of-range minutes or seconds")
    magnitude = degrees + minutes / 60.0 + seconds / 3600.0
    limit = 90.0 if axis == "lat" else 180.0
    if magnitude > limit:
        raise XmpError(f"{text!r} is beyond {limit:g} degrees")
    return -magnitude if value[-1] in "SW" else magnitude


def _optional_int(props: dict[str, str], name: str) -> int | None:
    if name not in props:
        return None
    try:
        return int(round(parse_xmp_number(props[name])))
    except XmpError as exc:
        raise XmpError(f"GPano:{name} {exc}") from exc


def parse_xmp_pose(packet: bytes | str) -> XmpPose:
    """Read GPano projection, pose heading and sizes and XMP exif:GPS* from one packet.

    Raises XmpError (message names the tag) for a packet that does not parse or a tag
    whose value is not a number or coordinate.
    """
    gpano = xmp_properties(packet, GPANO_NS)
    exif = xmp_properties(packet, EXIF_NS)
    pose = XmpPose(projection=gpano.get("ProjectionType"))
    if "PoseHeadingDegrees" in gpano:
        try:
            pose.pose_heading_deg = parse_xmp_number(gpano["PoseHeadingDegrees"])
        except XmpError as exc:
            raise XmpError(f"GPano:PoseHeadingDegrees {exc}") from exc
    pose.full_width = _optional_int(gpano, "FullPanoWidthPixels")
    pose.full_height = _optional_int(gpano, "FullPanoHeightPixels")
    pose.cropped_width = _optional_int(gpano, "CroppedAreaImageWidthPixels")
    pose.cropped_height = _optional_int(gpano, "CroppedAreaImageHeightPixels")
    pose.cropped_left = _optional_int(gpano, "CroppedAreaLeftPixels")
    pose.cropped_top = _optional_int(gpano, "CroppedAreaTopPixels")
    has_lat, has_lon = "GPSLatitude" in exif, "GPSLongitude" in exif
    if has_lat != has_lon:
        missing = "GPSLongitude" if has_lat else "GPSLatitude"
        raise XmpGpsError(f"XMP has one GPS coordinate but no exif:{missing}")
    if has_lat:
        try:
            pose.lat = parse_xmp_coordinate(exif["GPSLatitude"], "lat")
            pose.lon = parse_xmp_coordinate(exif["GPSLongitude"], "lon")
        except XmpError as exc:
            raise XmpGpsError(f"exif:GPSLatitude/GPSLongitude: {exc}") from exc
    if "GPSImgDirection" in exif:
        try:
            pose.img_direction_deg = parse_xmp_number(exif["GPSImgDirection"])
        except XmpError as exc:
            raise XmpGpsError(f"exif:GPSImgDirection {exc}") from exc
        pose.img_direction_ref = exif.get("GPSImgDirectionRef", "").strip().upper() or None
    return pose
