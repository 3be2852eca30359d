"""matplotlib figures: the eval PNGs and a run's training curves, written atomically."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from geograph_cli.errors import RunError
from geograph_cli.export.plots import (
    PALETTE,
    error_histogram,
    error_map,
    matched_pairs,
    objects_per_true,
    pr_curves,
    training_curves,
)


def _bgr(colour: str) -> tuple[int, int, int]:
    return tuple(int(colour[i:i + 2], 16) for i in (5, 3, 1))


def _count(image: np.ndarray, colour: str, tol: int = 3) -> int:
    return int(np.all(np.abs(image.astype(int) - _bgr(colour)) <= tol, axis=2).sum())


def test_histogram_pr_and_map_pngs(tmp_path) -> None:
    rng = np.random.default_rng(1)
    h = error_histogram({"a": rng.gamma(2.0, 1.0, 50), "b": np.zeros(0)}, tmp_path / "h.png")
    image = cv2.imread(str(h))
    assert image.shape == (620, 900, 3)
    assert _count(image, PALETTE[0]) > 500  # the bars of series a
    r = np.linspace(0.05, 1.0, 20)
    pr = cv2.imread(str(pr_curves({"x": (r, 1 - r / 2)}, tmp_path / "pr.png")))
    assert _count(pr, PALETTE[0]) > 200  # the curve
    lat = 34.0 + np.arange(5) * 1e-4
    lon = -118.0 + np.zeros(5)
    m = cv2.imread(str(error_map(lat, lon, lat[:3] + 1e-5, lon[:3],
                                 np.array([[0, 0], [1, 1]]), tmp_path / "m.png",
                                 np.array([False, False, False, False, True]))))
    assert _count(m, PALETTE[2], tol=10) > 30 and _count(m, PALETTE[1], tol=10) > 30
    assert not list(tmp_path.glob(".*tmp"))  # temporary files renamed away


def test_objects_per_true_bars(tmp_path) -> None:
    path = objects_per_true({"ours": np.array([1, 1, 2, 1]), "geometry": np.array([2, 3])},
                            tmp_path / "o.png")
    image = cv2.imread(str(path))
    assert _count(image, PALETTE[0]) > 300 and _count(image, PALETTE[1]) > 300


def test_empty_inputs_still_draw_frames(tmp_path) -> None:
    for path in (error_histogram({"none": np.zeros(0)}, tmp_path / "h.png"),
                 pr_curves({"none": (np.zeros(0), np.zeros(0))}, tmp_path / "p.png"),
                 error_map(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0),
                           np.zeros((0, 2)), tmp_path / "m.png"),
                 objects_per_true({"none": np.zeros(0)}, tmp_path / "o.png")):
        image = cv2.imread(str(path))
        assert image is not None and image.min() < 60  # dark axes and text


def test_training_curves_from_log_rows(tmp_path) -> None:
    rows = [{"epoch": e, "step": 10 * e, "train_total": 3.0 / e, "train_det": 1.0 / e,
             "val_det_map": 0.2 * e, "val_cluster_f1": math.nan if e == 1 else 0.1 * e,
             "val_geo_mae_m": 5.0 - e, "note": "x"} for e in range(1, 5)]
    path = training_curves(rows, tmp_path / "curves.png")
    image = cv2.imread(str(path))
    assert image.shape == (420, 1500, 3)  # three panels
    assert _count(image, PALETTE[0]) > 200 and _count(image, PALETTE[1]) > 100
    detector_only = [{"epoch": 1, "train_total": 1.0, "val_det_map": 0.1,
                      "val_geo_mae_m": "nan"}]
    two = cv2.imread(str(training_curves(detector_only, tmp_path / "c2.png")))
    assert two.shape == (420, 1000, 3)  # no geo panel: its column has no number
    with pytest.raises(ValueError, match="no log rows"):
        training_curves([], tmp_path / "c3.png")


def test_matched_pairs_keeps_true_positives() -> None:
    pairs = matched_pairs(np.array([2, -1, 0, 1]), np.array([1, 0, -1, 1]))
    assert pairs.tolist() == [[0, 2], [3, 1]]


def test_unwritable_target_is_a_run_error(tmp_path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunError, match="could not write"):
        error_histogram({"a": np.ones(3)}, tmp_path / "file" / "h.png")
