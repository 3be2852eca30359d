"""Tiny hand-written Pasadena VOC and COCO folders for the reader and prepare tests."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

PANO_W, PANO_H = 128, 64


def write_jpeg(path: Path, width: int, height: int) -> None:
    """A small real JPEG of width x height pixels."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((height, width, 3), 90, dtype=np.uint8)
    img[: height // 2] = (200, 160, 120)
    assert cv2.imwrite(str(path), img)


@dataclass
class VocObject:
    name: str = "tree"
    box: tuple[float, float, float, float] = (10.0, 20.0, 30.0, 50.0)
    instance: str | None = "7"  # text of <ID>/<target>; None = element absent
    id_tag: str = "ID"
    location: str | None = "34.1479,-118.1446"  # None = element absent
    difficult: int = 0


@dataclass
class VocImage:
    image_id: str
    lat: float = 34.1478
    lon: float = -118.1445
    yaw: str | None = "123.5"
    size: tuple[int, int] = (PANO_H, PANO_W)  # as written in <size>: swapped by default
    real_size: tuple[int, int] = (PANO_W, PANO_H)
    objects: list[VocObject] = field(default_factory=lambda: [VocObject()])
    write_image: bool = True


def voc_xml(img: VocImage) -> str:
    """The annotation tool's XML for one image."""
    parts = ["<annotation>", f"<filename>{img.image_id}.jpg</filename>",
             f"<panocoords>{img.lat:.8f},{img.lon:.8f}</panocoords>"]
    if img.yaw is not None:
        parts.append(f"<yaw>{img.yaw}</yaw>")
    parts.append(f"<size><width>{img.size[0]}</width><height>{img.size[1]}</height>"
                 "<depth>3</depth></size>")
    for obj in img.objects:
        xmin, ymin, xmax, ymax = obj.box
        parts.append(f"<object><name>{obj.name}</name><difficult>{obj.difficult}</difficult>"
                     f"<bndbox><xmin>{xmin}</xmin><ymin>{ymin}</ymin><xmax>{xmax}</xmax>"
                     f"<ymax>{ymax}</ymax></bndbox>")
        if obj.instance is not None:
            parts.append(f"<{obj.id_tag}>{obj.instance}</{obj.id_tag}>")
        if obj.location is not None:
            parts.append(f"<location>{obj.location}</location>")
        parts.append("</object>")
    parts.append("</annotation>")
    return "\n".join(parts)


def make_voc(root: Path, images: list[VocImage], splits: dict[str, list[str]] | None = None
             ) -> Path:
    """Write a Pasadena VOC folder; splits: split name -> lines of its split file."""
    (root / "Annotations").mkdir(parents=True, exist_ok=True)
    (root / "Images").mkdir(parents=True, exist_ok=True)
    for img in images:
        (root / "Annotations" / f"{img.image_id}.xml").write_text(voc_xml(img))
        if img.write_image:
            write_jpeg(root / "Images" / f"{img.image_id}.jpg", *img.real_size)
    if splits:
        main = root / "ImageSets" / "Main"
        main.mkdir(parents=True, exist_ok=True)
        for name, lines in splits.items():
            (main / f"{name}.txt").write_text("\n".join(lines) + "\n")
    return root


def coco_doc(n_images: int = 2, width: int = 160, height: int = 90) -> dict[str, Any]:
    """A COCO-with-poses document of n perspective images, one sign each."""
    images, annotations = [], []
    for i in range(1, n_images + 1):
        images.append({"id": i, "file_name": f"f{i:06d}.jpg", "width": width, "height": height,
                       "pano_lat": 51.5 + i * 1e-5, "pano_lng": -0.14,
                       "projection": {"type": "perspective", "heading_deg": 80.0 + i,
                                      "hfov_deg": 90.0},
                       "split": "train", "scene_id": 3})
        annotations.append({"id": i, "image_id": i, "bbox": [10.0, 20.0, 15.0, 25.0],
                            "category_id": 1, "detection_key": 17, "obj_lat": 51.5003,
                            "obj_lng": -0.1399, "area": 375.0, "iscrowd": 0})
    return {"images": images, "annotations": annotations,
            "categories": [{"id": 1, "name": "sign"}],
            "scenes": [{"id": 3, "image_ids": list(range(1, n_images + 1)), "split": "train"}]}


def make_coco(root: Path, doc: dict[str, Any], write_images: bool = True) -> Path:
    """Write annotations/instances.json and the images it lists."""
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "annotations" / "instances.json").write_text(json.dumps(doc))
    if write_images:
        for image in doc["images"]:
            write_jpeg(root / "images" / image["file_name"], int(image["width"]),
                       int(image["height"]))
    return root
