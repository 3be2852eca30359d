"""Re-ID mAP and edge P/R/F1: small scenes computed by hand."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geograph_cli.metrics.reid import (
    edge_prf,
    ranked_average_precision,
    reid_map,
    reid_metrics,
    scene_edges,
)


def scores_from(n: int, edges: dict[tuple[int, int], float], rest: float = 0.1) -> np.ndarray:
    s = np.full((n, n), rest)
    for (i, j), v in edges.items():
        s[i, j] = s[j, i] = v
    np.fill_diagonal(s, 1.0)  # the diagonal must not matter
    return s


def test_perfect_scene_has_ap_one() -> None:
    # views 0,0,1,1; objects A,B,A,B
    s = scores_from(4, {(0, 2): 0.9, (1, 3): 0.8, (0, 3): 0.3, (1, 2): 0.2})
    edges = scene_edges(s, [0, 1, 0, 1], [0, 0, 1, 1])
    assert edges.pairs.tolist() == [[0, 2], [0, 3], [1, 2], [1, 3]]  # cross-view only
    assert edges.n_positive == 2
    assert edges.is_tp.tolist() == [True, False, False, True]
    assert reid_map([edges]) == pytest.approx(1.0)


def test_one_wrong_edge_above_threshold_spoils_both_objects_edges() -> None:
    s = scores_from(4, {(0, 2): 0.9, (1, 3): 0.8, (0, 3): 0.6, (1, 2): 0.2})
    edges = scene_edges(s, [0, 1, 0, 1], [0, 0, 1, 1])
    assert not edges.is_tp.any()
    assert reid_map([edges]) == 0.0


def test_hand_computed_ap_with_contamination_and_sub_threshold_positive() -> None:
    # views 0,0,1,1,2,2; objects A,B,A,B,A,C. Same-object cross-view pairs: (0,2), (0,4),
    # (2,4) for A and (1,3) for B: 4 positives. (3,5) = 0.6 links B to C: detections 3 and
    # 5 are contaminated, so (1,3) is a false positive. (2,4) scores 0.4, below the
    # threshold, but its detections are clean: a true positive lower in the ranking.
    s = scores_from(6, {(0, 2): 0.9, (1, 3): 0.8, (0, 4): 0.7, (3, 5): 0.6, (2, 4): 0.4})
    edges = scene_edges(s, [0, 1, 0, 1, 0, 2], [0, 0, 1, 1, 2, 2])
    assert len(edges.scores) == 12 and edges.n_positive == 4
    # Ranking: TP, FP, TP, FP, TP, then 7 FP tied at 0.1.
    # P/R after each cut: (1, .25) (.5, .25) (2/3, .5) (.5, .5) (.6, .75) (5/12, .75).
    expected = 0.25 * 1.0 + 0.25 * (2 / 3) + 0.25 * 0.6
    assert reid_map([edges]) == pytest.approx(expected)
    prf = edge_prf([edges], 0.5)
    assert (prf.n_tp, prf.n_fp, prf.n_fn) == (3, 1, 1)
    assert prf.precision == pytest.approx(0.75) and prf.f1 == pytest.approx(0.75)


def test_same_view_edges_count_for_contamination_but_are_not_ranked() -> None:
    # An edge inside view 0 between A and B (0.7) would merge them: both are contaminated.
    s = scores_from(4, {(0, 2): 0.9, (1, 3): 0.8, (0, 1): 0.7})
    edges = scene_edges(s, [0, 1, 0, 1], [0, 0, 1, 1])
    assert not edges.is_tp.any()
    all_pairs = scene_edges(s, [0, 1, 0, 1], [0, 0, 1, 1], cross_view_only=False)
    assert len(all_pairs.scores) == 6


def test_false_detections_are_never_the_same_object() -> None:
    # Detections 2 and 3 match no true object; an edge between them is wrong and taints
    # only them.
    s = scores_from(4, {(0, 1): 0.9, (2, 3): 0.95})
    edges = scene_edges(s, [5, 5, -1, -1], [0, 1, 0, 1])
    assert edges.n_positive == 1
    tp = {tuple(p): t for p, t in zip(edges.pairs.tolist(), edges.is_tp, strict=True)}
    assert tp[(0, 1)] and not tp[(2, 3)]
    # Ranking: FP (0.95), TP (0.9), then FPs: AP = 1 * 0.5.
    assert reid_map([edges]) == pytest.approx(0.5)


def test_tied_scores_are_evaluated_together() -> None:
    # One TP and one FP tied: whatever their order, precision at the cut is 1/2.
    assert ranked_average_precision([0.7, 0.7], [True, False], 1) == pytest.approx(0.5)
    assert ranked_average_precision([0.7, 0.7], [False, True], 1) == pytest.approx(0.5)
    assert ranked_average_precision([0.9, 0.7], [False, True], 1) == pytest.approx(0.5)
    assert ranked_average_precision([0.9, 0.7], [True, False], 1) == pytest.approx(1.0)


def test_pooled_versus_mean_over_scenes_and_scenes_without_positives() -> None:
    good = scene_edges(scores_from(2, {(0, 1): 0.9}), [0, 0], [0, 1])
    bad = scene_edges(scores_from(4, {(0, 1): 0.2, (2, 3): 0.9, (0, 3): 0.1}),
                      [0, 0, 1, 2], [0, 1, 0, 1])
    empty = scene_edges(scores_from(2, {(0, 1): 0.9}), [0, 1], [0, 1])  # no positive
    assert good.n_positive == 1 and bad.n_positive == 1 and empty.n_positive == 0
    assert np.isnan(reid_map([empty]))
    assert reid_map([bad]) == pytest.approx(0.5)  # FP at 0.9, then TP at 0.2
    assert reid_map([good, bad, empty], pooled=False) == pytest.approx(0.75)
    # Pooled ranking: at 0.9 three tied edges (good TP, bad FP, empty FP): P 1/3, R 1/2;
    # at 0.2 the bad scene's TP: P 2/4, R 1. The envelope lifts the first step to 1/2.
    pooled = reid_map([good, bad, empty])
    assert pooled == pytest.approx(0.5 * 0.5 + 0.5 * 0.5)
    metrics = reid_metrics([good, bad, empty])
    assert metrics.n_scenes == 3 and metrics.n_positive == 2
    assert metrics.to_dict()["map"] == pytest.approx(pooled)


def test_asymmetric_scores_are_averaged_and_shapes_checked() -> None:
    s = np.array([[0.0, 1.0], [0.2, 0.0]])
    edges = scene_edges(s, [0, 0], [0, 1])
    assert edges.scores.tolist() == pytest.approx([0.6])
    with pytest.raises(ValueError, match="do not agree"):
        scene_edges(np.zeros((3, 3)), [0, 0], [0, 1])
    with pytest.raises(ValueError, match="non-finite"):
        scene_edges(np.full((2, 2), np.nan), [0, 0], [0, 1])
    one = scene_edges(np.zeros((1, 1)), [0], [0])
    assert len(one.scores) == 0 and one.n_positive == 0
    assert edge_prf([one]).f1 == 0.0


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 10), st.integers(0, 2**31 - 1))
def test_oracle_scores_give_ap_one_and_relabelling_changes_nothing(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    obj = rng.integers(-1, 3, n)
    view = rng.integers(0, 4, n)
    same = (obj[:, None] == obj[None, :]) & (obj[:, None] >= 0)
    oracle = scene_edges(same.astype(float), obj, view)
    if oracle.n_positive:
        assert reid_map([oracle]) == pytest.approx(1.0)
        assert edge_prf([oracle]).f1 == pytest.approx(1.0)
    noisy = np.clip(same + rng.normal(0, 0.4, (n, n)), 0, 1)
    base = scene_edges(noisy, obj, view)
    perm = rng.permutation(n)
    shuffled = scene_edges(noisy[np.ix_(perm, perm)], obj[perm], view[perm])
    assert shuffled.n_positive == base.n_positive
    assert int(shuffled.is_tp.sum()) == int(base.is_tp.sum())
    if base.n_positive:
        assert reid_map([shuffled]) == pytest.approx(reid_map([base]))
        assert 0.0 <= reid_map([base]) <= 1.0
