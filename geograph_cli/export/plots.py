"""Figures for a person, drawn with matplotlib (Agg, no display): PNGs of eval and train.

The figures of ``geograph eval --plots``:

- ``error_histogram``: geo-localisation errors (metres) of the matched objects, with each
  series' median as a vertical line;
- ``pr_curves``: precision against recall, one curve per label;
- ``error_map``: true and predicted objects in a local east/north frame (metres, equal
  scale) with an error vector from each matched prediction to its true object;
- ``objects_per_true``: how many predicted objects hold the detections of each true
  object (1 is ideal; more: duplicates), a bar per method.

``training_curves`` draws ``RUN/curves.png`` from a run's log rows (``train`` writes it
after every run): the training losses and the validation metrics per epoch.

Every figure is its own ``matplotlib.figure.Figure`` (never pyplot's global state, so
figures from threads or a long process do not leak), saved to memory and written to a
temporary file beside the target, then renamed: an interrupted run never leaves half an
image.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.errors import RunError
from geograph_cli.files import write_bytes_atomically
from geograph_cli.geometry import LocalFrame

# A colour-blind-safe palette (Okabe-Ito), as hex.
PALETTE = ("#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#f0e442")
SIZE_IN = (9.0, 6.2)  # figure size in inches; at DPI 100: 900 x 620 pixels
DPI = 100


def new_figure(size_in: tuple[float, float] = SIZE_IN) -> tuple[Any, Any]:
    """A (Figure, Axes) pair on the Agg canvas, independent of pyplot."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.grid(True, color="#e4e4e4", linewidth=0.8)
    ax.set_axisbelow(True)
    return fig, ax


def save_figure(fig: Any, path: Path) -> Path:
    """Render fig as PNG and write it atomically; RunError if it cannot be written."""
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    try:
        write_bytes_atomically(path, buffer.getvalue())
    except OSError as exc:
        raise RunError(f"could not write {path}: {exc.strerror or exc}") from exc
    return path


def error_histogram(errors_m: Mapping[str, np.ndarray], path: Path,
                    title: str = "Geo-localisation error of matched objects",
                    bin_m: float | None = None) -> Path:
    """Histogram of errors (metres) per label, side by side in shared bins; errors above
    the 99th percentile of all fall into the last bin; a series' median as a line."""
    series = {k: np.asarray(v, dtype=float)[np.isfinite(np.asarray(v, dtype=float))]
              for k, v in errors_m.items()}
    everything = np.concatenate([*series.values(), np.zeros(0)])
    top = max(float(np.percentile(everything, 99)) if len(everything) else 1.0, 1e-3)
    from matplotlib.ticker import MaxNLocator

    width = bin_m or float(MaxNLocator(nbins=12, steps=[1, 2, 5, 10]).tick_values(0, top)[1])
    edges = np.arange(0.0, top + width, width)
    if len(edges) < 2:
        edges = np.array([0.0, width])
    fig, ax = new_figure()
    data = [np.clip(v, 0, edges[-1] - 1e-9) for v in series.values()]
    colours = [PALETTE[i % len(PALETTE)] for i in range(len(series))]
    labels = [f"{k}: n={len(v)}, mean {v.mean():.2f} m, median {np.median(v):.2f} m"
              if len(v) else f"{k}: no matched object" for k, v in series.items()]
    if any(len(d) for d in data):
        ax.hist([d for d in data], bins=edges, color=colours, label=labels, rwidth=0.9)
        for v, colour in zip(series.values(), colours, strict=True):
            if len(v):
                ax.axvline(float(np.median(v)), color=colour, linestyle="--", linewidth=1.2)
        ax.plot([], [], color="#444444", linestyle="--", label="median")
    else:
        for label, colour in zip(labels, colours, strict=True):
            ax.bar([], [], color=colour, label=label)
    ax.set_xlim(0.0, float(edges[-1]))
    ax.set(title=title, xlabel="error (m)", ylabel="objects")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="upper right", fontsize=9)
    return save_figure(fig, path)


def pr_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], path: Path,
              title: str = "Precision / recall") -> Path:
    """Precision against recall; curves: label -> (recall (n,), precision (n,))."""
    fig, ax = new_figure()
    for i, (label, (recall, precision)) in enumerate(curves.items()):
        recall, precision = np.asarray(recall, float), np.asarray(precision, float)
        # Start the staircase at recall 0 with the first precision, as AP integrates it.
        if len(recall):
            recall = np.concatenate([[0.0], recall])
            precision = np.concatenate([[precision[0]], precision])
        ax.plot(recall, precision, color=PALETTE[i % len(PALETTE)], linewidth=2,
                drawstyle="steps-post", label=label)
    ax.set(title=title, xlabel="recall", ylabel="precision", xlim=(0.0, 1.02),
           ylim=(0.0, 1.05))
    if curves:
        ax.legend(loc="lower left", fontsize=9)
    return save_figure(fig, path)


def error_map(true_lat: np.ndarray, true_lon: np.ndarray, pred_lat: np.ndarray,
              pred_lon: np.ndarray, pairs: np.ndarray, path: Path,
              true_difficult: np.ndarray | None = None,
              title: str = "Predicted vs true objects") -> Path:
    """True (squares) and predicted (crosses) objects in metres east/north of their centre,
    with an arrow from each matched prediction to its true object.

    true_* (T,), pred_* (P,) degrees; pairs (M, 2): (prediction index, true index).
    """
    lats = np.concatenate([np.atleast_1d(true_lat), np.atleast_1d(pred_lat)]).astype(float)
    lons = np.concatenate([np.atleast_1d(true_lon), np.atleast_1d(pred_lon)]).astype(float)
    frame = LocalFrame.around(lats, lons) if len(lats) else LocalFrame(0.0, 0.0)
    te, tn = (np.asarray(a, dtype=float).reshape(-1) for a in frame.to_local(true_lat, true_lon))
    pe, pn = (np.asarray(a, dtype=float).reshape(-1) for a in frame.to_local(pred_lat, pred_lon))
    difficult = (np.zeros(len(te), dtype=bool) if true_difficult is None
                 else np.asarray(true_difficult, dtype=bool).reshape(-1))
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    fig, ax = new_figure()
    n_easy = int((~difficult).sum())
    ax.scatter(te[~difficult], tn[~difficult], marker="s", s=36, facecolors="none",
               edgecolors=PALETTE[2], linewidths=1.5, label=f"true object ({n_easy})")
    if difficult.any():
        ax.scatter(te[difficult], tn[difficult], marker="s", s=36, facecolors="none",
                   edgecolors="#999999", linewidths=1.5,
                   label=f"true, difficult ({int(difficult.sum())})")
    ax.scatter(pe, pn, marker="x", s=36, color=PALETTE[1], linewidths=1.5,
               label=f"predicted ({len(pe)})")
    if len(pairs):
        start = np.column_stack([pe[pairs[:, 0]], pn[pairs[:, 0]]])
        end = np.column_stack([te[pairs[:, 1]], tn[pairs[:, 1]]])
        ax.quiver(start[:, 0], start[:, 1], *(end - start).T, angles="xy", scale_units="xy",
                  scale=1.0, width=0.0025, color="black")
        ax.plot([], [], color="black", label=f"error vector ({len(pairs)})")
    everything_e, everything_n = np.concatenate([te, pe]), np.concatenate([tn, pn])
    if len(everything_e) == 0 or np.ptp(everything_e) + np.ptp(everything_n) < 1.0:
        centre_e = float(everything_e.mean()) if len(everything_e) else 0.0
        centre_n = float(everything_n.mean()) if len(everything_n) else 0.0
        ax.set_xlim(centre_e - 5, centre_e + 5)
        ax.set_ylim(centre_n - 5, centre_n + 5)
    ax.set_aspect("equal", adjustable="datalim")  # a metre is as long east as north
    ax.set(title=title, xlabel="east (m)", ylabel="north (m)")
    ax.legend(loc="upper right", fontsize=9)
    return save_figure(fig, path)


def objects_per_true(counts: Mapping[str, np.ndarray], path: Path,
                     title: str = "Predicted objects per true object") -> Path:
    """Bars of how many true objects are split into 0, 1, 2, ... predicted objects, one
    series per label; counts: label -> (T,) predicted objects of each true object."""
    series = {k: np.asarray(v, dtype=int).reshape(-1) for k, v in counts.items()}
    top = max([int(v.max()) for v in series.values() if len(v)] + [1])
    values = np.arange(0, top + 1)
    fig, ax = new_figure()
    k = max(len(series), 1)
    width = 0.8 / k
    for i, (label, v) in enumerate(series.items()):
        tally = np.bincount(v, minlength=len(values))[:len(values)] if len(v) else \
            np.zeros(len(values), dtype=int)
        mean = f"{v.mean():.2f}" if len(v) else "n/a"
        ax.bar(values + (i - (k - 1) / 2) * width, tally, width=width,
               color=PALETTE[i % len(PALETTE)], label=f"{label} (mean {mean})")
    ax.set_xticks(values)
    ax.set(title=title, xlabel="predicted objects holding its detections (1 is ideal)",
           ylabel="true objects")
    if series:
        ax.legend(loc="upper right", fontsize=9)
    return save_figure(fig, path)


# Log columns drawn by training_curves: (panel title, [(column, label)]).
CURVE_PANELS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("training loss", (("train_total", "total"), ("train_det", "detection"),
                       ("train_det_cls", "class"), ("train_det_box", "box"),
                       ("train_reid", "re-ID"), ("train_geo", "geo"))),
    ("validation: detection and grouping", (("val_det_map", "detection mAP@0.5"),
                                            ("val_reid_map", "re-ID mAP"),
                                            ("val_edge_f1", "edge F1"),
                                            ("val_cluster_f1", "group F1"))),
    ("validation: geo error (m)", (("val_geo_mae_m", "mean"), ("val_geo_median_m", "median"),
                                   ("val_geo_p90_m", "p90"))),
)


def _number(value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return math.nan
    return number if math.isfinite(number) else math.nan


def training_curves(rows: Sequence[Mapping[str, Any]], path: Path,
                    title: str = "Training curves") -> Path:
    """The losses and validation metrics of a run's log rows (one per epoch) against the
    epoch, in up to three panels; a panel none of whose columns has a number is left out.
    Raises ValueError for no rows."""
    if not rows:
        raise ValueError("no log rows to draw")
    epochs = np.array([_number(r.get("epoch", i + 1)) for i, r in enumerate(rows)])
    panels = []
    for name, columns in CURVE_PANELS:
        lines = [(label, np.array([_number(r.get(col)) for r in rows]))
                 for col, label in columns]
        lines = [(label, y) for label, y in lines if np.isfinite(y).any()]
        if lines:
            panels.append((name, lines))
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    n = max(len(panels), 1)
    fig = Figure(figsize=(5.0 * n, 4.2), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, (name, lines) in zip(axes, panels, strict=False):
        for i, (label, y) in enumerate(lines):
            ok = np.isfinite(y) & np.isfinite(epochs)
            ax.plot(epochs[ok], y[ok], marker="o", markersize=3, linewidth=1.6,
                    color=PALETTE[i % len(PALETTE)], label=label)
        ax.set(title=name, xlabel="epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(True, color="#e4e4e4", linewidth=0.8)
        ax.legend(fontsize=8)
    if not panels:
        axes[0].text(0.5, 0.5, "no numeric columns in the log", ha="center",
                     transform=axes[0].transAxes)
    fig.suptitle(title)
    return save_figure(fig, path)


def matched_pairs(pred_true: np.ndarray, status: np.ndarray, include: Sequence[int] = (1,)
                  ) -> np.ndarray:
    """(M, 2) (prediction, true) index pairs of a matching whose status is in include."""
    pred_true = np.asarray(pred_true, dtype=int)
    keep = np.isin(np.asarray(status), list(include)) & (pred_true >= 0)
    idx = np.flatnonzero(keep)
    return np.column_stack([idx, pred_true[idx]])
