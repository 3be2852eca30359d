"""A map file -> the data of its HTML page: objects, cameras, rays and image crops.

``view_map(map_path, out, options)`` is the one entry point (``geograph view``). It reads
the layers ``geograph map`` writes (a .gpkg, or a single-layer file with its
``<stem>.<layer><suffix>`` siblings from ``--all-layers``), crops each object's
detections from their photos (``detections.image_path``, found where the map says, beside
the map, or in ``options.images``) into small JPEG thumbnails, and writes the page with
export.html. Photos that cannot be found or read are counted, not fatal: the page then
shows those objects without crops.

A map file may come from anywhere, so every row is checked before it reaches the page:
rows with a position that is not a finite latitude/longitude, a geometry of the wrong kind,
a score or id that is not a number, or a box that is not finite or lies outside its photo
are left out and counted by layer and reason (``ViewResult.skipped``, one warning a
layer); a map whose object rows are all unusable is refused. In ``--images`` a photo is
matched on the longest part of its recorded path (or image id) that the folder holds, so
``a/img0.jpg`` and ``b/img0.jpg`` stay apart; a name two photos would share is refused.
"""

from __future__ import annotations

import base64
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from geograph_cli.data.imageinfo import DEFAULT_MAX_PIXELS
from geograph_cli.errors import DataError
from geograph_cli.files import printable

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
    """What the page holds; missing: photos not found or unreadable (path -> reason);
    skipped: rows left out, layer -> reason -> count."""

    path: Path
    objects: int
    cameras: int
    rays: int
    thumbnails: int
    missing: dict[str, str] = field(default_factory=dict)
    skipped: dict[str, dict[str, int]] = field(default_factory=dict)


PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


class Skips:
    """Rows left out of the page: layer -> reason -> count."""

    def __init__(self) -> None:
        self.counts: dict[str, Counter[str]] = {}

    def add(self, layer: str, reason: str, count: int = 1) -> None:
        if count:
            self.counts.setdefault(layer, Counter())[reason] += count

    def total(self, layer: str) -> int:
        return sum(self.counts.get(layer, Counter()).values())

    def describe(self, layer: str) -> str:
        """'3 row(s) left out (position is not finite: 2, score is not a number: 1)'."""
        reasons = self.counts.get(layer, Counter()).most_common()
        return (f"{self.total(layer)} row(s) left out ("
                + ", ".join(f"{reason}: {n}" for reason, n in reasons) + ")")

    def as_dict(self) -> dict[str, dict[str, int]]:
        return {layer: dict(c) for layer, c in self.counts.items()}


def _sibling(map_path: Path, layer: str) -> Path:
    stem = map_path.stem
    if stem.endswith(".objects"):  # trees.objects.geojson from --all-layers
        stem = stem[: -len(".objects")]
    return map_path.with_name(f"{stem}.{layer}{map_path.suffix}")


def _read(path: Path, layer: str | None) -> Any:
    """export.vector.read_layer, with whatever else a damaged file raises as DataError."""
    from geograph_cli.errors import GeoGraphError
    from geograph_cli.export.vector import read_layer

    try:
        # NaN coordinates are checked row by row later, not warned about by shapely here.
        with np.errstate(invalid="ignore"):
            return read_layer(path, layer)
    except GeoGraphError:
        raise
    except Exception as exc:  # pyogrio and pyproj raise many types for a damaged file
        where = f"layer {layer!r}: " if layer else ""
        raise DataError(f"{where}cannot read it as a map layer ({exc.__class__.__name__})",
                        path=path) from exc


def _geographic(frame: Any, name: str, map_path: Path) -> Any:
    """The layer in EPSG:4326 (a layer without a CRS is taken to be in it)."""
    try:
        if len(frame) and frame.crs is not None and frame.crs.to_epsg() != 4326:
            with np.errstate(invalid="ignore"):
                return frame.to_crs("EPSG:4326")
    except Exception as exc:  # pyproj's errors for a CRS it cannot convert
        raise DataError(f"the {name} layer's CRS cannot be converted to latitude/longitude "
                        f"({exc.__class__.__name__})", path=map_path) from exc
    return frame


def read_map_layers(map_path: Path, issue: Callable[[str], None] | None = None
                    ) -> tuple[dict[str, Any], dict[str, str]]:
    """The map's layers that exist (name -> GeoDataFrame in EPSG:4326) and its meta rows.

    DataError naming the file when it has no objects layer (with a geometry and, unless
    empty, a score column) or cannot be read; another layer without a geometry is left
    out, and issue(message) told so.
    """
    import geopandas as gpd
    import pyogrio

    from geograph_cli.export.vector import MULTI_LAYER, check_suffix

    issue = issue or (lambda message: None)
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
                layers[name] = _read(map_path, name)
        if "meta" in names:
            meta = _read_meta(map_path, issue)
    else:
        layers["objects"] = _read(map_path, None)
        for name in LAYERS[1:]:
            if _sibling(map_path, name).is_file():
                layers[name] = _read(_sibling(map_path, name), None)
    for name in list(layers):
        frame = layers[name]
        if not isinstance(frame, gpd.GeoDataFrame) or frame._geometry_column_name is None \
                or frame._geometry_column_name not in frame.columns:
            if name == "objects":
                raise DataError("the objects layer has no geometry", path=map_path)
            issue(f"{map_path}: the {name} layer has no geometry: left out")
            del layers[name]
            continue
        layers[name] = _geographic(frame, name, map_path)
    if len(layers["objects"]) and "score" not in layers["objects"].columns:
        raise DataError("the objects layer has no 'score' column", path=map_path)
    return layers, meta


def _read_meta(map_path: Path, issue: Callable[[str], None]) -> dict[str, str]:
    import pyogrio

    try:
        table = pyogrio.read_dataframe(map_path, layer="meta", read_geometry=False)
    except Exception as exc:  # a damaged meta table costs the provenance lines only
        issue(f"{map_path}: its meta table cannot be read ({exc.__class__.__name__}): "
              "the page shows no provenance")
        return {}
    if not {"key", "value"} <= set(table.columns):
        return {}
    return {str(k): str(v) for k, v in zip(table["key"], table["value"], strict=True)
            if _plain(k) is not None and _plain(v) is not None}


def _plain(value: Any) -> Any:
    """A JSON-safe scalar: numpy types as Python ones, NaN, infinity and missing values as
    None, anything else that is not a number, text or bool as its text."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (int, float, str, bool)):
        return value
    try:
        import pandas as pd

        if value is pd.NA or value is pd.NaT:
            return None
    except ImportError:  # pragma: no cover - pandas comes with geopandas
        pass
    return str(value)


def _number(value: Any) -> float | None:
    """A finite number from a cell (a number, or text that reads as one); None if not."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (int, float, np.integer, np.floating)):
        number = float(value)
    elif isinstance(value, str):
        try:
            number = float(value.strip())
        except ValueError:
            return None
    else:
        return None
    return number if math.isfinite(number) else None


def _integer(value: Any) -> int | None:
    """An integer from a cell (within JavaScript's exact range); None if it is not one."""
    number = _number(value)
    if number is None or number != math.floor(number) or abs(number) > 2.0 ** 53:
        return None
    return int(number)


def _lat_lon(x: float, y: float) -> tuple[float, float] | str:
    if not (math.isfinite(x) and math.isfinite(y)):
        return "position is not finite"
    if not (-90.0 <= y <= 90.0 and -180.0 <= x <= 180.0):
        return "position is not a latitude/longitude"
    return float(y), float(x)


def _point(geom: Any) -> tuple[float, float] | str:
    """(lat, lon) of a point geometry, or why it cannot be shown."""
    if geom is None or getattr(geom, "is_empty", True):
        return "no geometry"
    if geom.geom_type != "Point":
        return f"geometry is a {geom.geom_type}, not a point"
    return _lat_lon(geom.x, geom.y)


def _ray_start(geom: Any) -> tuple[float, float] | str:
    """(lat, lon) of a ray's first vertex (the camera), or why it cannot be shown."""
    if geom is None or getattr(geom, "is_empty", True):
        return "no geometry"
    if geom.geom_type != "LineString":
        return f"geometry is a {geom.geom_type}, not a line"
    x, y = geom.coords[0][:2]
    return _lat_lon(x, y)


class PhotoFinder:
    """Where a detection's photo is: the path the map records (absolute, or beside the
    map), else in the images folder the file whose path there shares the longest tail with
    the recorded path, or with the image id (its path relative to the data folder, no
    suffix). DataError when two files there match equally well, or when two photos of the
    map would be read from one file matched by its name alone."""

    def __init__(self, map_dir: Path, images: Path | None) -> None:
        self.map_dir, self.images = map_dir, images
        self._by_name: dict[str, list[tuple[str, ...]]] | None = None
        self._by_stem: dict[str, list[tuple[str, ...]]] = {}
        self._claimed: dict[Path, tuple[str, int]] = {}
        self._found: dict[tuple[str | None, str | None], Path | None] = {}

    def _index(self) -> dict[str, list[tuple[str, ...]]]:
        if self._by_name is None:
            self._by_name = {}
            assert self.images is not None
            for folder, _, files in os.walk(self.images):
                rel = Path(folder).relative_to(self.images).parts
                for name in files:
                    parts = (*rel, name)
                    self._by_name.setdefault(name, []).append(parts)
                    stem, suffix = os.path.splitext(name)
                    if suffix.lower() in PHOTO_SUFFIXES:
                        self._by_stem.setdefault(stem, []).append(parts)
        return self._by_name

    def find(self, recorded: str | None, image_id: str | None) -> Path | None:
        key = (recorded, image_id)
        if key not in self._found:
            self._found[key] = self._find(recorded, image_id)
        return self._found[key]

    def _find(self, recorded: str | None, image_id: str | None) -> Path | None:
        rec_parts: tuple[str, ...] = ()
        if recorded:
            path = Path(recorded)
            direct = path if path.is_absolute() else self.map_dir / path
            if _is_file(direct):
                return direct
            rec_parts = tuple(p for p in PurePath(recorded.replace("\\", "/")).parts
                              if p not in ("/", "..", "."))
        id_parts = tuple(p for p in (image_id or "").replace("\\", "/").split("/")
                         if p not in ("", "..", "."))
        if self.images is None or not (rec_parts or id_parts):
            return None
        by_name = self._index()
        candidates = set(by_name.get(rec_parts[-1], [])) if rec_parts else set()
        if id_parts:
            candidates |= set(self._by_stem.get(id_parts[-1], []))
        scored: dict[tuple[str, ...], int] = {}
        for parts in candidates:
            stem_parts = (*parts[:-1], os.path.splitext(parts[-1])[0])
            scored[parts] = max(_common_tail(parts, rec_parts),
                                _common_tail(stem_parts, id_parts))
        if not scored:
            return None
        best = max(scored.values())
        winners = sorted("/".join(p) for p, n in scored.items() if n == best)
        shown = recorded or image_id
        if len(winners) > 1:
            raise DataError(
                f"the map's photo {shown!r} matches {len(winners)} files equally well "
                f"({', '.join(winners[:3])}{', ...' if len(winners) > 3 else ''}): keep "
                "the folders the map records under it to tell them apart",
                path=self.images)
        photo = self.images / winners[0]
        # One file taken by its name alone for two different photos of the map would give
        # one photo's crops to the other's objects.
        owner = self._claimed.setdefault(photo, (str(shown), best))
        if owner[0] != str(shown) and min(owner[1], best) <= 1:
            raise DataError(
                f"the map's photos {owner[0]!r} and {shown!r} both match {winners[0]} by "
                "its name alone: keep the folders the map records under it to tell them "
                "apart", path=self.images)
        return photo


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # a name too long for the file system, a NUL byte
        return False


def _common_tail(a: tuple[str, ...], b: tuple[str, ...]) -> int:
    n = 0
    while n < min(len(a), len(b)) and a[-1 - n] == b[-1 - n]:
        n += 1
    return n


def crop_thumbnail(rgb: np.ndarray, box: np.ndarray, height: int, quality: int = 80
                   ) -> tuple[str, int]:
    """A box (x0, y0, x1, y1 image pixels) of an (H, W, 3) RGB image, padded by 15 %,
    scaled to height pixels (width capped at 3 x height): (base64 JPEG, width pixels).
    DataError when the box is not finite or lies outside the image."""
    import cv2

    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
        raise DataError("box is not finite")
    pad_x, pad_y = 0.15 * max(x1 - x0, 1.0), 0.15 * max(y1 - y0, 1.0)
    left, right = int(max(0, math.floor(x0 - pad_x))), int(min(w, math.ceil(x1 + pad_x)))
    top, bottom = int(max(0, math.floor(y0 - pad_y))), int(min(h, math.ceil(y1 + pad_y)))
    if left >= w or top >= h or right <= 0 or bottom <= 0 or left >= right or top >= bottom:
        raise DataError("box lies outside its image")
    crop = rgb[top:bottom, left:right]
    scale = height / crop.shape[0]
    width = int(min(3 * height, max(1, round(crop.shape[1] * scale))))
    small = cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise DataError("could not encode a thumbnail")
    return base64.b64encode(data.tobytes()).decode("ascii"), width


BOX_COLUMNS = ("xmin", "ymin", "xmax", "ymax")


def _usable_detections(detections: Any, skips: Skips) -> Any:
    """The detections with an object id and a finite, non-empty box, as a DataFrame with
    numeric object_id, score (NaN last), box columns, and text image and image_path."""
    import pandas as pd

    def numbers(column: str) -> np.ndarray:
        return pd.to_numeric(pd.Series(list(detections[column]), dtype=object),
                             errors="coerce").to_numpy(dtype=float)

    n = len(detections)
    # object dtype for text: pandas would read a missing path as NaN in a column of text.
    frame = pd.DataFrame({
        "object_id": numbers("object_id"),
        "score": numbers("score") if "score" in detections.columns else np.zeros(n),
        **{c: numbers(c) for c in BOX_COLUMNS},
        "image": pd.Series([_text(v) for v in detections["image"]]
                           if "image" in detections.columns else [""] * n, dtype=object),
        "image_path": pd.Series([v if isinstance(v, str) and v else None
                                 for v in detections["image_path"]]
                                if "image_path" in detections.columns else [None] * n,
                                dtype=object),
    })
    oid = frame["object_id"].to_numpy(dtype=float)
    integral = np.isfinite(oid) & (np.floor(oid) == oid) & (np.abs(oid) <= 2.0 ** 53)
    skips.add("detections", "object_id is not an integer", int((~integral).sum()))
    frame = frame[integral & (oid >= 0)]  # -1: a detection that is no object's
    box = frame[list(BOX_COLUMNS)].to_numpy(dtype=float)
    finite = np.isfinite(box).all(axis=1)
    skips.add("detections", "box is not finite", int((~finite).sum()))
    ordered = finite & (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])
    skips.add("detections", "box is empty or reversed", int((finite & ~ordered).sum()))
    frame = frame[ordered].copy()
    frame["object_id"] = frame["object_id"].astype(np.int64)
    score = frame["score"].to_numpy(dtype=float)
    frame["score"] = np.where(np.isfinite(score), score, -np.inf)
    return frame


def _text(value: Any) -> str:
    value = _plain(value)
    return "" if value is None else str(value)


def object_thumbnails(detections: Any, map_dir: Path, options: ViewOptions,
                      missing: dict[str, str], skips: Skips | None = None,
                      issue: Callable[[str], None] | None = None
                      ) -> dict[int, list[dict[str, Any]]]:
    """object id -> [{image, jpeg (base64), width, height (px)}] of its best-scoring
    detections; each photo is decoded once. missing collects the photos not found or
    unreadable, skips the detections left out. DataError when a photo's match in
    options.images is ambiguous (PhotoFinder)."""
    from geograph_cli.data.images import read_image_rgb

    skips = skips if skips is not None else Skips()
    issue = issue or (lambda message: None)
    if options.thumbnails <= 0 or detections is None or len(detections) == 0:
        return {}
    lacking = [c for c in ("object_id", *BOX_COLUMNS) if c not in detections.columns]
    if lacking:
        issue(f"the detections layer has no {', '.join(lacking)} column(s): objects are "
              "shown without crops")
        return {}
    dets = _usable_detections(detections, skips)
    dets = dets.sort_values(["object_id", "score"], ascending=[True, False], kind="stable")
    chosen = dets.groupby("object_id", sort=False).head(options.thumbnails)
    finder = PhotoFinder(map_dir, options.images)
    wanted: dict[Path, list[tuple[int, str, np.ndarray]]] = {}
    for row in chosen.itertuples(index=False):
        photo = finder.find(row.image_path, row.image or None)
        if photo is None:
            missing.setdefault(row.image_path or row.image, "not found")
            continue
        box = np.array([row.xmin, row.ymin, row.xmax, row.ymax], dtype=float)
        wanted.setdefault(photo, []).append((int(row.object_id), row.image, box))
    thumbs: dict[int, list[dict[str, Any]]] = {}
    for photo, items in wanted.items():
        try:
            rgb = read_image_rgb(photo, options.max_pixels)
        except DataError as exc:
            missing[str(photo)] = exc.reason
            continue
        for object_id, image, box in items:
            try:
                jpeg, width = crop_thumbnail(rgb, box, options.thumb_height)
            except DataError as exc:
                skips.add("detections", exc.reason)
                continue
            # The size goes with it: the popup is laid out before the image decodes.
            thumbs.setdefault(object_id, []).append(
                {"image": image, "jpeg": jpeg, "width": width,
                 "height": options.thumb_height})
    return thumbs


def _rays(frame: Any, skips: Skips) -> dict[int, list[list[float]]]:
    """object id -> [[camera lat, lon], ...] from the rays layer."""
    rays: dict[int, list[list[float]]] = {}
    if "object_id" not in frame.columns:
        skips.add("rays", "no object_id column", len(frame))
        return rays
    for oid, line in zip(frame["object_id"], frame.geometry, strict=True):
        object_id = _integer(oid)
        if object_id is None:
            skips.add("rays", "object_id is not an integer")
            continue
        start = _ray_start(line)
        if isinstance(start, str):
            skips.add("rays", start)
            continue
        rays.setdefault(object_id, []).append(list(start))
    return rays


def _columns(frame: Any) -> list[str]:
    return [c for c in frame.columns if c != frame.geometry.name]


def _objects(frame: Any, rays: dict[int, list[list[float]]],
             thumbs: dict[int, list[dict[str, Any]]], skips: Skips) -> list[dict[str, Any]]:
    objects: list[dict[str, Any]] = []
    columns = _columns(frame)
    seen: set[int] = set()
    has_id, has_score = "id" in columns, "score" in columns
    for i, (geom, row) in enumerate(zip(frame.geometry, frame[columns].itertuples(
            index=False, name=None), strict=True)):
        values = {str(k): _plain(v) for k, v in zip(columns, row, strict=True)}
        position = _point(geom)
        if isinstance(position, str):
            skips.add("objects", position)
            continue
        score = _number(values.get("score")) if has_score else 0.0
        if score is None:
            skips.add("objects", "score is not a finite number")
            continue
        oid = _integer(values.get("id")) if has_id else i
        if oid is None:
            skips.add("objects", "id is not an integer")
            continue
        if oid in seen:
            skips.add("objects", "id repeats an earlier object's")
            continue
        seen.add(oid)
        kind = values.get("class")
        objects.append({
            "id": oid, "class": "object" if kind is None else str(kind), "score": score,
            "lat": position[0], "lon": position[1],
            "attributes": {k: v for k, v in values.items() if k not in ("id", "class")},
            "rays": rays.get(oid, []), "thumbs": thumbs.get(oid, []),
        })
    return objects


def _cameras(frame: Any, skips: Skips) -> list[dict[str, Any]]:
    cameras: list[dict[str, Any]] = []
    n = len(frame)
    headings: Iterable[Any] = frame["heading"] if "heading" in frame.columns else [None] * n
    names: Iterable[Any] = frame["image"] if "image" in frame.columns else [""] * n
    for geom, image, heading in zip(frame.geometry, names, headings, strict=True):
        position = _point(geom)
        if isinstance(position, str):
            skips.add("cameras", position)
            continue
        cameras.append({"image": _text(image), "heading": _number(heading),
                        "lat": position[0], "lon": position[1]})
    return cameras


def page_data(layers: dict[str, Any], meta: dict[str, str], title: str,
              thumbs: dict[int, list[dict[str, Any]]], skips: Skips | None = None) -> Any:
    """export.html.PageData from the map's layers (EPSG:4326); rows that cannot be shown
    are left out and counted in skips."""
    from geograph_cli.export.html import PageData

    skips = skips if skips is not None else Skips()
    rays = _rays(layers["rays"], skips) if "rays" in layers else {}
    objects = _objects(layers["objects"], rays, thumbs, skips)
    cameras = _cameras(layers["cameras"], skips) if "cameras" in layers else []
    shown = {k: (Path(meta[k]).name if k == "model" else
                 meta[k][:12] if k == "model_sha256" else meta[k])
             for k in SHOWN_META if k in meta}
    return PageData(title, objects, cameras, shown)


def view_map(map_path: Path, out: Path, options: ViewOptions | None = None,
             issue: Callable[[str], None] | None = None) -> ViewResult:
    """Write the HTML page of a map file (see the module notes) and say what it holds.

    DataError for a map that cannot be read or whose object rows are all unusable, or a
    photo that --images matches ambiguously; RunError when the page cannot be written;
    issue(message) is told about photos that could not be used and rows left out.
    """
    from geograph_cli.export.html import check_tiles, write_map_page

    options = options or ViewOptions()
    issue = issue or (lambda message: None)
    check_tiles(options.tiles)
    map_path = Path(map_path)
    layers, meta = read_map_layers(map_path, issue)
    missing: dict[str, str] = {}
    skips = Skips()
    thumbs = object_thumbnails(layers.get("detections"), map_path.parent, options, missing,
                               skips, lambda message: issue(f"{map_path}: {message}"))
    data = page_data(layers, meta, f"GeoGraph map {printable(map_path.name)}", thumbs, skips)
    if len(layers["objects"]) and not data.objects:
        raise DataError(f"no object can be shown: objects: {skips.describe('objects')}",
                        path=map_path)
    for photo, reason in list(missing.items())[:5]:
        issue(f"{photo}: {reason}: its objects are shown without crops")
    if len(missing) > 5:
        issue(f"{len(missing) - 5} more photo(s) could not be used (see --images)")
    for layer in LAYERS:
        if skips.total(layer):
            issue(f"{map_path}: {layer}: {skips.describe(layer)}")
    written = write_map_page(out, data, options.tiles, options.attribution)
    return ViewResult(written, len(data.objects), len(data.cameras),
                      sum(len(o["rays"]) for o in data.objects),
                      sum(len(o["thumbs"]) for o in data.objects), missing,
                      skips.as_dict())
