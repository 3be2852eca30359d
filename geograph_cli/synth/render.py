"""Render one view of the synthetic city with OpenCV, and its ground-truth boxes.

Every vertex goes through geograph_cli.geometry.local_to_pixel with the TRUE camera pose,
so pixels follow the project's conventions exactly (column W/2 looks along the heading;
an object's ground point projects to the bottom centre of its box).

Drawing is the painter's order: sky and ground (coloured per pixel from the ground point
that pixel sees), then building facades, then objects from far to near. Each object's
silhouette is also written into an id buffer, so what survives there is what is visible.

Annotation rule (per object of the annotated class, per view):
- the box is the bounding box of the object's VISIBLE pixels (id buffer), xyxy in pixels;
- in a panorama an object straddling the seam is drawn on both sides; its box covers only
  the part containing its ground point, clipped to [0, W];
- not annotated if less than `min_visible_fraction` (0.3) of its silhouette is visible,
  if the box is narrower or lower than `min_box_px` (8 px), or if its ground point lies
  outside the image;
- `difficult` if less than `difficult_below_fraction` (0.7) is visible, if the trunk base
  (pole foot) is hidden, or if occlusion moves the box's bottom centre more than
  max(2 px, 5 % of the box width) sideways from the ground point: then the bottom centre
  of the box is not the ground point, and a flat-ground estimate from it would be off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from geograph_cli.geometry import Equirectangular, Pinhole, local_to_pixel, pixel_to_local
from geograph_cli.synth.city import (
    CURB_WIDTH_M,
    PAVEMENT_EDGE_M,
    ROAD_HALF_WIDTH_M,
    CameraPose,
    CityObject,
    Facades,
    Street,
)
from geograph_cli.synth.config import PANORAMA, SynthConfig

FIXED_POINT_BITS = 4  # sub-pixel vertex precision for cv2.fillPoly (1/16 px)
GROUND_FAR_M = 400.0
HAZE_BGR = np.array([200.0, 196.0, 190.0], dtype=np.float32)
# ground classes -> BGR
ROAD, CURB, PAVEMENT, JOINT, VERGE, WHITE, YELLOW = range(7)
GROUND_PALETTE = np.array([(72, 72, 76), (185, 188, 190), (160, 168, 172), (120, 126, 130),
                           (70, 125, 95), (225, 225, 225), (40, 190, 225)], dtype=np.float32)
# bands of |lateral offset| from the centre line (metres) and their ground class
GROUND_BAND_EDGES = np.array([0.06, 0.18, ROAD_HALF_WIDTH_M - 0.35, ROAD_HALF_WIDTH_M - 0.22,
                              ROAD_HALF_WIDTH_M, ROAD_HALF_WIDTH_M + CURB_WIDTH_M,
                              PAVEMENT_EDGE_M], dtype=np.float32)
GROUND_BAND_CLASS = np.array([ROAD, YELLOW, ROAD, WHITE, ROAD, CURB, PAVEMENT, VERGE],
                             dtype=np.uint8)
HAZE_LEVELS = 32


@dataclass
class ViewAnnotation:
    """One box: xyxy pixels (float), the object, difficult flag and visible share."""

    obj: CityObject
    box: tuple[float, float, float, float]
    difficult: bool
    visible_fraction: float


@dataclass
class RenderedView:
    """A rendered image (H, W, 3) uint8 BGR and its annotations."""

    image: np.ndarray
    annotations: list[ViewAnnotation]


@dataclass
class _Projected:
    """One object's polygons in pixels (unwrapped around its ground point for panoramas)."""

    obj: CityObject
    distance_m: float
    ground_xy: tuple[float, float]
    polygons: list[np.ndarray]  # (K, 2) pixel coordinates, parallel to obj.parts


class Renderer:
    """Renders views for one config; precomputes what does not depend on the pose."""

    def __init__(self, config: SynthConfig) -> None:
        self.config = config
        w, h = config.width, config.height
        self.camera: Equirectangular | Pinhole = (
            Equirectangular(w, h) if config.kind == PANORAMA else Pinhole(w, h, config.hfov_deg))
        self.is_panorama = config.kind == PANORAMA
        # rows wholly below the horizon are ground; they are coloured per pose, per pixel
        self._ground_row = h // 2
        xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        gx, gy = xs[self._ground_row:], ys[self._ground_row:]
        right, forward, _, rng = pixel_to_local(self.camera, 0.0, gx, gy, config.camera_height_m)
        self._g_right = right.astype(np.float32)
        self._g_forward = forward.astype(np.float32)
        haze = np.clip(rng / 160.0, 0.0, 0.8)
        haze[~(rng <= GROUND_FAR_M)] = 1.0  # also the horizon row of an odd height (NaN)
        self._g_haze = np.round(haze * (HAZE_LEVELS - 1)).astype(np.uint8)
        self._ground_lut = self._haze_lut()
        self._background = self._sky(xs, ys)
        noise_rng = np.random.default_rng([config.seed, 7])
        self._noise_pos = np.repeat(noise_rng.integers(0, 8, (h, 2 * w, 1), dtype=np.uint8), 3, 2)
        self._noise_neg = np.repeat(noise_rng.integers(0, 8, (h, 2 * w, 1), dtype=np.uint8), 3, 2)

    @staticmethod
    def _haze_lut() -> np.ndarray:
        """(classes, HAZE_LEVELS, 3) uint8: each ground colour blended towards the haze."""
        level = np.linspace(0.0, 1.0, HAZE_LEVELS, dtype=np.float32)[None, :, None]
        lut = GROUND_PALETTE[:, None, :] * (1.0 - level) + HAZE_BGR * level
        return np.round(lut).astype(np.uint8)

    def _sky(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Sky gradient by tilt above the horizon, haze just below it (ground comes later)."""
        _, tilt = self.camera.pixel_to_direction(xs, ys)
        t = np.clip(tilt / 60.0, 0.0, 1.0)[..., None] ** 0.7
        horizon = np.array([235.0, 222.0, 210.0])
        zenith = np.array([205.0, 140.0, 85.0])
        sky = horizon * (1.0 - t) + zenith * t
        sky[tilt < 0] = HAZE_BGR
        return sky.astype(np.uint8)

    # -- background ---------------------------------------------------------------------

    def _ground(self, pose: CameraPose, street: Street) -> np.ndarray:
        """BGR (rows, W, 3) uint8 of the ground rows: road, markings, curb, pavement, verge."""
        h = math.radians(pose.heading_deg)
        sin_h, cos_h = math.sin(h), math.cos(h)
        east = pose.east + self._g_forward * sin_h + self._g_right * cos_h
        north = pose.north + self._g_forward * cos_h - self._g_right * sin_h
        s, lateral = street.to_street(east, north)
        cls = GROUND_BAND_CLASS[np.digitize(np.abs(lateral), GROUND_BAND_EDGES)]
        cls[(cls == PAVEMENT) & (np.mod(s, 1.5) < 0.06)] = JOINT
        return self._ground_lut[cls, self._g_haze]

    # -- projection and drawing ---------------------------------------------------------

    def _shifts(self, pts: np.ndarray) -> tuple[int, ...]:
        """Horizontal offsets at which a polygon must be drawn (both sides of the seam)."""
        if not self.is_panorama:
            return (0,)
        w = self.config.width
        shifts = [0]
        if pts[:, 0].min() < 0:
            shifts.append(w)
        if pts[:, 0].max() > w:
            shifts.append(-w)
        return tuple(shifts)

    def _unwrap(self, x: np.ndarray, x_ref: float) -> np.ndarray:
        """Panorama columns moved by a multiple of W to lie within W/2 of x_ref."""
        if not self.is_panorama:
            return x
        w = self.config.width
        return x_ref + np.mod(x - x_ref + w / 2.0, w) - w / 2.0

    @staticmethod
    def _fixed(pts: np.ndarray, shift: int) -> np.ndarray:
        """Continuous pixel coordinates (pixel c spans [c, c+1)) -> cv2 fixed point."""
        q = (np.clip(pts + [shift, 0.0], -1e5, 1e5) - 0.5) * (1 << FIXED_POINT_BITS)
        return np.round(q).astype(np.int32)

    def _fill(self, canvas: np.ndarray, pts: np.ndarray, value: tuple[int, ...] | int,
              antialias: bool) -> None:
        """Fill polygon pts (K, 2) pixels, on both sides of a panorama's seam if it crosses."""
        line = cv2.LINE_AA if antialias else cv2.LINE_8
        for shift in self._shifts(pts):
            cv2.fillPoly(canvas, [self._fixed(pts, shift)], value, line, FIXED_POINT_BITS)

    def _draw_facades(self, image: np.ndarray, pose: CameraPose, facades: Facades) -> None:
        cfg = self.config
        centres = facades.quads[:, :, :2].mean(axis=1)
        dist = np.hypot(centres[:, 0] - pose.east, centres[:, 1] - pose.north)
        keep = np.flatnonzero(dist < cfg.max_range_m + 40.0)
        if keep.size == 0:
            return
        quads = facades.quads[keep]
        rel_e = quads[:, :, 0] - pose.east
        rel_n = quads[:, :, 1] - pose.north
        x, y = local_to_pixel(self.camera, pose.heading_deg, rel_e, rel_n, quads[:, :, 2],
                              cfg.camera_height_m)
        valid = np.all(np.isfinite(x) & np.isfinite(y), axis=1)
        if not self.is_panorama:
            h = math.radians(pose.heading_deg)
            forward = rel_e * math.sin(h) + rel_n * math.cos(h)
            valid &= np.all(forward > 0.5, axis=1)
        order = np.argsort(-(dist[keep] - facades.order_bias[keep]), kind="stable")
        order = order[valid[order]]
        if order.size == 0:
            return
        x, y = x[order], y[order]
        if self.is_panorama:
            w = cfg.width
            x = x[:, :1] + np.mod(x - x[:, :1] + w / 2.0, w) - w / 2.0
        fixed = self._fixed(np.stack([x, y], axis=2), 0)
        wraps_left = x.min(axis=1) < 0
        wraps_right = x.max(axis=1) > cfg.width
        step = cfg.width << FIXED_POINT_BITS
        colours = facades.colours[keep[order]].tolist()
        for i in range(order.size):
            colour = tuple(colours[i])
            cv2.fillPoly(image, [fixed[i]], colour, cv2.LINE_AA, FIXED_POINT_BITS)
            if self.is_panorama and wraps_left[i]:
                cv2.fillPoly(image, [fixed[i] + [step, 0]], colour, cv2.LINE_AA,
                             FIXED_POINT_BITS)
            if self.is_panorama and wraps_right[i]:
                cv2.fillPoly(image, [fixed[i] - [step, 0]], colour, cv2.LINE_AA,
                             FIXED_POINT_BITS)

    def _project(self, pose: CameraPose, objects: list[CityObject]) -> list[_Projected]:
        """Objects in range and in view, projected, sorted far to near."""
        cfg = self.config
        h = math.radians(pose.heading_deg)
        chosen: list[tuple[CityObject, float, float, float, float, float]] = []
        for obj in objects:
            rel_e, rel_n = obj.east - pose.east, obj.north - pose.north
            dist = math.hypot(rel_e, rel_n)
            if not 1.0 < dist < cfg.max_range_m:
                continue
            if self.is_panorama:
                # billboard faces the camera: sideways axis perpendicular to the line of sight
                pe, pn = rel_n / dist, -rel_e / dist
            else:
                forward = rel_e * math.sin(h) + rel_n * math.cos(h)
                rel_az = math.degrees(math.atan2(rel_e * math.cos(h) - rel_n * math.sin(h),
                                                 forward))
                if forward < 1.5 or abs(rel_az) > cfg.hfov_deg / 2.0 + 30.0:
                    continue
                # billboard parallel to the image plane keeps the box centred on the base
                pe, pn = math.cos(h), -math.sin(h)
            chosen.append((obj, dist, rel_e, rel_n, pe, pn))
        if not chosen:
            return []
        pts_e, pts_n, pts_z, sizes = [], [], [], []
        for obj, _, rel_e, rel_n, pe, pn in chosen:
            for part in obj.parts:
                u, z = part.points[:, 0], part.points[:, 1]
                pts_e.append(rel_e + u * pe)
                pts_n.append(rel_n + u * pn)
                pts_z.append(z)
                sizes.append(len(u))
        x, y = local_to_pixel(self.camera, pose.heading_deg, np.concatenate(pts_e),
                              np.concatenate(pts_n), np.concatenate(pts_z), cfg.camera_height_m)
        gx, gy = local_to_pixel(self.camera, pose.heading_deg,
                                np.array([c[2] for c in chosen]), np.array([c[3] for c in chosen]),
                                0.0, cfg.camera_height_m)
        bounds = np.cumsum([0, *sizes])
        out: list[_Projected] = []
        p = 0
        for k, (obj, dist, *_rest) in enumerate(chosen):
            polys = []
            for _part in obj.parts:
                sl = slice(bounds[p], bounds[p + 1])
                polys.append(np.stack([self._unwrap(x[sl], float(gx[k])), y[sl]], axis=1))
                p += 1
            if all(np.all(np.isfinite(q)) for q in polys):
                out.append(_Projected(obj, dist, (float(gx[k]), float(gy[k])), polys))
        out.sort(key=lambda q: -q.distance_m)
        return out

    def _full_pixels(self, polys: list[np.ndarray]) -> int:
        """Pixels the silhouette would cover unoccluded (outside the frame counts too)."""
        w, h = self.config.width, self.config.height
        allpts = np.concatenate(polys)
        x0 = int(max(math.floor(allpts[:, 0].min()) - 1, -w))
        x1 = int(min(math.ceil(allpts[:, 0].max()) + 1, 2 * w))
        y0 = int(max(math.floor(allpts[:, 1].min()) - 1, -h))
        y1 = int(min(math.ceil(allpts[:, 1].max()) + 1, 2 * h))
        if x1 <= x0 or y1 <= y0:
            return 0
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        for pts in polys:
            cv2.fillPoly(mask, [self._fixed(pts - [x0, y0], 0)], 1, cv2.LINE_8,
                         FIXED_POINT_BITS)
        return int(np.count_nonzero(mask))

    def render(self, pose: CameraPose, street: Street, objects: list[CityObject],
               facades: Facades) -> RenderedView:
        """Image and annotations of one camera (true pose) on its street."""
        cfg = self.config
        w, h = cfg.width, cfg.height
        image = self._background.copy()
        image[self._ground_row:] = self._ground(pose, street)
        self._draw_facades(image, pose, facades)
        projected = self._project(pose, objects)
        ids = np.zeros((h, w), dtype=np.int32)
        for k, proj in enumerate(projected, start=1):
            for part, pts in zip(proj.obj.parts, proj.polygons, strict=True):
                self._fill(image, pts, part.colour, antialias=True)
                if part.solid:
                    self._fill(ids, pts, k, antialias=False)
        offset = int(np.random.default_rng([cfg.seed, 11, pose.index]).integers(0, w))
        image = cv2.add(image, self._noise_pos[:, offset:offset + w])
        image = cv2.subtract(image, self._noise_neg[:, offset:offset + w])
        visible = np.bincount(ids.ravel(), minlength=len(projected) + 1)
        annotations = []
        for k, proj in enumerate(projected, start=1):
            if proj.obj.annotated:
                ann = self._annotate(ids, k, proj, int(visible[k]))
                if ann is not None:
                    annotations.append(ann)
        return RenderedView(image, annotations)

    def _annotate(self, ids: np.ndarray, k: int, proj: _Projected, visible_px: int
                  ) -> ViewAnnotation | None:
        """Apply the annotation rule of the module docstring to object k of the id buffer."""
        cfg = self.config
        w, h = cfg.width, cfg.height
        gx, gy = proj.ground_xy
        if visible_px == 0 or not (0.0 <= gx <= w and 0.0 <= gy <= h):
            return None
        solid = [pts for part, pts in zip(proj.obj.parts, proj.polygons, strict=True)
                 if part.solid]
        full_px = self._full_pixels(solid)
        fraction = visible_px / max(full_px, visible_px)
        allpts = np.concatenate(solid)
        x0 = max(int(math.floor(allpts[:, 0].min())) - 1, 0)
        x1 = min(int(math.ceil(allpts[:, 0].max())) + 1, w)
        y0 = max(int(math.floor(allpts[:, 1].min())) - 1, 0)
        y1 = min(int(math.ceil(allpts[:, 1].max())) + 1, h)
        if x1 <= x0 or y1 <= y0:
            return None
        mine = ids[y0:y1, x0:x1] == k
        rows = np.flatnonzero(mine.any(axis=1))
        cols = np.flatnonzero(mine.any(axis=0))
        if rows.size == 0:
            return None
        box = (float(x0 + cols[0]), float(y0 + rows[0]), float(x0 + cols[-1] + 1),
               float(y0 + rows[-1] + 1))
        if (fraction < cfg.min_visible_fraction or box[2] - box[0] < cfg.min_box_px
                or box[3] - box[1] < cfg.min_box_px):
            return None
        bx, by = min(int(gx), w - 1), min(int(gy), h)
        base = ids[max(by - 3, 0):max(by, 1), max(bx - 1, 0):bx + 2]
        base_visible = bool(np.any(base == k))
        centre_shift = abs((box[0] + box[2]) / 2.0 - gx)
        off_centre = centre_shift > max(2.0, 0.05 * (box[2] - box[0]))
        difficult = fraction < cfg.difficult_below_fraction or not base_visible or off_centre
        return ViewAnnotation(proj.obj, box, difficult, fraction)
