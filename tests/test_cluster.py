"""Clustering edge scores into objects: connected components vs cannot-link."""

from __future__ import annotations

import numpy as np
import pytest

from geograph_cli.clustering.scene import (
    cannot_link_clusters,
    cluster_detections,
    connected_component_clusters,
)


def _scores(n: int, edges: dict[tuple[int, int], float]) -> np.ndarray:
    s = np.zeros((n, n))
    for (i, j), v in edges.items():
        s[i, j] = s[j, i] = v
    return s


def _partition(labels: np.ndarray) -> set[frozenset[int]]:
    return {frozenset(np.flatnonzero(labels == k).tolist()) for k in np.unique(labels)}


# Two trees A and B seen in views 0 and 1: A = {0 (v0), 2 (v1)}, B = {1 (v0), 3 (v1)};
# one wrong edge 2-1 chains them under connected components.
CHAIN = _scores(4, {(0, 2): 0.9, (1, 3): 0.9, (2, 1): 0.6, (0, 3): 0.2})
CHAIN_VIEWS = np.array([0, 0, 1, 1])


def test_connected_components_chain_through_one_wrong_edge() -> None:
    labels = connected_component_clusters(CHAIN)
    assert _partition(labels) == {frozenset({0, 1, 2, 3})}


def test_cannot_link_splits_the_chain() -> None:
    labels = cannot_link_clusters(CHAIN, CHAIN_VIEWS)
    assert _partition(labels) == {frozenset({0, 2}), frozenset({1, 3})}
    assert labels.tolist() == [0, 1, 0, 1]  # numbered by first appearance


def test_cannot_link_uses_average_linkage() -> None:
    # 0,1,2 from three views match strongly; 3 (a fourth view) matches 1 well but 0 and 2
    # badly: components would chain it in, the average link (0.35) keeps it out.
    s = _scores(4, {(0, 1): 0.95, (0, 2): 0.9, (1, 2): 0.9, (1, 3): 0.85, (0, 3): 0.1,
                    (2, 3): 0.1})
    views = np.array([0, 1, 2, 3])
    assert _partition(connected_component_clusters(s)) == {frozenset({0, 1, 2, 3})}
    assert _partition(cannot_link_clusters(s, views)) == {frozenset({0, 1, 2}), frozenset({3})}


def test_cannot_link_greedy_order_respects_views() -> None:
    # the strongest edge 1-3 goes first; 0 and 3 share view 0, so 0 pairs with 2 instead.
    s = _scores(4, {(0, 1): 0.95, (0, 2): 0.9, (1, 2): 0.9, (1, 3): 0.97})
    views = np.array([0, 1, 2, 0])
    labels = cannot_link_clusters(s, views)
    assert _partition(labels) == {frozenset({1, 3}), frozenset({0, 2})}
    for k in np.unique(labels):
        members = views[labels == k]
        assert len(members) == len(set(members.tolist()))


def test_thresholds_and_singletons() -> None:
    s = _scores(3, {(0, 1): 0.49, (1, 2): 0.5})
    assert _partition(connected_component_clusters(s)) == {frozenset({0}), frozenset({1, 2})}
    assert _partition(cannot_link_clusters(s, np.arange(3))) == {frozenset({0}), frozenset({1, 2})}
    assert connected_component_clusters(np.zeros((0, 0))).shape == (0,)
    assert cannot_link_clusters(np.zeros((0, 0)), np.zeros(0)).shape == (0,)


def test_random_scores_cannot_link_is_a_refinement_without_view_clashes() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = 12
        s = rng.random((n, n))
        s = (s + s.T) / 2
        views = rng.integers(0, 4, n)
        cc = connected_component_clusters(s, 0.7)
        cl = cannot_link_clusters(s, views, 0.7)
        for k in np.unique(cl):
            members = np.flatnonzero(cl == k)
            assert len(set(views[members].tolist())) == len(members)
            assert len(set(cc[members].tolist())) == 1  # inside one CC component


def test_dispatch_and_bad_input() -> None:
    assert cluster_detections(CHAIN, CHAIN_VIEWS, "cc").tolist() == [0, 0, 0, 0]
    assert cluster_detections(CHAIN, CHAIN_VIEWS, "cannot_link").tolist() == [0, 1, 0, 1]
    with pytest.raises(ValueError, match="cluster method"):
        cluster_detections(CHAIN, CHAIN_VIEWS, "kmeans")
    with pytest.raises(ValueError, match="square"):
        connected_component_clusters(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="entries"):
        cannot_link_clusters(CHAIN, np.zeros(3))
