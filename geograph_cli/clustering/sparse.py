"""Global clustering of a sparse graph of scored detection pairs, with cannot-link.

Input: N detections, E scored pairs (i, j, p) with p a same-object probability, and the
image of every detection. Output: an object id per detection (N,), 0..k-1 in order of
first appearance. Never a dense N x N matrix: memory and time grow with E (O(E log E)).
"""

from __future__ import annotations

import heapq

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

SPARSE_CLUSTER_METHODS = ("cannot_link", "cc")


def renumber(labels: np.ndarray) -> np.ndarray:
    """Object ids 0..k-1 in order of first appearance, (N,) int64."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return np.zeros(0, dtype=np.int64)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first))
    return order[inverse.reshape(-1)].astype(np.int64)


def _check_edges(n: int, edge_i: np.ndarray, edge_j: np.ndarray, edge_p: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i = np.asarray(edge_i, dtype=np.int64).reshape(-1)
    j = np.asarray(edge_j, dtype=np.int64).reshape(-1)
    p = np.asarray(edge_p, dtype=np.float64).reshape(-1)
    if not (len(i) == len(j) == len(p)):
        raise ValueError(f"edge arrays differ in length: {len(i)}, {len(j)}, {len(p)}")
    if len(i) and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n):
        raise ValueError(f"edge endpoints must lie in 0..{n - 1}")
    return i, j, p


def sparse_connected_components(n: int, edge_i: np.ndarray, edge_j: np.ndarray,
                                edge_p: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Pairs with p >= threshold linked; each connected component is one object, (N,)."""
    i, j, p = _check_edges(n, edge_i, edge_j, edge_p)
    keep = p >= threshold
    graph = coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(n, n))
    _, labels = connected_components(graph.tocsr(), directed=False)
    return renumber(labels)


def sparse_cannot_link(n: int, edge_i: np.ndarray, edge_j: np.ndarray, edge_p: np.ndarray,
                       det_image: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Average-linkage merging over the scored pairs that never joins two detections of one
    image, (N,) object ids.

    Two clusters merge when the mean p of the scored pairs between them is the highest of
    all cluster pairs, at least `threshold`, and their images are disjoint. Unscored pairs
    do not count (they are neither evidence for nor against). Each step merges the smaller
    neighbour map into the larger one, and stale heap entries are skipped, so the work is
    O(E log E). Ties break on the lower cluster ids, so the result is deterministic.
    """
    i, j, p = _check_edges(n, edge_i, edge_j, edge_p)
    image = np.asarray(det_image, dtype=np.int64).reshape(-1)
    if image.shape[0] != n:
        raise ValueError(f"det_image has {image.shape[0]} entries for {n} detections")
    parent = np.arange(n)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    ok = (lo != hi) & (image[lo] != image[hi])
    lo, hi, p = lo[ok], hi[ok], p[ok]
    # Clusters never span two components of the strong (p >= threshold) pairs: a merge
    # needs a mean >= threshold, so at least one strong pair between the two sides. Pairs
    # across components, and detections with no strong pair, can be left out.
    strong = p >= threshold
    graph = coo_matrix((np.ones(int(strong.sum())), (lo[strong], hi[strong])), shape=(n, n))
    _, component = connected_components(graph.tocsr(), directed=False)
    inside = component[lo] == component[hi]
    lo, hi, p = lo[inside], hi[inside], p[inside]
    # One entry per pair: repeated pairs are summed (as evidence from several sources).
    key = lo * n + hi
    uniq, inverse = np.unique(key, return_inverse=True)
    sums = np.bincount(inverse, weights=p)
    counts = np.bincount(inverse).astype(np.float64)
    lo_u, hi_u = uniq // n, uniq % n
    # neighbours[a][b] = [sum of p, number of scored pairs]; one list shared by both ends.
    neighbours: list[dict[int, list[float]] | None] = [None] * n
    heap: list[tuple[float, int, int]] = []
    for a, b, s, c in zip(lo_u.tolist(), hi_u.tolist(), sums.tolist(), counts.tolist(),
                          strict=True):
        entry = [s, c]
        if neighbours[a] is None:
            neighbours[a] = {}
        if neighbours[b] is None:
            neighbours[b] = {}
        neighbours[a][b] = entry  # type: ignore[index]
        neighbours[b][a] = entry  # type: ignore[index]
        if s / c >= threshold:
            heap.append((-s / c, a, b))
    heapq.heapify(heap)
    images: list[set[int] | None] = [None] * n
    while heap:
        neg_mean, a, b = heapq.heappop(heap)
        if parent[a] != a or parent[b] != b:
            continue
        na = neighbours[a]
        entry = None if na is None else na.get(b)
        if entry is None or entry[0] / entry[1] != -neg_mean:
            continue  # stale: the pair's mean changed or a side was merged away
        img_a = images[a] if images[a] is not None else {int(image[a])}
        img_b = images[b] if images[b] is not None else {int(image[b])}
        if img_a & img_b:
            # Images only grow, so these two can never merge: forget their pair.
            del neighbours[a][b]  # type: ignore[index]
            del neighbours[b][a]  # type: ignore[index]
            continue
        big, small = (a, b) if len(neighbours[a]) >= len(neighbours[b]) else (b, a)  # type: ignore[arg-type]
        nb, ns = neighbours[big], neighbours[small]
        assert nb is not None and ns is not None
        del nb[small]
        del ns[big]
        for c, e in ns.items():
            nc = neighbours[c]
            assert nc is not None
            del nc[small]
            mine = nb.get(c)
            if mine is None:
                nb[c] = e
                nc[big] = e
                mine = e
            else:
                mine[0] += e[0]
                mine[1] += e[1]
            mean = mine[0] / mine[1]
            if mean >= threshold:
                heapq.heappush(heap, (-mean, min(big, c), max(big, c)))
        neighbours[small] = None
        if len(img_a) < len(img_b):
            img_a, img_b = img_b, img_a
        img_a |= img_b
        images[big] = img_a
        images[small] = None
        parent[small] = big
    # Resolve chains of merged roots.
    roots = parent.copy()
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            break
        roots = nxt
    return renumber(roots)


def cluster_sparse(n: int, edge_i: np.ndarray, edge_j: np.ndarray, edge_p: np.ndarray,
                   det_image: np.ndarray, method: str = "cannot_link",
                   threshold: float = 0.5) -> np.ndarray:
    """Object id per detection (N,) with the chosen method ('cannot_link' or 'cc')."""
    if method == "cannot_link":
        return sparse_cannot_link(n, edge_i, edge_j, edge_p, det_image, threshold)
    if method == "cc":
        return sparse_connected_components(n, edge_i, edge_j, edge_p, threshold)
    raise ValueError(f"cluster method must be one of {SPARSE_CLUSTER_METHODS}, got {method!r}")
