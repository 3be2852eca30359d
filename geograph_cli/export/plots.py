"""Figures for a person, drawn with OpenCV (no plotting library): PNGs with axes and legends.

``Figure`` is a minimal 2-D chart: a data rectangle mapped to a pixel canvas, "nice" tick
values (1, 2, 5 x 10^k), a title, axis labels (the y label rotated), and a legend of the
series drawn. The three figures of ``geograph eval --plots``:

- ``error_histogram``: geo-localisation errors (metres) of the matched objects;
- ``pr_curves``: precision against recall, one curve per label;
- ``error_map``: true and predicted objects in a local east/north frame (metres, equal
  scale) with an error vector from each matched prediction to its true object.

Every PNG is encoded in memory and written to a temporary file beside the target, then
renamed, so an interrupted run never leaves half an image.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from geograph_cli.errors import RunError
from geograph_cli.files import apply_umask
from geograph_cli.geometry import LocalFrame

Colour = tuple[int, int, int]  # BGR
WHITE: Colour = (255, 255, 255)
BLACK: Colour = (0, 0, 0)
GRID: Colour = (225, 225, 225)
# A colour-blind-safe palette (Okabe-Ito), BGR.
PALETTE: tuple[Colour, ...] = ((178, 114, 0), (0, 94, 213), (115, 158, 0), (167, 121, 204),
                               (0, 159, 230), (233, 180, 86), (66, 228, 240))
FONT = cv2.FONT_HERSHEY_SIMPLEX


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Tick values in [lo, hi] on a 1/2/5 x 10^k step, about ``target`` of them."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo])
    raw = (hi - lo) / max(target, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    # The 1/2/5 step whose tick count comes closest to the target.
    step = min((m * power for m in (1.0, 2.0, 5.0, 10.0)),
               key=lambda s: abs((hi - lo) / s - target))
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-9, step)
    return np.round(ticks / step) * step


def _tick_label(value: float, step: float) -> str:
    decimals = max(0, -int(math.floor(math.log10(step)))) if step > 0 else 0
    return f"{value:.{decimals}f}"


def padded_range(values: np.ndarray, pad: float = 0.05, min_span: float = 1.0
                 ) -> tuple[float, float]:
    """(lo, hi) around finite values with a margin; (0, min_span) for none."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0.0, min_span
    lo, hi = float(v.min()), float(v.max())
    span = max(hi - lo, min_span)
    mid = (lo + hi) / 2.0
    return mid - span * (0.5 + pad), mid + span * (0.5 + pad)


@dataclass
class _LegendEntry:
    label: str
    colour: Colour
    kind: str  # 'line', 'marker', 'box'
    marker: int = cv2.MARKER_CROSS


@dataclass
class Figure:
    """A chart of width x height pixels over the data box xlim x ylim.

    equal_aspect widens one of the limits so that a metre is as long on both axes.
    """

    title: str
    xlabel: str
    ylabel: str
    xlim: tuple[float, float]
    ylim: tuple[float, float]
    width: int = 900
    height: int = 620
    equal_aspect: bool = False
    margins: tuple[int, int, int, int] = (90, 30, 60, 70)  # left, right, top, bottom
    legend: list[_LegendEntry] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.canvas = np.full((self.height, self.width, 3), WHITE, dtype=np.uint8)
        left, right, top, bottom = self.margins
        self.box = (left, top, self.width - right, self.height - bottom)
        if self.equal_aspect:
            self._equalise()

    def _equalise(self) -> None:
        x0, y0, x1, y1 = self.box
        sx = (self.xlim[1] - self.xlim[0]) / (x1 - x0)
        sy = (self.ylim[1] - self.ylim[0]) / (y1 - y0)
        scale = max(sx, sy)
        cx, cy = sum(self.xlim) / 2.0, sum(self.ylim) / 2.0
        self.xlim = (cx - scale * (x1 - x0) / 2.0, cx + scale * (x1 - x0) / 2.0)
        self.ylim = (cy - scale * (y1 - y0) / 2.0, cy + scale * (y1 - y0) / 2.0)

    def to_px(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Data (n,) x, y -> (n, 2) int pixel coordinates (y up on screen)."""
        x0, y0, x1, y1 = self.box
        px = x0 + (np.asarray(x, dtype=float) - self.xlim[0]) / (self.xlim[1] - self.xlim[0]) \
            * (x1 - x0)
        py = y1 - (np.asarray(y, dtype=float) - self.ylim[0]) / (self.ylim[1] - self.ylim[0]) \
            * (y1 - y0)
        return np.column_stack([px, py]).round().astype(np.int32)

    # --- frame ---------------------------------------------------------------------------
    def _text(self, text: str, org: tuple[int, int], scale: float = 0.5,
              colour: Colour = BLACK, thickness: int = 1, anchor: str = "left") -> None:
        (w, h), _ = cv2.getTextSize(text, FONT, scale, thickness)
        x, y = org
        if anchor == "centre":
            x -= w // 2
        elif anchor == "right":
            x -= w
        cv2.putText(self.canvas, text, (int(x), int(y + h // 2)), FONT, scale, colour,
                    thickness, cv2.LINE_AA)

    def _ylabel(self) -> None:
        (w, h), base = cv2.getTextSize(self.ylabel, FONT, 0.55, 1)
        strip = np.full((h + base + 4, w + 4, 3), WHITE, dtype=np.uint8)
        cv2.putText(strip, self.ylabel, (2, h + 2), FONT, 0.55, BLACK, 1, cv2.LINE_AA)
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        x0, y0, _, y1 = self.box
        top = max(0, (y0 + y1) // 2 - strip.shape[0] // 2)
        top = min(top, self.height - strip.shape[0])
        self.canvas[top:top + strip.shape[0], 8:8 + strip.shape[1]] = strip

    def _axes(self) -> None:
        x0, y0, x1, y1 = self.box
        xt, yt = nice_ticks(*self.xlim), nice_ticks(*self.ylim)
        xs = float(np.diff(xt).min()) if len(xt) > 1 else 1.0
        ys = float(np.diff(yt).min()) if len(yt) > 1 else 1.0
        for v in xt:
            px = int(self.to_px(np.array([v]), np.array([self.ylim[0]]))[0, 0])
            cv2.line(self.canvas, (px, y0), (px, y1), GRID, 1)
            cv2.line(self.canvas, (px, y1), (px, y1 + 5), BLACK, 1)
            self._text(_tick_label(v, xs), (px, y1 + 16), 0.45, anchor="centre")
        for v in yt:
            py = int(self.to_px(np.array([self.xlim[0]]), np.array([v]))[0, 1])
            cv2.line(self.canvas, (x0, py), (x1, py), GRID, 1)
            cv2.line(self.canvas, (x0 - 5, py), (x0, py), BLACK, 1)
            self._text(_tick_label(v, ys), (x0 - 8, py), 0.45, anchor="right")
        cv2.rectangle(self.canvas, (x0, y0), (x1, y1), BLACK, 1)
        self._text(self.title, ((x0 + x1) // 2, y0 // 2), 0.65, thickness=2, anchor="centre")
        self._text(self.xlabel, ((x0 + x1) // 2, self.height - 24), 0.55, anchor="centre")
        self._ylabel()

    def _draw_legend(self) -> None:
        if not self.legend:
            return
        _, y0, x1, _ = self.box
        widths = [cv2.getTextSize(e.label, FONT, 0.5, 1)[0][0] for e in self.legend]
        row, pad = 22, 8
        w = max(widths) + 3 * pad + 28
        h = row * len(self.legend) + pad
        left, top = x1 - w - 10, y0 + 10
        cv2.rectangle(self.canvas, (left, top), (left + w, top + h), WHITE, -1)
        cv2.rectangle(self.canvas, (left, top), (left + w, top + h), (150, 150, 150), 1)
        for i, e in enumerate(self.legend):
            cy = top + pad + row * i + row // 2 - 4
            sx = left + pad
            if e.kind == "line":
                cv2.line(self.canvas, (sx, cy), (sx + 28, cy), e.colour, 2, cv2.LINE_AA)
            elif e.kind == "box":
                cv2.rectangle(self.canvas, (sx + 6, cy - 6), (sx + 22, cy + 6), e.colour, -1)
            else:
                cv2.drawMarker(self.canvas, (sx + 14, cy), e.colour, e.marker, 12, 2)
            self._text(e.label, (sx + 28 + pad, cy), 0.5)

    # --- series --------------------------------------------------------------------------
    def line(self, x: np.ndarray, y: np.ndarray, colour: Colour, label: str | None,
             thickness: int = 2) -> None:
        """A polyline through (x, y) (n,) data points, skipping non-finite ones."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() >= 2:
            pts = self.to_px(x[ok], y[ok])
            cv2.polylines(self.canvas, [pts.reshape(-1, 1, 2)], False, colour, thickness,
                          cv2.LINE_AA)
        elif ok.sum() == 1:
            cv2.circle(self.canvas, tuple(int(v) for v in self.to_px(x[ok], y[ok])[0]), 3,
                       colour, -1)
        if label:
            self.legend.append(_LegendEntry(label, colour, "line"))

    def vline(self, x: float, colour: Colour, label: str | None) -> None:
        """A vertical line across the data box at x."""
        self.line(np.array([x, x]), np.array(self.ylim), colour, label, 1)

    def markers(self, x: np.ndarray, y: np.ndarray, colour: Colour, label: str | None,
                marker: int = cv2.MARKER_CROSS, size: int = 10) -> None:
        """A marker at each finite (x, y) (n,) data point."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y)
        for px, py in self.to_px(x[ok], y[ok]):
            cv2.drawMarker(self.canvas, (int(px), int(py)), colour, marker, size, 2)
        if label:
            self.legend.append(_LegendEntry(label, colour, "marker", marker))

    def segments(self, start: np.ndarray, end: np.ndarray, colour: Colour,
                 label: str | None) -> None:
        """Arrows from start (n, 2) to end (n, 2) data points."""
        a, b = self.to_px(start[:, 0], start[:, 1]), self.to_px(end[:, 0], end[:, 1])
        for p, q in zip(a, b, strict=True):
            cv2.arrowedLine(self.canvas, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour,
                            1, cv2.LINE_AA, tipLength=0.2)
        if label:
            self.legend.append(_LegendEntry(label, colour, "line"))

    def bars(self, left: np.ndarray, width: float, counts: np.ndarray, colour: Colour,
             label: str | None) -> None:
        """Histogram bars from left (b,) to left + width with heights counts (b,)."""
        for lo, c in zip(left, counts, strict=True):
            hi = lo + width
            if c <= 0:
                continue
            p = self.to_px(np.array([lo, hi]), np.array([0.0, c]))
            cv2.rectangle(self.canvas, (int(p[0, 0]) + 1, int(p[1, 1])),
                          (int(p[1, 0]) - 1, int(p[0, 1])), colour, -1)
        if label:
            self.legend.append(_LegendEntry(label, colour, "box"))

    def add_legend(self, label: str, colour: Colour, kind: str = "box") -> None:
        """A legend entry without a series ('line', 'marker' or 'box')."""
        self.legend.append(_LegendEntry(label, colour, kind))

    def note(self, text: str) -> None:
        """A line of text at the top left inside the data box."""
        x0, y0, _, _ = self.box
        self._text(text, (x0 + 10, y0 + 16), 0.5)

    def render(self) -> np.ndarray:
        """The finished image (H, W, 3) uint8 BGR: axes under the series, legend on top."""
        drawn = self.canvas.copy()
        self.canvas = np.full_like(drawn, 255)
        self._axes()
        x0, y0, x1, y1 = self.box
        inside = drawn[y0 + 1:y1, x0 + 1:x1]
        plain = np.all(inside == 255, axis=2)
        region = self.canvas[y0 + 1:y1, x0 + 1:x1]
        region[~plain] = inside[~plain]
        self._draw_legend()
        return self.canvas

    def save(self, path: Path) -> Path:
        """Write the PNG atomically; RunError if it cannot be written."""
        return write_png(path, self.render())


def write_png(path: Path, image: np.ndarray) -> Path:
    """Encode image (H, W, 3) as PNG into path via a temporary file and a rename."""
    path = Path(path)
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RunError(f"could not encode {path.name} as PNG")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.tobytes())
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    except OSError as exc:
        raise RunError(f"could not write {path}: {exc.strerror or exc}") from exc
    return path


def error_histogram(errors_m: Mapping[str, np.ndarray], path: Path,
                    title: str = "Geo-localisation error of matched objects",
                    bin_m: float | None = None) -> Path:
    """Histogram of errors (metres) per label, bars side by side in each bin; errors above
    the 99th percentile fall into the last bin."""
    series = {k: np.asarray(v, dtype=float)[np.isfinite(v)] for k, v in errors_m.items()}
    everything = np.concatenate([v for v in series.values()] + [np.zeros(0)])
    top = float(np.percentile(everything, 99)) if len(everything) else 1.0
    top = max(top, 1e-3)
    width = bin_m if bin_m else float(nice_ticks(0.0, top, 12)[1])
    edges = np.arange(0.0, top + width, width)
    if len(edges) < 2:
        edges = np.array([0.0, width])
    counts = {k: np.histogram(np.clip(v, 0, edges[-1] - 1e-9), edges)[0]
              for k, v in series.items()}
    peak = max([int(c.max()) for c in counts.values() if len(c)] + [1])
    fig = Figure(title, "error (m)", "objects", (0.0, float(edges[-1])), (0.0, peak * 1.15))
    k = max(len(series), 1)
    for i, (label, c) in enumerate(counts.items()):
        lo = edges[:-1] + width * i / k
        colour = PALETTE[i % len(PALETTE)]
        v = series[label]
        text = (f"{label}: n={len(v)}, mean {v.mean():.2f} m, median {np.median(v):.2f} m"
                if len(v) else f"{label}: no matched object")
        fig.bars(lo, width / k, c, colour, None)
        fig.add_legend(text, colour)
        if len(v):
            # A darker shade of the series colour, so the line shows over its own bars.
            fig.vline(float(np.median(v)), tuple(int(c * 0.45) for c in colour), None)
    if any(len(v) for v in series.values()):
        fig.add_legend("median (vertical line)", (60, 60, 60), "line")
    return fig.save(path)


def pr_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: Path,
              title: str = "Precision / recall") -> Path:
    """Precision against recall; curves: label -> (recall (n,), precision (n,))."""
    fig = Figure(title, "recall", "precision", (0.0, 1.02), (0.0, 1.05))
    for i, (label, (recall, precision)) in enumerate(curves.items()):
        recall, precision = np.asarray(recall, float), np.asarray(precision, float)
        # Start the staircase at recall 0 with the first precision, as AP integrates it.
        if len(recall):
            recall = np.concatenate([[0.0], recall])
            precision = np.concatenate([[precision[0]], precision])
        fig.line(recall, precision, PALETTE[i % len(PALETTE)], label)
    return fig.save(path)


def error_map(true_lat: np.ndarray, true_lon: np.ndarray, pred_lat: np.ndarray,
              pred_lon: np.ndarray, pairs: np.ndarray, path: Path,
              true_difficult: np.ndarray | None = None,
              title: str = "Predicted vs true objects") -> Path:
    """True (circles) and predicted (crosses) objects in metres east/north of their centre,
    with an arrow from each matched prediction to its true object.

    true_* (T,), pred_* (P,) degrees; pairs (M, 2): (prediction index, true index).
    """
    lats = np.concatenate([np.atleast_1d(true_lat), np.atleast_1d(pred_lat)]).astype(float)
    lons = np.concatenate([np.atleast_1d(true_lon), np.atleast_1d(pred_lon)]).astype(float)
    frame = LocalFrame.around(lats, lons) if len(lats) else LocalFrame(0.0, 0.0)
    te, tn = (np.asarray(a, dtype=float).reshape(-1) for a in frame.to_local(true_lat, true_lon))
    pe, pn = (np.asarray(a, dtype=float).reshape(-1) for a in frame.to_local(pred_lat, pred_lon))
    xlim = padded_range(np.concatenate([te, pe]), min_span=10.0)
    ylim = padded_range(np.concatenate([tn, pn]), min_span=10.0)
    fig = Figure(title, "east (m)", "north (m)", xlim, ylim, equal_aspect=True)
    difficult = (np.zeros(len(te), dtype=bool) if true_difficult is None
                 else np.asarray(true_difficult, dtype=bool).reshape(-1))
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    n_easy = int((~difficult).sum())
    fig.markers(te[~difficult], tn[~difficult], PALETTE[2], f"true object ({n_easy})",
                cv2.MARKER_SQUARE, 9)
    if difficult.any():
        fig.markers(te[difficult], tn[difficult], (150, 150, 150),
                    f"true, difficult ({int(difficult.sum())})", cv2.MARKER_SQUARE, 9)
    fig.markers(pe, pn, PALETTE[1], f"predicted ({len(pe)})", cv2.MARKER_TILTED_CROSS, 10)
    if len(pairs):
        fig.segments(np.column_stack([pe[pairs[:, 0]], pn[pairs[:, 0]]]),
                     np.column_stack([te[pairs[:, 1]], tn[pairs[:, 1]]]), BLACK,
                     f"error vector ({len(pairs)})")
    return fig.save(path)


def matched_pairs(pred_true: np.ndarray, status: np.ndarray, include: Sequence[int] = (1,)
                  ) -> np.ndarray:
    """(M, 2) (prediction, true) index pairs of a matching whose status is in include."""
    pred_true = np.asarray(pred_true, dtype=int)
    keep = np.isin(np.asarray(status), list(include)) & (pred_true >= 0)
    idx = np.flatnonzero(keep)
    return np.column_stack([idx, pred_true[idx]])
