"""Writers for what `geograph synth` produces (docs/synth.md lists it).

Panoramas: Pasadena VOC layout, one XML per image (with the real annotation tool's quirk
of swapped width/height in <size>), split files whose every 4 lines are a scene.
Dashcam: one COCO-style instances.json. Both: truth CSVs and synth.json.
"""

from __future__ import annotations

import csv
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geograph_cli.files import spreadsheet_text
from geograph_cli.synth.city import RESERVED_NO_INSTANCE_KEY


@dataclass(frozen=True)
class BoxRecord:
    """One annotation as written: xyxy pixels; instance_id None for distractors."""

    class_name: str
    box: tuple[float, float, float, float]
    difficult: bool
    instance_id: int | None
    lat: float | None
    lon: float | None


def _num(v: float) -> str:
    """Box coordinates: integers when whole (they are pixel edges), else 2 decimals."""
    return str(int(v)) if float(v).is_integer() else f"{v:.2f}"


def voc_xml(image_id: str, width: int, height: int, lat: float, lon: float, heading_deg: float,
            boxes: list[BoxRecord]) -> bytes:
    """The Pasadena-style XML of one panorama: (noisy) camera pose and its boxes."""
    root = ET.Element("annotation")
    ET.SubElement(root, "filename").text = f"{image_id}.jpg"
    ET.SubElement(root, "panocoords").text = f"{lat:.8f},{lon:.8f}"
    ET.SubElement(root, "yaw").text = f"{heading_deg:.3f}"
    size = ET.SubElement(root, "size")
    # the real annotation tool writes width and height swapped; reproduce it
    ET.SubElement(size, "width").text = str(height)
    ET.SubElement(size, "height").text = str(width)
    ET.SubElement(size, "depth").text = "3"
    for b in boxes:
        obj = ET.SubElement(root, "object")
        ET.SubElement(obj, "name").text = b.class_name
        ET.SubElement(obj, "difficult").text = "1" if b.difficult else "0"
        bnd = ET.SubElement(obj, "bndbox")
        for key, v in zip(("xmin", "ymin", "xmax", "ymax"), b.box, strict=True):
            ET.SubElement(bnd, key).text = _num(v)
        if b.instance_id is not None:
            ET.SubElement(obj, "ID").text = str(b.instance_id)
        loc = "None" if b.lat is None or b.lon is None else f"{b.lat:.8f},{b.lon:.8f}"
        ET.SubElement(obj, "location").text = loc
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="utf-8", xml_declaration=False) + b"\n"


def write_split_files(folder: Path, splits: dict[str, list[str]]) -> None:
    """ImageSets/Main/{train,val,test}.txt: one image id per line, scenes = 4 lines."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("train", "val", "test"):
        ids = splits.get(name, [])
        (folder / f"{name}.txt").write_text("".join(f"{i}\n" for i in ids), encoding="utf-8")


def coco_annotation(ann_id: int, image_id: int, box: BoxRecord, category_id: int
                    ) -> dict[str, Any]:
    """A COCO annotation; bbox xywh pixels; detection_key 99 when there is no instance."""
    x0, y0, x1, y1 = box.box
    w, h = x1 - x0, y1 - y0
    return {"id": ann_id, "image_id": image_id, "bbox": [x0, y0, w, h],
            "category_id": category_id,
            "detection_key": RESERVED_NO_INSTANCE_KEY if box.instance_id is None
            else box.instance_id,
            "obj_lat": box.lat, "obj_lng": box.lon, "area": w * h, "iscrowd": 0}


def write_json(path: Path, data: Any) -> None:
    """Deterministic JSON (sorted nothing, fixed separators, trailing newline)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    """A CSV with a header; floats written with enough digits for lat/lon (8 decimals);
    text that a spreadsheet would run as a formula quoted (files.spreadsheet_text)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow([spreadsheet_text(h) for h in header])
        for row in rows:
            writer.writerow([f"{v:.8f}" if isinstance(v, float) and math.isfinite(v)
                             else spreadsheet_text(v) for v in row])
