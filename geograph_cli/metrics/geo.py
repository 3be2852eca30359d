"""Geo-localisation metrics: matching predicted map objects to true ones on the ground.

Two families of figures, all distances haversine metres with R = 6,371,000 m (paper eq. 5):

- the error of matched objects (mean absolute distance, the paper's "geo-localisation
  error", plus median and 90th percentile);
- map precision / recall / F1 at a distance threshold (2, 4 and 8 m by default), with the
  greedy protocol of the Pasadena urban-trees evaluation (Wegner et al.).

Greedy protocol, exactly:

1. Predictions are visited in decreasing score. Equal scores keep their input order (a
   stable sort), so the result never depends on the sort implementation.
2. Each prediction takes the nearest *unmatched* true object within ``max_dist_m``
   (difficult or not). Two true objects at exactly the same distance: the lower index wins.
3. A prediction that took a non-difficult object is a true positive. One that took a
   difficult object is ignored (neither TP nor FP). One that found no unmatched object in
   range is ignored if a difficult object lies in range (a duplicate on an object we do not
   score, as in PASCAL VOC), and is otherwise a false positive.
4. Recall counts only non-difficult true objects: FN = non-difficult objects left unmatched.

With classes (``pred_class`` and ``true_class``, integer codes), a prediction only takes a
true object of its own class; a true object of class code -1 (a place where some object
stands unlabelled) is taken by any class. Without them every prediction may take any
true object, as in the single-class Pasadena protocol.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.geometry import LocalFrame, haversine_m
from geograph_cli.metrics.curves import average_precision

TP, FP, IGNORED = 1, 0, -1

# The local frame is exact for distances from its centre only; over a city (a few km) other
# distances differ by far less than this factor, so KD-tree candidates use a padded radius
# and the haversine distance makes the final decision.
_RADIUS_PAD = 1.01


@dataclass(frozen=True)
class Matching:
    """The outcome of greedy matching of P predictions to T true objects.

    pred_status (P,): TP (1), FP (0) or IGNORED (-1); pred_true (P,): index of the true
    object each prediction took, -1 if none; distance_m (P,): distance to it (nan if none);
    true_pred (T,): index of the prediction that took each true object, -1 if none;
    true_difficult (T,): the difficult flags used.
    """

    pred_status: np.ndarray
    pred_true: np.ndarray
    distance_m: np.ndarray
    true_pred: np.ndarray
    true_difficult: np.ndarray
    max_dist_m: float

    @property
    def n_tp(self) -> int:
        return int(np.sum(self.pred_status == TP))

    @property
    def n_fp(self) -> int:
        return int(np.sum(self.pred_status == FP))

    @property
    def n_fn(self) -> int:
        return int(np.sum((self.true_pred < 0) & ~self.true_difficult))

    @property
    def tp_distances_m(self) -> np.ndarray:
        """Distances (metres) of the true-positive matches, in prediction order."""
        return self.distance_m[self.pred_status == TP]


@dataclass(frozen=True)
class ErrorStats:
    """Distance statistics in metres over n matched objects (nan when n == 0)."""

    n: int
    mean_m: float
    median_m: float
    p90_m: float

    def to_dict(self) -> dict[str, float | int]:
        return {"n": self.n, "mean_m": self.mean_m, "median_m": self.median_m,
                "p90_m": self.p90_m}


@dataclass(frozen=True)
class ThresholdMetrics:
    """Precision, recall and F1 of the map at one distance threshold (metres), and the
    average precision of the predictions ranked by score (nan when not computed)."""

    max_dist_m: float
    n_tp: int
    n_fp: int
    n_fn: int
    precision: float
    recall: float
    f1: float
    average_precision: float = float("nan")

    def to_dict(self) -> dict[str, float | int]:
        return {"max_dist_m": self.max_dist_m, "tp": self.n_tp, "fp": self.n_fp,
                "fn": self.n_fn, "precision": self.precision, "recall": self.recall,
                "f1": self.f1, "ap": self.average_precision}


@dataclass(frozen=True)
class MapMetrics:
    """Per-threshold P/R/F1 plus the error of the matches at ``error_max_dist_m``."""

    thresholds: tuple[ThresholdMetrics, ...]
    error: ErrorStats
    error_max_dist_m: float
    n_pred: int
    n_true: int
    n_difficult: int
    duplicates: int = 0
    duplicate_max_dist_m: float = 4.0

    @property
    def objects_per_true(self) -> float:
        """Predicted objects per non-difficult true object (1 is ideal; above, duplicates
        or false objects; below, misses)."""
        return _ratio(self.n_pred, self.n_true - self.n_difficult)

    def at(self, max_dist_m: float) -> ThresholdMetrics:
        """The figures at one of the evaluated thresholds."""
        for t in self.thresholds:
            if np.isclose(t.max_dist_m, max_dist_m):
                return t
        raise KeyError(f"threshold {max_dist_m} m was not evaluated")

    def to_dict(self) -> dict[str, object]:
        return {"n_pred": self.n_pred, "n_true": self.n_true, "n_difficult": self.n_difficult,
                "objects_per_true": self.objects_per_true, "duplicates": self.duplicates,
                "duplicate_max_dist_m": self.duplicate_max_dist_m,
                "thresholds": [t.to_dict() for t in self.thresholds],
                "error_max_dist_m": self.error_max_dist_m, "error": self.error.to_dict()}


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall after each scored (non-ignored) prediction, in score order.

    scores, precision, recall: (K,); average_precision: all-point interpolated area.
    """

    scores: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    average_precision: float


# The bounds of a coordinate by the end of its name: the readers (evaluation.map) skip rows
# outside them, so a value beyond them here is a caller's bug, said plainly rather than
# as a projection failing further on.
_DEGREE_LIMITS = {"lat": 90.0, "lon": 180.0}


def _as_1d(name: str, values: np.ndarray | Sequence[float], dtype: type = float) -> np.ndarray:
    arr = np.asarray(values, dtype=dtype).reshape(-1)
    if dtype is float and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    limit = _DEGREE_LIMITS.get(name.rsplit("_", 1)[-1])
    if limit is not None and len(arr) and float(np.max(np.abs(arr))) > limit:
        raise ValueError(f"{name} holds values outside -{limit:g}..{limit:g} degrees")
    return arr


def _check_same_length(**arrays: np.ndarray) -> None:
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"arrays differ in length: {lengths}")


def _ratio(num: float, den: float) -> float:
    return float(num) / den if den > 0 else 0.0


def _class_codes(pred_class: np.ndarray | None, true_class: np.ndarray | None,
                 n_pred: int, n_true: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The class codes as (P,), (T,) int arrays, or None when matching ignores class."""
    if pred_class is None and true_class is None:
        return None
    if pred_class is None or true_class is None:
        raise ValueError("give both pred_class and true_class, or neither")
    pred = np.asarray(pred_class, dtype=np.int64).reshape(-1)
    true = np.asarray(true_class, dtype=np.int64).reshape(-1)
    if len(pred) != n_pred or len(true) != n_true:
        raise ValueError(f"class codes for {len(pred)} predictions and {len(true)} true "
                         f"objects, not {n_pred} and {n_true}")
    return pred, true


def match_greedy(pred_lat: np.ndarray, pred_lon: np.ndarray, pred_score: np.ndarray,
                 true_lat: np.ndarray, true_lon: np.ndarray,
                 true_difficult: np.ndarray | None = None,
                 max_dist_m: float = 4.0, pred_class: np.ndarray | None = None,
                 true_class: np.ndarray | None = None) -> Matching:
    """Greedy score-order matching of predictions to true objects (module docstring).

    pred_* (P,), true_* (T,): degrees; pred_score (P,): higher is more confident;
    true_difficult (T,) bool, default all False; max_dist_m: metres, inclusive;
    pred_class (P,) and true_class (T,): integer class codes (-1 on a true object: any
    class), both or neither.
    """
    pred_lat, pred_lon = _as_1d("pred_lat", pred_lat), _as_1d("pred_lon", pred_lon)
    pred_score = _as_1d("pred_score", pred_score)
    true_lat, true_lon = _as_1d("true_lat", true_lat), _as_1d("true_lon", true_lon)
    difficult = (np.zeros(len(true_lat), dtype=bool) if true_difficult is None
                 else np.asarray(true_difficult, dtype=bool).reshape(-1))
    _check_same_length(pred_lat=pred_lat, pred_lon=pred_lon, pred_score=pred_score)
    _check_same_length(true_lat=true_lat, true_lon=true_lon, true_difficult=difficult)
    if not max_dist_m > 0:
        raise ValueError(f"max_dist_m must be positive (got {max_dist_m})")
    n_pred, n_true = len(pred_lat), len(true_lat)
    classes = _class_codes(pred_class, true_class, n_pred, n_true)
    status = np.full(n_pred, FP, dtype=int)
    pred_true = np.full(n_pred, -1, dtype=int)
    distance = np.full(n_pred, np.nan)
    true_pred = np.full(n_true, -1, dtype=int)
    if n_pred == 0 or n_true == 0:
        return Matching(status, pred_true, distance, true_pred, difficult, float(max_dist_m))

    frame = LocalFrame.around(np.concatenate([pred_lat, true_lat]),
                              np.concatenate([pred_lon, true_lon]))
    pe, pn = frame.to_local(pred_lat, pred_lon)
    te, tn = frame.to_local(true_lat, true_lon)
    tree = cKDTree(np.column_stack([te, tn]))
    near = tree.query_ball_point(np.column_stack([pe, pn]), r=max_dist_m * _RADIUS_PAD + 0.01)

    order = np.argsort(-pred_score, kind="stable")
    for p in order:
        cand = np.asarray(sorted(near[p]), dtype=int)
        if classes is not None and len(cand):
            of_class = classes[1][cand]
            cand = cand[(of_class == classes[0][p]) | (of_class < 0)]
        if len(cand) == 0:
            continue
        d = haversine_m(pred_lat[p], pred_lon[p], true_lat[cand], true_lon[cand])
        in_range = d <= max_dist_m
        cand, d = cand[in_range], d[in_range]
        free = true_pred[cand] < 0
        if np.any(free):
            # argmin returns the first minimum and cand is ascending: lower index wins ties.
            k = int(np.argmin(np.where(free, d, np.inf)))
            t = int(cand[k])
            true_pred[t] = p
            pred_true[p] = t
            distance[p] = d[k]
            status[p] = IGNORED if difficult[t] else TP
        elif np.any(difficult[cand]):
            status[p] = IGNORED
    return Matching(status, pred_true, distance, true_pred, difficult, float(max_dist_m))


def error_stats(distances_m: np.ndarray) -> ErrorStats:
    """Mean, median and 90th percentile of distances (metres); nan for an empty input."""
    d = np.asarray(distances_m, dtype=float).reshape(-1)
    if len(d) == 0:
        return ErrorStats(0, float("nan"), float("nan"), float("nan"))
    return ErrorStats(len(d), float(np.mean(d)), float(np.median(d)),
                      float(np.percentile(d, 90)))


def paired_error(pred_lat: np.ndarray, pred_lon: np.ndarray,
                 true_lat: np.ndarray, true_lon: np.ndarray) -> ErrorStats:
    """Error stats of predictions already paired with their true objects (paper eq. 5).

    All inputs (M,) degrees; element k of pred is compared with element k of true.
    """
    pred_lat, pred_lon = _as_1d("pred_lat", pred_lat), _as_1d("pred_lon", pred_lon)
    true_lat, true_lon = _as_1d("true_lat", true_lat), _as_1d("true_lon", true_lon)
    _check_same_length(pred_lat=pred_lat, pred_lon=pred_lon, true_lat=true_lat,
                       true_lon=true_lon)
    return error_stats(haversine_m(pred_lat, pred_lon, true_lat, true_lon))


def threshold_metrics(matching: Matching, pred_score: np.ndarray | None = None
                      ) -> ThresholdMetrics:
    """Precision = TP / (TP + FP), recall = TP / non-difficult true objects, and F1.

    With pred_score (P,) the average precision by score is filled in as well.
    """
    tp, fp, fn = matching.n_tp, matching.n_fp, matching.n_fn
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    f1 = _ratio(2 * precision * recall, precision + recall)
    ap = (float("nan") if pred_score is None
          else precision_recall_curve(matching, pred_score).average_precision)
    return ThresholdMetrics(matching.max_dist_m, tp, fp, fn, precision, recall, f1, ap)


def map_metrics(pred_lat: np.ndarray, pred_lon: np.ndarray, pred_score: np.ndarray,
                true_lat: np.ndarray, true_lon: np.ndarray,
                true_difficult: np.ndarray | None = None,
                thresholds: Sequence[float] = (2.0, 4.0, 8.0),
                max_dist: float = 4.0, pred_class: np.ndarray | None = None,
                true_class: np.ndarray | None = None) -> MapMetrics:
    """P/R/F1 (and AP by score) of a predicted map at each threshold (metres), and the
    error at ``max_dist``; with class codes (match_greedy) objects match within a class.

    The error stats are over the true-positive matches made with threshold ``max_dist``.
    """
    per_threshold = tuple(
        threshold_metrics(match_greedy(pred_lat, pred_lon, pred_score, true_lat, true_lon,
                                       true_difficult, float(t), pred_class, true_class),
                          pred_score)
        for t in thresholds)
    at_max = match_greedy(pred_lat, pred_lon, pred_score, true_lat, true_lon, true_difficult,
                          float(max_dist), pred_class, true_class)
    return MapMetrics(per_threshold, error_stats(at_max.tp_distances_m), float(max_dist),
                      len(np.atleast_1d(pred_lat)), len(at_max.true_difficult),
                      int(np.sum(at_max.true_difficult)),
                      count_duplicates(pred_lat, pred_lon, true_lat, true_lon, true_difficult,
                                       float(max_dist), pred_class, true_class),
                      float(max_dist))


def count_duplicates(pred_lat: np.ndarray, pred_lon: np.ndarray, true_lat: np.ndarray,
                     true_lon: np.ndarray, true_difficult: np.ndarray | None = None,
                     max_dist_m: float = 4.0, pred_class: np.ndarray | None = None,
                     true_class: np.ndarray | None = None) -> int:
    """True (non-difficult) objects that are the nearest true object (of the prediction's
    class, with class codes as match_greedy) of two or more predictions within max_dist_m
    (haversine): the map's duplicates, in one number."""
    pred_lat, pred_lon = _as_1d("pred_lat", pred_lat), _as_1d("pred_lon", pred_lon)
    true_lat, true_lon = _as_1d("true_lat", true_lat), _as_1d("true_lon", true_lon)
    if len(pred_lat) == 0 or len(true_lat) == 0:
        return 0
    difficult = np.zeros(len(true_lat), bool) if true_difficult is None \
        else _as_1d("true_difficult", true_difficult, bool)
    classes = _class_codes(pred_class, true_class, len(pred_lat), len(true_lat))
    if classes is not None:
        # Each non-difficult true object has one class, so per-class counts add up.
        total = 0
        for code in np.unique(classes[0]):
            p = classes[0] == code
            t = (classes[1] == code) | (classes[1] < 0)
            total += count_duplicates(pred_lat[p], pred_lon[p], true_lat[t], true_lon[t],
                                      difficult[t], max_dist_m)
        return total
    frame = LocalFrame.around(np.concatenate([pred_lat, true_lat]),
                              np.concatenate([pred_lon, true_lon]))
    pe, pn = frame.to_local(pred_lat, pred_lon)
    te, tn = frame.to_local(true_lat, true_lon)
    tree = cKDTree(np.column_stack([np.atleast_1d(te), np.atleast_1d(tn)]))
    dist, nearest = tree.query(np.column_stack([np.atleast_1d(pe), np.atleast_1d(pn)]),
                               distance_upper_bound=max_dist_m * _RADIUS_PAD + 0.01)
    found = np.isfinite(dist)
    near = nearest[found]
    exact = haversine_m(pred_lat[found], pred_lon[found], true_lat[near], true_lon[near])
    near = near[(exact <= max_dist_m) & ~difficult[near]]
    return int(np.sum(np.bincount(near, minlength=len(true_lat)) >= 2))


def near_any(lat: np.ndarray, lon: np.ndarray, to_lat: np.ndarray, to_lon: np.ndarray,
             radius_m: float) -> np.ndarray:
    """(len(lat),) bool: whether each point lies within radius_m (haversine metres) of any
    point of (to_lat, to_lon); candidates from a KD-tree in a local frame, as matching."""
    lat, lon = _as_1d("lat", lat), _as_1d("lon", lon)
    to_lat, to_lon = _as_1d("to_lat", to_lat), _as_1d("to_lon", to_lon)
    out = np.zeros(len(lat), dtype=bool)
    if len(lat) == 0 or len(to_lat) == 0:
        return out
    frame = LocalFrame.around(np.concatenate([lat, to_lat]), np.concatenate([lon, to_lon]))
    te, tn = frame.to_local(to_lat, to_lon)
    pe, pn = frame.to_local(lat, lon)
    tree = cKDTree(np.column_stack([np.atleast_1d(te), np.atleast_1d(tn)]))
    near = tree.query_ball_point(np.column_stack([np.atleast_1d(pe), np.atleast_1d(pn)]),
                                 r=radius_m * _RADIUS_PAD + 0.01)
    for i, cand in enumerate(near):
        if cand:
            out[i] = bool(np.min(haversine_m(lat[i], lon[i], to_lat[cand], to_lon[cand]))
                          <= radius_m)
    return out


def precision_recall_curve(matching: Matching, pred_score: np.ndarray) -> PRCurve:
    """Precision/recall as the score threshold falls, for one matching (ignored skipped)."""
    pred_score = _as_1d("pred_score", pred_score)
    order = np.argsort(-pred_score, kind="stable")
    status = matching.pred_status[order]
    kept = status != IGNORED
    status, scores = status[kept], pred_score[order][kept]
    tp = np.cumsum(status == TP)
    fp = np.cumsum(status == FP)
    n_pos = int(np.sum(~matching.true_difficult))
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / n_pos if n_pos > 0 else np.zeros(len(tp))
    return PRCurve(scores, precision, recall, average_precision(recall, precision))
