"""A map file -> the data of its HTML page: objects, cameras, rays and image crops.

``view_map(map_path, out, options)`` is the one entry point (``geograph view``). It reads
the layers ``geograph map`` writes (a .gpkg, or a single-layer file with its
``<stem>.<layer><suffix>`` siblings from ``--all-layers``), crops each object's
detections from their photos (``detections.image_path``, found where the map says, beside
the map, or in ``options.images``) into small JPEG thumbnails, and writes the page with
export.html. Photos that cannot be found or read are counted, not fatal: the page then
shows those objects without crops.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.errors import DataError

LAYERS = ("objects", "detections", "cameras", "rays")
# Provenance rows shown on the page (all of them are in the map's meta table).
SHOWN_META = ("created", "created_by", "model", "model_sha256")


@dataclass(frozen=True)
class ViewOptions:
    """tiles: basemap URL template (None: no basemap, nothing loaded from the network);
    attribution: its credit line; thumbnails: crops per object (0: none), the highest
    scoring detections first, thumb_height pixels tall; images: a folder to look for
    photos the map's paths no longer reach; max_pixels: the decoder's cap."""

    tiles: str | None = None
    attribution: str | None = None
    thumbnails: int = 3
    thumb_height: int = 96
    images: Path | None = None
    max_pixels: int = DEFAULT_MAX_PIXELS


@dataclass
class ViewResult:
    """What the page holds; missing: photos not found or unreadable (path -> reason)."""

    path: Path
    objects: int
    cameras: int
    rays: int
    thumbnails: int
    missing: dict[str, str] = field(default_factory=dict)


def _sibling(map_path: Path, layer: str) -> Path:
    stem = map_path.stem
    if stem.endswith(".objects"):  # trees.objects.geojson from --all-layers
        stem = stem[: -len(".objects")]
    return map_path.with_name(f"{stem}.{layer}{map_path.suffix}")


def read_map_layers(map_path: Path) -> tuple[dict[str, Any], dict[str, str]]:
    """The map's layers that exist (name -> GeoDataFrame in EPSG:4326) and its meta rows.

    DataError naming the file when it has no objects layer or cannot be read.
    """
    import pyogrio

    from geograph_cli.export.vector import MULTI_LAYER, check_suffix, read_layer

    suffix = check_suffix(map_path, "MAP")
    if not map_path.is_file():
        raise DataError("map file not found", path=map_path)
    layers: dict[str, Any] = {}
    meta: dict[str, str] = {}
    if suffix in MULTI_LAYER:
        try:
            names = {str(n) for n in pyogrio.list_layers(map_path)[:, 0]}
        except Exception as exc:  # pyogrio raises several types for a file that is not one
            raise DataError(f"not a readable map ({exc.__class__.__name__})",
                            path=map_path) from exc
        if "objects" not in names:
            raise DataError(f"no 'objects' layer (layers: {', '.join(sorted(names))})",
                            path=map_path)
        for name in LAYERS:
            if name in names:
                layers[name] = read_layer(map_path, name)
        if "meta" in names:
            table = pyogrio.read_dataframe(map_path, layer="meta")
            if {"key", "value"} <= set(table.columns):
                meta = {str(k): str(v) for k, v in zip(table["key"], table["value"],
                                                       strict=True)}
    else:
        layers["objects"] = read_layer(map_path)
        for name in LAYERS[1:]:
            if _sibling(map_path, name).is_file():
                layers[name] = read_layer(_sibling(map_path, name))
    for name, frame in layers.items():
        if len(frame) and frame.crs is not None and frame.crs.to_epsg() != 4326:
            layers[name] = frame.to_crs("EPSG:4326")
    if "score" not in layers["objects"].columns:
        raise DataError("the objects layer has no 'score' column", path=map_path)
    return layers, meta


def _plain(value: Any) -> Any:
    """A JSON-safe scalar: numpy types as Python ones, NaN and infinity as None."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value if isinstance(value, (int, float, str, bool)) or value is None else str(value)


def find_photo(image_path: str | None, image_id: str | None, map_dir: Path,
               images: Path | None) -> Path | None:
    """The photo of a detection: its recorded path, that path beside the map, or by name
    (or id) in the images folder; None when none exists."""
    candidates: list[Path] = []
    if image_path:
        recorded = Path(image_path)
        candidates += [recorded] if recorded.is_absolute() else [map_dir / recorded]
        if images is not None:
            candidates.append(images / recorded.name)
    if images is not None and image_id:
        candidates += [images / image_id, images / f"{image_id}.jpg", images / f"{image_id}.png"]
    return next((p for p in candidates if p.is_file()), None)


def crop_thumbnail(rgb: np.ndarray, box: np.ndarray, height: int, quality: int = 80
                   ) -> tuple[str, int]:
    """A box (x0, y0, x1, y1 image pixels) of an (H, W, 3) RGB image, padded by 15 %,
    scaled to height pixels (width capped at 3 x height): (base64 JPEG, width pixels)."""
    import cv2

    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    pad_x, pad_y = 0.15 * max(x1 - x0, 1.0), 0.15 * max(y1 - y0, 1.0)
    left, right = int(max(0, math.floor(x0 - pad_x))), int(min(w, math.ceil(x1 + pad_x)))
    top, bottom = int(max(0, math.floor(y0 - pad_y))), int(min(h, math.ceil(y1 + pad_y)))
    crop = rgb[top:max(bottom, top + 1), left:max(right, left + 1)]
    scale = height / crop.shape[0]
    width = int(min(3 * height, max(1, round(crop.shape[1] * scale))))
    small = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise DataError("could not encode a thumbnail")
    return base64.b64encode(data.tobytes()).decode("ascii"), width


def object_thumbnails(detections: Any, map_dir: Path, options: ViewOptions,
                      missing: dict[str, str]) -> dict[int, list[dict[str, str]]]:
    """object id -> [{image, jpeg (base64), width, height (px)}] of its best-scoring
    detections; each photo
    is decoded once. missing collects the photos not found or unreadable."""
    from geograph_cli.data.images import read_image_rgb

    if options.thumbnails <= 0 or detections is None or len(detections) == 0:
        return {}
    dets = detections[detections["object_id"] >= 0]
    dets = dets.sort_values(["object_id", "score"], ascending=[True, False], kind="stable")
    chosen = dets.groupby("object_id", sort=False).head(options.thumbnails)
    has_path = "image_path" in chosen.columns
    wanted: dict[Path, list[tuple[int, str, np.ndarray]]] = {}
    for row in chosen.itertuples(index=False):
        recorded = getattr(row, "image_path", None) if has_path else None
        recorded = recorded if isinstance(recorded, str) else None
        photo = find_photo(recorded, str(row.image), map_dir, options.images)
        if photo is None:
            missing.setdefault(recorded or str(row.image), "not found")
            continue
        box = np.array([row.xmin, row.ymin, row.xmax, row.ymax], dtype=float)
        wanted.setdefault(photo, []).append((int(row.object_id), str(row.image), box))
    thumbs: dict[int, list[dict[str, str]]] = {}
    for photo, items in wanted.items():
        try:
            rgb = read_image_rgb(photo, options.max_pixels)
        except DataError as exc:
            missing[str(photo)] = exc.reason
            continue
        for object_id, image, box in items:
            jpeg, width = crop_thumbnail(rgb, box, options.thumb_height)
            # The size goes with it: the popup is laid out before the image decodes.
            thumbs.setdefault(object_id, []).append(
                {"image": image, "jpeg": jpeg, "width": width,
                 "height": options.thumb_height})
    return thumbs


def page_data(layers: dict[str, Any], meta: dict[str, str], title: str,
              thumbs: dict[int, list[dict[str, str]]]) -> Any:
    """export.html.PageData from the map's layers (EPSG:4326)."""
    from geograph_cli.export.html import PageData

    rays: dict[int, list[list[float]]] = {}
    if "rays" in layers:
        for oid, line in zip(layers["rays"]["object_id"], layers["rays"].geometry, strict=True):
            if line is not None and not line.is_empty:
                x, y = line.coords[0]
                rays.setdefault(int(oid), []).append([float(y), float(x)])
    objects = []
    frame = layers["objects"]
    columns = [c for c in frame.columns if c != frame.geometry.name]
    for i, (point, row) in enumerate(zip(frame.geometry, frame[columns].itertuples(index=False),
                                         strict=True)):
        if point is None or point.is_empty:
            continue
        values = dict(zip(columns, (_plain(v) for v in row), strict=True))
        oid = int(values["id"]) if values.get("id") is not None else i
        score = values.get("score")
        objects.append({
            "id": oid, "class": str(values.get("class", "object")),
            "score": float(score) if score is not None else 0.0,
            "lat": float(point.y), "lon": float(point.x),
            "attributes": {k: v for k, v in values.items() if k not in ("id", "class")},
            "rays": rays.get(oid, []), "thumbs": thumbs.get(oid, []),
        })
    cameras = []
    if "cameras" in layers:
        cams = layers["cameras"]
        headings = cams["heading"] if "heading" in cams.columns else [None] * len(cams)
        names = cams["image"] if "image" in cams.columns else [""] * len(cams)
        for point, image, heading in zip(cams.geometry, names, headings, strict=True):
            if point is not None and not point.is_empty:
                cameras.append({"image": str(image), "heading": _plain(heading),
                                "lat": float(point.y), "lon": float(point.x)})
    shown = {k: (Path(meta[k]).name if k == "model" else
                 meta[k][:12] if k == "model_sha256" else meta[k])
             for k in SHOWN_META if k in meta}
    return PageData(title, objects, cameras, shown)


def view_map(map_path: Path, out: Path, options: ViewOptions | None = None,
             issue: Callable[[str], None] | None = None) -> ViewResult:
    """Write the HTML page of a map file (see the module notes) and say what it holds.

    DataError for a map that cannot be read; RunError when the page cannot be written;
    issue(message) is told about photos that could not be used.
    """
    from geograph_cli.export.html import check_tiles, write_map_page

    options = options or ViewOptions()
    issue = issue or (lambda message: None)
    check_tiles(options.tiles)
    map_path = Path(map_path)
    layers, meta = read_map_layers(map_path)
    missing: dict[str, str] = {}
    thumbs = object_thumbnails(layers.get("detections"), map_path.parent, options, missing)
    for photo, reason in list(missing.items())[:5]:
        issue(f"{photo}: {reason}: its objects are shown without crops")
    if len(missing) > 5:
        issue(f"{len(missing) - 5} more photo(s) could not be used (see --images)")
    data = page_data(layers, meta, f"GeoGraph map {map_path.name}", thumbs)
    written = write_map_page(out, data, options.tiles, options.attribution)
    return ViewResult(written, len(data.objects), len(data.cameras),
                      sum(len(o["rays"]) for o in data.objects),
                      sum(len(o["thumbs"]) for o in data.objects), missing)
