"""Scene graph construction: node sampling, budgets, G_gt, feature gathering, padding."""

from __future__ import annotations

import torch

from geograph_cli.model.graph import (
    NodeCaps,
    flatten_pyramid,
    gather_node_features,
    gt_edge_targets,
    pad_edges,
    pad_nodes,
    proposal_nodes,
    select_training_nodes,
    select_view_nodes,
)


def _matched(num_anchors: int, assignments: dict[int, int], ignored: tuple[int, ...] = ()
             ) -> torch.Tensor:
    m = torch.full((num_anchors,), -1, dtype=torch.long)
    for a, g in assignments.items():
        m[a] = g
    for a in ignored:
        m[a] = -2
    return m


def test_gt_edges_exactly_from_instance_ids() -> None:
    instance = torch.tensor([5, 7, 5, -1, -1, 7, 9])
    e = gt_edge_targets(instance)
    for i in range(7):
        for j in range(7):
            expected = i != j and instance[i] >= 0 and instance[i] == instance[j]
            assert e[i, j].item() == float(expected)
    assert torch.equal(e, e.T)
    # unlabelled / negative nodes (-1) never link, not even with each other
    assert e[3, 4] == 0 and e[3].sum() == 0 and e[4].sum() == 0


def test_view_nodes_respect_caps_and_skip_ignored() -> None:
    assign = {a: a % 3 for a in range(0, 30)}  # 10 anchors on each of gt 0, 1, 2
    matched = _matched(200, assign, ignored=tuple(range(30, 60)))
    caps = NodeCaps(max_pos_per_object_view=4, max_neg_per_view=7, max_nodes_per_scene=100)
    pos, neg = select_view_nodes(matched, caps, torch.Generator().manual_seed(0))
    assert torch.bincount(matched[pos], minlength=3).tolist() == [4, 4, 4]
    assert neg.numel() == 7 and bool((matched[neg] == -1).all())
    assert not bool(((pos >= 30) & (pos < 60)).any()) and not bool(((neg >= 30) & (neg < 60)).any())


def test_sampling_is_seeded() -> None:
    matched = _matched(500, {a: a % 5 for a in range(100)})
    caps = NodeCaps(2, 10, 64)
    a = select_view_nodes(matched, caps, torch.Generator().manual_seed(3))
    b = select_view_nodes(matched, caps, torch.Generator().manual_seed(3))
    c = select_view_nodes(matched, caps, torch.Generator().manual_seed(4))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_scene_nodes_budget_instances_and_negatives() -> None:
    m0 = _matched(300, {a: a % 4 for a in range(40)})
    m1 = _matched(300, {a: a % 2 for a in range(100, 140)})
    ids = [torch.tensor([10, 11, -1, 12]), torch.tensor([11, 12])]
    caps = NodeCaps(max_pos_per_object_view=5, max_neg_per_view=50, max_nodes_per_scene=40)
    nodes = select_training_nodes([m0, m1], [3, 4], ids, caps, torch.Generator().manual_seed(1))
    assert len(nodes) == 40
    negatives = nodes.gt_index < 0
    assert int(negatives.sum()) >= 40 // 4  # negatives keep a quarter of the budget
    assert bool((nodes.instance[negatives] == -1).all())
    for v, matched, vid in ((3, m0, ids[0]), (4, m1, ids[1])):
        at = (nodes.view == v) & ~negatives
        assert torch.equal(matched[nodes.anchor[at]], nodes.gt_index[at])
        assert torch.equal(vid[nodes.gt_index[at]], nodes.instance[at])
    e = gt_edge_targets(nodes.instance)
    assert e[negatives].sum() == 0 and e[:, negatives].sum() == 0
    # the same instance seen in both views links across views
    i = torch.nonzero((nodes.view == 3) & (nodes.instance == 11))[0, 0]
    j = torch.nonzero((nodes.view == 4) & (nodes.instance == 11))[0, 0]
    assert e[i, j] == 1


def test_budget_not_exceeded_when_everything_is_positive() -> None:
    m = _matched(100, {a: a for a in range(100)})
    nodes = select_training_nodes([m], [0], [torch.arange(100)], NodeCaps(4, 16, 32))
    assert len(nodes) == 32


def test_feature_gathering_picks_the_anchor_cell() -> None:
    torch.manual_seed(0)
    shapes = [(8, 16), (4, 8), (2, 4), (1, 2), (1, 1)]
    feats = [torch.randn(2, 6, h, w) for h, w in shapes]
    level, y, x, view, t = 2, 1, 3, 1, 5
    planted = torch.arange(6.0) + 100.0
    feats[level][view, :, y, x] = planted
    cells_before = sum(h * w for h, w in shapes[:level])
    anchor = (cells_before + y * shapes[level][1] + x) * 9 + t
    got = gather_node_features(flatten_pyramid(feats), torch.tensor([view]), torch.tensor([anchor]))
    assert torch.equal(got[0], planted)
    # first and last anchors of the whole pyramid
    a_last = sum(h * w for h, w in shapes) * 9 - 1
    flat = flatten_pyramid(feats)
    got = gather_node_features(flat, torch.tensor([0, 0]), torch.tensor([0, a_last]))
    assert torch.equal(got[0], feats[0][0, :, 0, 0]) and torch.equal(got[1], feats[4][0, :, 0, 0])


def test_padding_and_masks() -> None:
    xs = [torch.ones(3, 2), torch.full((5, 2), 2.0), torch.zeros(0, 2)]
    padded, mask = pad_nodes(xs)
    assert padded.shape == (3, 5, 2) and mask.shape == (3, 5)
    assert mask.sum(1).tolist() == [3, 5, 0]
    assert bool((padded[0, 3:] == 0).all()) and bool((padded[0, :3] == 1).all())
    edges = pad_edges([torch.ones(3, 3), torch.ones(5, 5), torch.ones(0, 0)], 5)
    assert edges.shape == (3, 5, 5) and edges[0].sum() == 9 and edges[2].sum() == 0


def test_proposal_nodes() -> None:
    nodes = proposal_nodes([2, 3], [torch.tensor([7, 9]), torch.tensor([1])])
    assert nodes.view.tolist() == [2, 2, 3] and nodes.anchor.tolist() == [7, 9, 1]
    assert bool((nodes.instance == -1).all())
