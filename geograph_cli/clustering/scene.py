"""Edge scores -> objects: connected components, or average linkage with cannot-link.

Input: a symmetric matrix of edge probabilities (n, n) for the detections of one scene;
output: an object id per detection, 0..k-1, numbered in order of first appearance.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

CLUSTER_METHODS = ("cannot_link", "cc")  # the default first


def _renumber(labels: np.ndarray) -> np.ndarray:
    """Object ids 0..k-1 in order of first appearance."""
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inverse].astype(np.int64)


def _check_scores(scores: np.ndarray) -> np.ndarray:
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2 or scores.shape[0] != scores.shape[1]:
        raise ValueError(f"edge scores must be a square (n, n) matrix, got {scores.shape}")
    return scores


def connected_component_clusters(scores: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Edges with score >= threshold linked; each connected component is one object, (n,)."""
    scores = _check_scores(scores)
    n = scores.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    linked = (scores >= threshold) & ~np.eye(n, dtype=bool)
    _, labels = connected_components(csr_matrix(linked | linked.T), directed=False)
    return _renumber(labels)


def cannot_link_clusters(scores: np.ndarray, view: np.ndarray, threshold: float = 0.5
                         ) -> np.ndarray:
    """Greedy average-linkage merging that never puts two detections of one view together.

    Start from singletons; repeatedly merge the two clusters with the highest mean edge
    score between their members, while that mean is >= threshold and the clusters share
    no view. One wrong high edge between two trees then cannot chain them when the other
    views disagree. scores (n, n), view (n,) int -> object ids (n,). O(n^3), n is small.
    """
    scores = _check_scores(scores)
    view = np.asarray(view).reshape(-1)
    n = scores.shape[0]
    if view.shape[0] != n:
        raise ValueError(f"view has {view.shape[0]} entries for {n} detections")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    sym = (scores + scores.T) / 2.0
    link_sum = sym.copy()
    size = np.ones(n)
    views = [{int(v)} for v in view]
    same_view = view[:, None] == view[None, :]
    active = np.ones(n, dtype=bool)
    labels = np.arange(n)
    while True:
        mean = link_sum / np.outer(size, size)
        allowed = ~same_view & active[:, None] & active[None, :]
        np.fill_diagonal(allowed, False)
        if not allowed.any():
            break
        candidate = np.where(allowed, mean, -np.inf)
        i, j = np.unravel_index(np.argmax(candidate), candidate.shape)
        if candidate[i, j] < threshold:
            break
        # Merge j into i: link sums add, views unite, j leaves the pool.
        link_sum[i, :] += link_sum[j, :]
        link_sum[:, i] += link_sum[:, j]
        size[i] += size[j]
        views[i] |= views[j]
        active[j] = False
        labels[labels == j] = i
        shares = np.array([bool(views[i] & views[k]) for k in range(n)])
        same_view[i, :] = shares
        same_view[:, i] = shares
    return _renumber(labels)


def cluster_detections(scores: np.ndarray, view: np.ndarray, method: str = "cc",
                       threshold: float = 0.5) -> np.ndarray:
    """Object id per detection (n,) with the chosen method ('cc' or 'cannot_link')."""
    if method == "cc":
        return connected_component_clusters(scores, threshold)
    if method == "cannot_link":
        return cannot_link_clusters(scores, view, threshold)
    raise ValueError(f"cluster method must be one of {CLUSTER_METHODS}, got {method!r}")
