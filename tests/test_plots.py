"""OpenCV figures: ticks, data-to-pixel mapping, and the three eval PNGs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from geograph_cli.errors import RunError
from geograph_cli.export.plots import (
    PALETTE,
    Figure,
    error_histogram,
    error_map,
    matched_pairs,
    nice_ticks,
    padded_range,
    pr_curves,
)


def test_nice_ticks_known_answers() -> None:
    assert nice_ticks(0, 10).tolist() == [0, 2, 4, 6, 8, 10]
    assert np.allclose(nice_ticks(0, 1.05), [0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert nice_ticks(-47, 112).tolist() == [-40, -20, 0, 20, 40, 60, 80, 100]
    assert nice_ticks(3, 3).tolist() == [3]


def test_padded_range() -> None:
    assert padded_range(np.array([0.0, 10.0]), pad=0.0) == (0.0, 10.0)
    assert padded_range(np.array([np.nan])) == (0.0, 1.0)
    lo, hi = padded_range(np.array([5.0]), min_span=10.0, pad=0.0)
    assert (lo, hi) == (0.0, 10.0)


def test_data_box_corners_and_equal_aspect() -> None:
    fig = Figure("t", "x", "y", (0.0, 10.0), (0.0, 5.0))
    x0, y0, x1, y1 = fig.box
    px = fig.to_px(np.array([0.0, 10.0]), np.array([0.0, 5.0]))
    assert px.tolist() == [[x0, y1], [x1, y0]]  # y grows upwards
    eq = Figure("t", "east", "north", (0.0, 10.0), (0.0, 100.0), equal_aspect=True)
    p = eq.to_px(np.array([0.0, 10.0, 0.0]), np.array([0.0, 0.0, 10.0]))
    # Ten metres east and ten metres north are equally long on screen.
    assert abs(abs(p[1, 0] - p[0, 0]) - abs(p[2, 1] - p[0, 1])) <= 1


def _has_colour(image: np.ndarray, colour: tuple[int, int, int]) -> bool:
    return bool(np.any(np.all(np.abs(image.astype(int) - colour) <= 2, axis=2)))


def test_histogram_pr_and_map_pngs(tmp_path) -> None:
    rng = np.random.default_rng(1)
    h = error_histogram({"a": rng.gamma(2.0, 1.0, 50), "b": np.zeros(0)}, tmp_path / "h.png")
    image = cv2.imread(str(h))
    assert image.shape == (620, 900, 3)
    assert _has_colour(image, PALETTE[0])
    r = np.linspace(0.05, 1.0, 20)
    pr = cv2.imread(str(pr_curves({"x": (r, 1 - r / 2)}, tmp_path / "pr.png")))
    assert _has_colour(pr, PALETTE[0])
    lat = 34.0 + np.arange(5) * 1e-4
    lon = -118.0 + np.zeros(5)
    m = cv2.imread(str(error_map(lat, lon, lat[:3] + 1e-5, lon[:3],
                                 np.array([[0, 0], [1, 1]]), tmp_path / "m.png",
                                 np.array([False, False, False, False, True]))))
    assert _has_colour(m, PALETTE[2]) and _has_colour(m, PALETTE[1])
    assert not list(tmp_path.glob(".*tmp"))  # temporary files renamed away


def test_empty_inputs_still_draw_frames(tmp_path) -> None:
    for path in (error_histogram({"none": np.zeros(0)}, tmp_path / "h.png"),
                 pr_curves({"none": (np.zeros(0), np.zeros(0))}, tmp_path / "p.png"),
                 error_map(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0),
                           np.zeros((0, 2)), tmp_path / "m.png")):
        image = cv2.imread(str(path))
        assert image is not None and image.min() == 0  # black axes and text


def test_matched_pairs_keeps_true_positives() -> None:
    pairs = matched_pairs(np.array([2, -1, 0, 1]), np.array([1, 0, -1, 1]))
    assert pairs.tolist() == [[0, 2], [3, 1]]


def test_unwritable_target_is_a_run_error(tmp_path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunError, match="could not write"):
        error_histogram({"a": np.ones(3)}, tmp_path / "file" / "h.png")
