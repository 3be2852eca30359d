"""Build the labelled real set's COCO-with-poses files from its label CSVs.

    python tools/build_real_set.py            # writes datasets/real/annotations/*.json

Inputs, all under datasets/real/:
- ``labels/*.csv``: one row per box, header ``image,class,xmin,ymin,xmax,ymax,difficult``
  (``image`` relative to ``images/``; pixels of the original image);
- ``sources/<source>.csv``: one row per image with its pose and place, header
  ``image,lat,lon,heading_deg,hfov_deg,camera_height_m,scene,place`` (``hfov_deg`` empty
  for an equirectangular panorama);
- ``splits.csv``: ``place,split``: whole places go to one split, so no object and no
  stretch of road is seen from two splits.

Output: ``annotations/instances_{train,val,test}.json`` that ``geograph prepare
datasets/real`` reads (format ``coco``). Every image of a source is written, labelled or
not; an image with no box is a labelled image with no object (every source CSV lists only
images that were labelled). Each image entry also carries its ``place`` for
``benchmarks/real_photos.py --leave-one-out``.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1] / "datasets" / "real"
CLASSES = ("tree", "sign", "pole")
NO_INSTANCE = 99  # the COCO-with-poses "no instance id" marker


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def load_boxes(root: Path) -> dict[str, list[dict[str, str]]]:
    """Label rows by image, every box checked against its image's size."""
    boxes: dict[str, list[dict[str, str]]] = defaultdict(list)
    for path in sorted((root / "labels").glob("*.csv")):
        for line, row in enumerate(read_csv(path), start=2):
            where = f"{path.name}:{line}"
            if row["class"] not in CLASSES:
                raise SystemExit(f"{where}: class {row['class']!r} is not one of {CLASSES}")
            x0, y0, x1, y1 = (float(row[k]) for k in ("xmin", "ymin", "xmax", "ymax"))
            with Image.open(root / "images" / row["image"]) as image:
                width, height = image.size
            if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
                raise SystemExit(f"{where}: box {x0:g},{y0:g},{x1:g},{y1:g} is not inside "
                                 f"the {width}x{height} image")
            if row["difficult"] not in ("0", "1"):
                raise SystemExit(f"{where}: difficult must be 0 or 1")
            boxes[row["image"]].append(row)
    return boxes


def build(root: Path, boxed_scenes_only: bool = False) -> dict[str, dict]:
    """One COCO-with-poses document per split (boxed_scenes_only: leave out the scenes
    none of whose images has a box yet, for a set still being labelled)."""
    split_of = {r["place"]: r["split"] for r in read_csv(root / "splits.csv")}
    boxes = load_boxes(root)
    docs: dict[str, dict] = {
        s: {"info": {"description": f"GeoGraph real street photos, {s} split"},
            "categories": [{"id": k + 1, "name": c} for k, c in enumerate(CLASSES)],
            "images": [], "annotations": [], "scenes": []}
        for s in ("train", "val", "test")}
    scenes: dict[tuple[str, str], list[int]] = defaultdict(list)
    image_id = annotation_id = 0
    listed: set[str] = set()
    boxed = {r["scene"] for source in (root / "sources").glob("*.csv")
             for r in read_csv(source) if r["image"] in boxes}
    for source in sorted((root / "sources").glob("*.csv")):
        for row in read_csv(source):
            if boxed_scenes_only and row["scene"] not in boxed:
                continue
            split = split_of[row["place"]]
            doc = docs[split]
            image_id += 1
            listed.add(row["image"])
            with Image.open(root / "images" / row["image"]) as image:
                width, height = image.size
            projection: dict = {"heading_deg": float(row["heading_deg"])}
            if row["hfov_deg"]:
                projection.update(type="perspective", hfov_deg=float(row["hfov_deg"]))
            else:
                projection.update(type="equirectangular")
            doc["images"].append({
                "id": image_id, "file_name": row["image"], "width": width, "height": height,
                "pano_lat": float(row["lat"]), "pano_lng": float(row["lon"]),
                "camera_height_m": float(row["camera_height_m"]),
                "projection": projection, "place": row["place"], "source": source.stem})
            scenes[(split, row["scene"])].append(image_id)
            for box in boxes.get(row["image"], []):
                annotation_id += 1
                x0, y0, x1, y1 = (float(box[k]) for k in ("xmin", "ymin", "xmax", "ymax"))
                doc["annotations"].append({
                    "id": annotation_id, "image_id": image_id,
                    "category_id": CLASSES.index(box["class"]) + 1,
                    "bbox": [x0, y0, x1 - x0, y1 - y0], "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": 0, "difficult": int(box["difficult"]),
                    "detection_key": NO_INSTANCE, "obj_lat": None, "obj_lng": None})
    unlisted = sorted(set(boxes) - listed)
    if unlisted:
        raise SystemExit(f"labelled image(s) with no pose in sources/: {unlisted[:3]}")
    for (split, scene), ids in sorted(scenes.items()):
        docs[split]["scenes"].append({"id": scene, "image_ids": ids, "split": split})
    return docs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--boxed-scenes-only", action="store_true",
                    help="leave out scenes with no box yet (a set still being labelled)")
    args = ap.parse_args()
    out = args.root / "annotations"
    out.mkdir(exist_ok=True)
    for split, doc in build(args.root, args.boxed_scenes_only).items():
        path = out / f"instances_{split}.json"
        path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        counts = defaultdict(int)
        for a in doc["annotations"]:
            counts[CLASSES[a["category_id"] - 1]] += 1
        print(f"{path}: {len(doc['images'])} images, "
              + ", ".join(f"{counts[c]} {c}" for c in CLASSES))


if __name__ == "__main__":
    main()
