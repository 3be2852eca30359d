"""Map matching metrics: hand-built cases with known answers (distances in metres)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geograph_cli.geometry import LocalFrame, haversine_m
from geograph_cli.metrics.geo import (
    FP,
    IGNORED,
    TP,
    error_stats,
    map_metrics,
    match_greedy,
    near_any,
    paired_error,
    precision_recall_curve,
)

FRAME = LocalFrame(34.1478, -118.1445)  # Pasadena


def geo(points_en: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) metres around FRAME -> (lat, lon) degrees."""
    en = np.asarray(points_en, dtype=float).reshape(-1, 2)
    return FRAME.to_geo(en[:, 0], en[:, 1])


def match(pred_en, scores, true_en, difficult=None, max_dist=4.0):
    plat, plon = geo(pred_en)
    tlat, tlon = geo(true_en)
    return match_greedy(plat, plon, scores, tlat, tlon, difficult, max_dist)


def test_simple_tp_fp_fn_and_distances() -> None:
    m = match([(1, 0), (50, 50)], [0.9, 0.8], [(0, 0), (20, 0)])
    assert m.pred_status.tolist() == [TP, FP]
    assert m.pred_true.tolist() == [0, -1]
    # Haversine on the sphere vs the WGS84 local frame: equal to a few parts per thousand.
    assert m.distance_m[0] == pytest.approx(1.0, rel=0.01)
    assert (m.n_tp, m.n_fp, m.n_fn) == (1, 1, 1)


def test_higher_score_takes_the_nearest_truth_first() -> None:
    # Both predictions are nearest to truth 0; the higher score (index 1) wins it and the
    # other falls back to truth 1 which is still in range.
    m = match([(0.5, 0), (1.0, 0)], [0.2, 0.9], [(0, 0), (3.5, 0)])
    assert m.pred_true.tolist() == [1, 0]
    assert m.pred_status.tolist() == [TP, TP]


def test_equal_scores_break_ties_by_input_order() -> None:
    m = match([(1.0, 0), (0.5, 0)], [0.5, 0.5], [(0, 0)])
    assert m.pred_status.tolist() == [TP, FP]  # the first listed wins, not the nearer one
    m2 = match([(0.5, 0), (1.0, 0)], [0.5, 0.5], [(0, 0)])
    assert m2.pred_status.tolist() == [TP, FP]
    assert m2.distance_m[0] == pytest.approx(0.5, rel=0.01)


def test_prediction_equidistant_to_two_truths_takes_the_lower_index() -> None:
    # Longitudes exactly representable in binary, so both distances are bit-identical.
    step = 2.0**-16  # degrees, about 1.5 m at this latitude
    lat, lon = np.array([34.0]), np.array([-118.0])
    for true_lon in ([-118.0 + step, -118.0 - step], [-118.0 - step, -118.0 + step]):
        m = match_greedy(lat, lon, [1.0], [34.0, 34.0], true_lon, max_dist_m=4.0)
        d = haversine_m(34.0, -118.0, np.array([34.0, 34.0]), np.array(true_lon))
        assert d[0] == d[1]
        assert m.pred_true.tolist() == [0]
        assert m.n_fn == 1


def test_one_prediction_per_truth_and_distance_inclusive() -> None:
    m = match([(0, 0), (0, 0.1)], [0.9, 0.8], [(0, 3.9)], max_dist=4.0)
    assert m.pred_status.tolist() == [TP, FP]
    exact = match_greedy([34.0], [-118.0], [1.0], [34.0], [-118.0 + 2.0**-16],
                         max_dist_m=float(haversine_m(34.0, -118.0, 34.0, -118.0 + 2.0**-16)))
    assert exact.pred_status.tolist() == [TP]  # a match at exactly max_dist_m counts
    far = match([(0, 0)], [1.0], [(0, 4.2)], max_dist=4.0)
    assert far.pred_status.tolist() == [FP] and far.n_fn == 1


def test_difficult_objects_are_ignored_in_precision_and_recall() -> None:
    # truth 0 difficult: the prediction on it is neither TP nor FP, and so is a duplicate
    # on it; truth 1 (normal) is missed.
    m = match([(0, 0), (0, 0.5), (30, 0)], [0.9, 0.8, 0.7], [(0, 0.2), (60, 0)],
              difficult=[True, False])
    assert m.pred_status.tolist() == [IGNORED, IGNORED, FP]
    assert (m.n_tp, m.n_fp, m.n_fn) == (0, 1, 1)
    metrics = map_metrics(*geo([(0, 0), (0, 0.5), (30, 0)]), [0.9, 0.8, 0.7],
                          *geo([(0, 0.2), (60, 0)]), [True, False], thresholds=(4,))
    t = metrics.at(4)
    assert (t.precision, t.recall, t.f1) == (0.0, 0.0, 0.0)
    assert metrics.n_difficult == 1


def test_duplicate_on_a_normal_object_is_a_false_positive() -> None:
    m = match([(0, 0), (0, 0.5)], [0.9, 0.8], [(0, 0.2)], difficult=[False])
    assert m.pred_status.tolist() == [TP, FP]


def test_empty_prediction_and_empty_truth() -> None:
    none = np.zeros(0)
    tlat, tlon = geo([(0, 0), (10, 0)])
    m = match_greedy(none, none, none, tlat, tlon)
    assert (m.n_tp, m.n_fp, m.n_fn) == (0, 0, 2)
    metrics = map_metrics(none, none, none, tlat, tlon)
    assert all(t.precision == 0 and t.recall == 0 and t.f1 == 0 for t in metrics.thresholds)
    assert metrics.error.n == 0 and np.isnan(metrics.error.mean_m)
    plat, plon = geo([(0, 0)])
    m = match_greedy(plat, plon, [1.0], none, none)
    assert (m.n_tp, m.n_fp, m.n_fn) == (0, 1, 0)


def test_single_view_objects_score_like_any_other_prediction() -> None:
    # A map object seen in one view only is still a prediction; a low score puts it last,
    # so it cannot steal a truth from a multi-view object in range.
    m = match([(0, 0.5), (0, 1.0)], [1.0, 2.0], [(0, 0)])
    assert m.pred_status.tolist() == [FP, TP]


def test_map_metrics_thresholds_and_error_stats() -> None:
    pred = [(1, 0), (0, 103), (0, 206)]
    true = [(0, 0), (0, 100), (0, 200), (0, 300)]
    metrics = map_metrics(*geo(pred), [3, 2, 1], *geo(true), thresholds=(2, 4, 8))
    assert [t.n_tp for t in metrics.thresholds] == [1, 2, 3]
    assert metrics.at(2).precision == pytest.approx(1 / 3)
    assert metrics.at(8).recall == pytest.approx(3 / 4)
    assert metrics.at(8).f1 == pytest.approx(2 * 1 * 0.75 / 1.75)
    assert metrics.at(8).average_precision == pytest.approx(0.75)  # 3 TPs in a row, R 3/4
    assert metrics.at(2).average_precision == pytest.approx(0.25)  # TP first, then 2 FPs
    assert metrics.error.n == 2
    assert metrics.error.mean_m == pytest.approx(2.0, rel=0.01)  # (1 + 3) / 2 at 4 m
    assert metrics.to_dict()["thresholds"][0]["tp"] == 1
    with pytest.raises(KeyError):
        metrics.at(5)


def test_error_stats_and_paired_error() -> None:
    s = error_stats(np.arange(1, 11, dtype=float))
    assert (s.n, s.mean_m, s.median_m) == (10, 5.5, 5.5)
    assert s.p90_m == pytest.approx(9.1)
    plat, plon = geo([(3, 4)])
    tlat, tlon = geo([(0, 0)])
    assert paired_error(plat, plon, tlat, tlon).mean_m == pytest.approx(5.0, rel=0.01)
    assert float(haversine_m(plat, plon, tlat, tlon)[0]) == pytest.approx(5.0, rel=0.01)


def test_precision_recall_curve_by_score() -> None:
    pred = [(0, 0), (50, 0), (0, 100)]
    true = [(0, 0), (0, 100)]
    scores = np.array([0.9, 0.8, 0.7])
    m = match(pred, scores, true)
    curve = precision_recall_curve(m, scores)
    assert curve.precision.tolist() == pytest.approx([1.0, 0.5, 2 / 3])
    assert curve.recall.tolist() == pytest.approx([0.5, 0.5, 1.0])
    assert curve.average_precision == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        match_greedy([0.0], [0.0], [1.0, 2.0], [0.0], [0.0])
    with pytest.raises(ValueError, match="positive"):
        match_greedy([0.0], [0.0], [1.0], [0.0], [0.0], max_dist_m=0)
    with pytest.raises(ValueError, match="non-finite"):
        match_greedy([np.nan], [0.0], [1.0], [0.0], [0.0])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 12), st.integers(0, 12), st.integers(0, 2**31 - 1),
       st.sampled_from([2.0, 4.0, 8.0]))
def test_counts_are_consistent_for_random_maps(n_pred: int, n_true: int, seed: int,
                                               max_dist: float) -> None:
    rng = np.random.default_rng(seed)
    pred = rng.uniform(0, 30, (n_pred, 2))
    true = rng.uniform(0, 30, (n_true, 2))
    difficult = rng.random(n_true) < 0.2
    scores = rng.integers(0, 3, n_pred).astype(float)  # many ties
    m = match(pred, scores, true, difficult, max_dist)
    ignored = int(np.sum(m.pred_status == IGNORED))
    assert m.n_tp + m.n_fp + ignored == n_pred
    assert m.n_tp + m.n_fn == int(np.sum(~difficult))
    taken = m.pred_true[m.pred_true >= 0]
    assert len(set(taken.tolist())) == len(taken)  # one prediction per true object
    assert np.all(m.distance_m[m.pred_true >= 0] <= max_dist)
    # A prediction is a false positive only if no true object is within range of it.
    for p in np.flatnonzero(m.pred_status == FP):
        free = m.true_pred < 0
        plat, plon = geo(pred[p:p + 1])
        tlat, tlon = geo(true)
        d = haversine_m(plat, plon, tlat, tlon)
        assert not np.any((d <= max_dist) & (free | difficult))


def test_duplicates_count_true_objects_claimed_by_two_or_more_predictions() -> None:
    from geograph_cli.metrics.geo import count_duplicates

    frame = LocalFrame(34.15, -118.14)
    t_lat, t_lon = frame.to_geo(np.array([0.0, 20.0, 40.0]), np.array([0.0, 0.0, 0.0]))
    # Two predictions on tree 0 (1 m and 3 m off), one on tree 1, one 6 m from tree 2.
    p_lat, p_lon = frame.to_geo(np.array([1.0, -3.0, 20.5, 46.0]), np.zeros(4))
    assert count_duplicates(p_lat, p_lon, t_lat, t_lon, max_dist_m=4.0) == 1
    assert count_duplicates(p_lat, p_lon, t_lat, t_lon, max_dist_m=2.0) == 0
    assert count_duplicates(p_lat, p_lon, t_lat, t_lon, np.array([True, False, False]),
                            max_dist_m=4.0) == 0
    m = map_metrics(p_lat, p_lon, np.ones(4), t_lat, t_lon)
    assert m.duplicates == 1 and np.isclose(m.objects_per_true, 4 / 3)
    assert m.to_dict()["duplicates"] == 1


def test_with_classes_a_prediction_takes_only_its_own_class() -> None:
    from geograph_cli.metrics.geo import count_duplicates

    # A tree (class 0) at the origin, a pole (class 1) 1 m north, an unlabelled place
    # (class -1, difficult) 50 m east.
    tlat, tlon = geo([(0, 0), (0, 1), (50, 0)])
    difficult = np.array([False, False, True])
    true_class = np.array([0, 1, -1])
    # A pole 0.2 m from the tree, a tree on the unlabelled place, a second pole by the first.
    plat, plon = geo([(0, 0.2), (50, 0.5), (0, 1.5)])
    scores = np.array([0.9, 0.8, 0.7])
    blind = match_greedy(plat, plon, scores, tlat, tlon, difficult, 4.0)
    assert blind.pred_true.tolist() == [0, 2, 1]  # the nearest, whatever its class
    by_class = match_greedy(plat, plon, scores, tlat, tlon, difficult, 4.0,
                            np.array([1, 0, 1]), true_class)
    assert by_class.pred_true.tolist() == [1, 2, -1]
    assert by_class.pred_status.tolist() == [TP, IGNORED, FP]
    assert by_class.true_pred.tolist() == [-1, 0, 1]  # the tree is missed
    # Both poles lie within 4 m of the pole: one duplicate; class-blind, the nearer
    # true object of the first is the tree, so none.
    assert count_duplicates(plat, plon, tlat, tlon, difficult, 4.0,
                            np.array([1, 0, 1]), true_class) == 1
    assert count_duplicates(plat, plon, tlat, tlon, difficult, 4.0) == 0
    m = map_metrics(plat, plon, scores, tlat, tlon, difficult, (4.0,), 4.0,
                    np.array([1, 0, 1]), true_class)
    assert (m.at(4.0).n_tp, m.at(4.0).n_fp, m.at(4.0).n_fn) == (1, 1, 1)


def test_class_codes_come_in_pairs_of_the_right_length() -> None:
    plat, plon = geo([(0, 0)])
    with pytest.raises(ValueError, match="both pred_class and true_class"):
        match_greedy(plat, plon, [1.0], plat, plon, pred_class=np.array([0]))
    with pytest.raises(ValueError, match="class codes for 2 predictions"):
        match_greedy(plat, plon, [1.0], plat, plon, pred_class=np.array([0, 0]),
                     true_class=np.array([0]))


def test_near_any_is_within_the_radius_of_some_point() -> None:
    frame = LocalFrame.around(np.array([34.15]), np.array([-118.15]))
    lat, lon = frame.to_geo(np.array([0.0, 10.0, 100.0]), np.array([0.0, 0.0, 0.0]))
    to_lat, to_lon = frame.to_geo(np.array([3.9, 104.5]), np.array([0.0, 0.0]))
    assert near_any(lat, lon, to_lat, to_lon, 4.0).tolist() == [True, False, False]
    assert near_any(lat, lon, to_lat, to_lon, 4.6).tolist() == [True, False, True]
    assert near_any(lat, lon, np.zeros(0), np.zeros(0), 4.0).tolist() == [False] * 3
