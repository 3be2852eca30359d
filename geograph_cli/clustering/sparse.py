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
    # Merges never cross strong components, so each component is merged on its own, its
    # neighbour maps built just before and dropped just after: the Python objects alive at
    # once are one component's, which keeps the cost per pair flat as a tile grows (one
    # heap over a whole tile's pairs cost twice as much per pair at 4 M pairs as at 90 k).
    pair_component = component[lo_u]
    by_component = np.argsort(pair_component, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_component[by_component])) + 1
    for part in np.split(by_component, bounds):
        _merge_component(lo_u[part], hi_u[part], sums[part], counts[part], parent, image,
                         threshold)
    # Resolve chains of merged roots.
    roots = parent.copy()
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            break
        roots = nxt
    return renumber(roots)


def _merge_component(lo: np.ndarray, hi: np.ndarray, sums: np.ndarray, counts: np.ndarray,
                     parent: np.ndarray, image: np.ndarray, threshold: float) -> None:
    """Average-linkage merges of one strong component, in place on parent (N,): its unique
    pairs lo < hi (K,), with the sum and count of their scores (K,)."""
    # neighbours[a][b] = [sum of p, number of scored pairs]; one list shared by both ends.
    neighbours: dict[int, dict[int, list[float]]] = {}
    heap: list[tuple[float, int, int]] = []
    for a, b, s, c in zip(lo.tolist(), hi.tolist(), sums.tolist(), counts.tolist(),
                          strict=True):
        entry = [s, c]
        neighbours.setdefault(a, {})[b] = entry
        neighbours.setdefault(b, {})[a] = entry
        if s / c >= threshold:
            heap.append((-s / c, a, b))
    heapq.heapify(heap)
    images: dict[int, set[int]] = {}
    while heap:
        neg_mean, a, b = heapq.heappop(heap)
        if parent[a] != a or parent[b] != b:
            continue
        entry = neighbours[a].get(b)
        if entry is None or entry[0] / entry[1] != -neg_mean:
            continue  # stale: the pair's mean changed or a side was merged away
        img_a = images.get(a) or {int(image[a])}
        img_b = images.get(b) or {int(image[b])}
        if img_a & img_b:
            # Images only grow, so these two can never merge: forget their pair.
            del neighbours[a][b]
            del neighbours[b][a]
            continue
        big, small = (a, b) if len(neighbours[a]) >= len(neighbours[b]) else (b, a)
        nb, ns = neighbours[big], neighbours.pop(small)
        del nb[small]
        del ns[big]
        for c, e in ns.items():
            nc = neighbours[c]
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
        if len(img_a) < len(img_b):
            img_a, img_b = img_b, img_a
        img_a |= img_b
        images[big] = img_a
        images.pop(small, None)
        parent[small] = big


def cluster_sparse(n: int, edge_i: np.ndarray, edge_j: np.ndarray, edge_p: np.ndarray,
                   det_image: np.ndarray, method: str = "cannot_link",
                   threshold: float = 0.5) -> np.ndarray:
    """Object id per detection (N,) with the chosen method ('cannot_link' or 'cc')."""
    if method == "cannot_link":
        return sparse_cannot_link(n, edge_i, edge_j, edge_p, det_image, threshold)
    if method == "cc":
        return sparse_connected_components(n, edge_i, edge_j, edge_p, threshold)
    raise ValueError(f"cluster method must be one of {SPARSE_CLUSTER_METHODS}, got {method!r}")
