"""Re-identification metrics: re-ID mAP (paper section 4.3) and edge P/R/F1 (Table 2).

The paper: "we consider as true positives correctly predicted edges between a pair of
detections with no other edge connections to different objects in the scene. Otherwise
we consider them as false positives." Made precise here, per scene:

- Inputs: ``edge_scores`` (N, N) in [0, 1] (symmetrised as (S + S^T) / 2, diagonal
  unused); ``det_object`` (N,): the true object each detection was matched to, -1 for a
  detection that matches no true object; ``det_view`` (N,): the image of each detection.
- Two detections are the *same object* iff both object ids are equal and not -1 (a
  detection of nothing is the same as nothing, not even another detection of nothing).
- A detection is *contaminated* iff it has a predicted edge (score >= ``threshold``, 0.5 as
  at inference) to any detection, in any view, that is not the same object: after
  thresholding and connected components such an edge would merge it with another object.
- Candidate edges are pairs i < j in *different views* (``cross_view_only``, the default):
  the paper measures re-identification across views, and after NMS one image holds at most
  one box per object, so same-view pairs would only add easy negatives.
- A candidate edge is a true positive iff its two detections are the same object and
  neither is contaminated; every other candidate edge is a false positive.
- Candidates are ranked by score; the number of positives is the number of candidate
  pairs that are the same object (so a same-object pair that is contaminated, or that
  involves a detection the detector missed, costs recall).
- AP is the all-point interpolated area under precision/recall. Tied scores cannot be
  ordered, so precision and recall are taken only after the last edge of each tie.

mAP over a split is *pooled*: every scene's candidate edges go into one ranking with the
summed positives. Scenes hold a handful of pairs (about two objects in four views), so a
per-scene AP is undefined for scenes without a positive and swings between 0 and 1 for
scenes with one; pooling weighs every edge equally, as detection mAP over a dataset does.
The mean of per-scene APs (scenes with positives only) is reported beside it. With one
object class AP and mAP coincide.

Edge P/R/F1 (the paper's Table 2, pairs of ground-truth crops) is plain edge
classification at the threshold: predicted edges are candidates with score >= threshold,
TP = predicted edges between the same object, FN = same-object candidates not predicted;
no contamination rule.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from geograph_cli.metrics.curves import average_precision


@dataclass(frozen=True)
class SceneEdges:
    """The candidate edges of one scene: pairs (E, 2), scores (E,), same_object (E,),
    is_tp (E,) under the contamination rule, and n_positive = same-object candidates."""

    pairs: np.ndarray
    scores: np.ndarray
    same_object: np.ndarray
    is_tp: np.ndarray
    n_positive: int


@dataclass(frozen=True)
class EdgePRF:
    """Edge classification counts and precision / recall / F1 at a threshold."""

    threshold: float
    n_tp: int
    n_fp: int
    n_fn: int
    precision: float
    recall: float
    f1: float

    def to_dict(self) -> dict[str, float | int]:
        return {"threshold": self.threshold, "tp": self.n_tp, "fp": self.n_fp,
                "fn": self.n_fn, "precision": self.precision, "recall": self.recall,
                "f1": self.f1}


@dataclass(frozen=True)
class ReidMetrics:
    """Pooled re-ID mAP, the mean of per-scene APs, and edge P/R/F1, over a split."""

    map_pooled: float
    map_scene_mean: float
    edges: EdgePRF
    n_scenes: int
    n_candidates: int
    n_positive: int

    def to_dict(self) -> dict[str, object]:
        return {"map": self.map_pooled, "map_scene_mean": self.map_scene_mean,
                "edges": self.edges.to_dict(), "n_scenes": self.n_scenes,
                "n_candidates": self.n_candidates, "n_positive": self.n_positive}


def scene_edges(edge_scores: np.ndarray, det_object: np.ndarray, det_view: np.ndarray,
                threshold: float = 0.5, cross_view_only: bool = True) -> SceneEdges:
    """Candidate edges of one scene labelled by the contamination rule (module docstring)."""
    scores = np.asarray(edge_scores, dtype=float)
    obj = np.asarray(det_object).reshape(-1)
    view = np.asarray(det_view).reshape(-1)
    n = len(obj)
    if scores.shape != (n, n) or len(view) != n:
        raise ValueError(f"edge_scores {scores.shape}, det_object ({n},) and det_view "
                         f"({len(view)},) do not agree")
    if n and not np.all(np.isfinite(scores)):
        raise ValueError("edge_scores contains non-finite values")
    scores = (scores + scores.T) / 2.0
    same = (obj[:, None] == obj[None, :]) & (obj[:, None] >= 0)
    off_diagonal = ~np.eye(n, dtype=bool)
    contaminated = np.any((scores >= threshold) & ~same & off_diagonal, axis=1)
    i, j = np.triu_indices(n, k=1)
    if cross_view_only:
        keep = view[i] != view[j]
        i, j = i[keep], j[keep]
    same_ij = same[i, j]
    is_tp = same_ij & ~contaminated[i] & ~contaminated[j]
    return SceneEdges(np.column_stack([i, j]), scores[i, j], same_ij, is_tp,
                      int(same_ij.sum()))


def ranked_average_precision(scores: np.ndarray, is_tp: np.ndarray, n_positive: int) -> float:
    """All-point AP of edges ranked by score, ties evaluated together; nan if no positive."""
    if n_positive <= 0:
        return float("nan")
    scores = np.asarray(scores, dtype=float).reshape(-1)
    is_tp = np.asarray(is_tp, dtype=bool).reshape(-1)
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    scores, is_tp = scores[order], is_tp[order]
    tp = np.cumsum(is_tp)
    # Last index of each run of equal scores: the only places a threshold can cut.
    cut = np.flatnonzero(np.append(np.diff(scores) != 0, True))
    tp_at = tp[cut]
    precision = tp_at / (cut + 1)
    recall = tp_at / n_positive
    return average_precision(recall, precision)


def _pool(scenes: Sequence[SceneEdges]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    if not scenes:
        return np.zeros(0), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool), 0
    return (np.concatenate([s.scores for s in scenes]),
            np.concatenate([s.is_tp for s in scenes]),
            np.concatenate([s.same_object for s in scenes]),
            sum(s.n_positive for s in scenes))


def reid_map(scenes: Iterable[SceneEdges], pooled: bool = True) -> float:
    """Re-ID mAP over scenes: pooled ranking (default) or mean of per-scene APs."""
    scenes = list(scenes)
    if pooled:
        scores, is_tp, _, n_pos = _pool(scenes)
        return ranked_average_precision(scores, is_tp, n_pos)
    aps = [ranked_average_precision(s.scores, s.is_tp, s.n_positive)
           for s in scenes if s.n_positive > 0]
    return float(np.mean(aps)) if aps else float("nan")


def edge_prf(scenes: Iterable[SceneEdges], threshold: float = 0.5) -> EdgePRF:
    """Same-object edge classification at the threshold, counts pooled over scenes."""
    scores, _, same, _ = _pool(list(scenes))
    predicted = scores >= threshold
    tp = int(np.sum(predicted & same))
    fp = int(np.sum(predicted & ~same))
    fn = int(np.sum(~predicted & same))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return EdgePRF(float(threshold), tp, fp, fn, precision, recall, f1)


def reid_metrics(scenes: Iterable[SceneEdges], threshold: float = 0.5) -> ReidMetrics:
    """Every re-ID figure over a split of scenes built with scene_edges."""
    scenes = list(scenes)
    return ReidMetrics(reid_map(scenes, pooled=True), reid_map(scenes, pooled=False),
                       edge_prf(scenes, threshold), len(scenes),
                       sum(len(s.scores) for s in scenes),
                       sum(s.n_positive for s in scenes))
