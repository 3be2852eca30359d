"""Scene graphs: which anchors become nodes, their features, G_gt, and padded batching.

Anchor order contract (shared with the detector): anchors are flattened level-major
(P3..P7), then row-major over cells (y, then x), then the anchor types of a cell. So with
the pyramid flattened the same way (``flatten_pyramid``), anchor a sits in global cell
``a // num_anchor_types`` and its feature vector is one row of a (B, sum H_l W_l, C) table.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class NodeCaps:
    """Node budget of the training graph.

    max_pos_per_object_view: positive anchors kept per object per view (sampled);
    max_neg_per_view: negative anchors sampled per view;
    max_nodes_per_scene: hard cap on nodes per scene (memory is O(N^2) in the edges).
    """

    max_pos_per_object_view: int = 4
    max_neg_per_view: int = 16
    max_nodes_per_scene: int = 256

    def __post_init__(self) -> None:
        for name in ("max_pos_per_object_view", "max_neg_per_view", "max_nodes_per_scene"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class SceneNodes:
    """The nodes of one scene graph, (n,) long each.

    view: global view index in the batch; anchor: anchor index in that view;
    gt_index: matched ground-truth box of the view (-1 for negatives and proposals);
    instance: object instance id (-1 for negatives, unlabelled objects and proposals).
    """

    view: torch.Tensor
    anchor: torch.Tensor
    gt_index: torch.Tensor
    instance: torch.Tensor

    def __len__(self) -> int:
        return int(self.view.shape[0])


def flatten_pyramid(features: list[torch.Tensor]) -> torch.Tensor:
    """P3..P7 maps [(B, C, H_l, W_l)] -> (B, sum_l H_l W_l, C), cells row-major per level."""
    return torch.cat([f.flatten(2).transpose(1, 2) for f in features], dim=1)


def gather_node_features(flat: torch.Tensor, view: torch.Tensor, anchor: torch.Tensor,
                         num_anchor_types: int = 9) -> torch.Tensor:
    """Feature vector at each node's anchor cell: flat (B, cells, C) -> (n, C)."""
    return flat[view, torch.div(anchor, num_anchor_types, rounding_mode="floor")]


def _sample(indices: torch.Tensor, k: int, generator: torch.Generator | None) -> torch.Tensor:
    """At most k of indices (1-D), uniformly without replacement, kept in ascending order."""
    if indices.numel() <= k:
        return indices
    pick = torch.randperm(indices.numel(), generator=generator)[:k]
    return indices[pick].sort().values


def _sample_per_group(indices: torch.Tensor, groups: torch.Tensor, k: int,
                      generator: torch.Generator | None) -> torch.Tensor:
    """At most k indices of each group value, sampled uniformly; ascending order."""
    if indices.numel() == 0:
        return indices
    order = torch.randperm(indices.numel(), generator=generator)
    groups_shuffled = groups[order]
    by_group = torch.sort(groups_shuffled, stable=True)
    sorted_groups = by_group.values
    first = torch.ones_like(sorted_groups, dtype=torch.bool)
    first[1:] = sorted_groups[1:] != sorted_groups[:-1]
    start = torch.cummax(torch.where(first, torch.arange(first.numel()), 0), dim=0).values
    rank = torch.arange(first.numel()) - start
    kept = order[by_group.indices[rank < k]]
    return indices[kept].sort().values


def select_view_nodes(matched_gt: torch.Tensor, caps: NodeCaps,
                      generator: torch.Generator | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchors of one view chosen as nodes: (positive anchors, negative anchors), CPU long.

    matched_gt (A,): index of the matched gt box, -1 negative, -2 ignored (never a node).
    """
    matched_gt = matched_gt.detach().cpu()
    pos = torch.nonzero(matched_gt >= 0).flatten()
    neg = torch.nonzero(matched_gt == -1).flatten()
    pos = _sample_per_group(pos, matched_gt[pos], caps.max_pos_per_object_view, generator)
    neg = _sample(neg, caps.max_neg_per_view, generator)
    return pos, neg


def _fit_budget(pos: torch.Tensor, neg: torch.Tensor, budget: int,
                generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions into the scene's positive / negative node lists kept under the budget.

    Positives come first, but when there are negatives they get at least a quarter of the
    budget, so the GNN always sees some background.
    """
    n_pos, n_neg = pos.numel(), neg.numel()
    if n_pos + n_neg <= budget:
        return torch.arange(n_pos), torch.arange(n_neg)
    keep_neg = min(n_neg, max(budget - n_pos, budget // 4))
    keep_pos = budget - keep_neg
    return (_sample(torch.arange(n_pos), keep_pos, generator),
            _sample(torch.arange(n_neg), keep_neg, generator))


def select_training_nodes(matched_gt: list[torch.Tensor], views: list[int],
                          instance_ids: list[torch.Tensor], caps: NodeCaps,
                          generator: torch.Generator | None = None) -> SceneNodes:
    """Training nodes of one scene: sampled positive and negative anchors of its views.

    matched_gt: per view of the scene (A,) as from the anchor labeler; views: their global
    view indices; instance_ids: per view (n_v,) instance id of each gt box (-1 unlabelled).
    Never more than caps.max_nodes_per_scene nodes. Tensors on the CPU.
    """
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("view", "anchor", "gt", "pos")}
    for v, matched in zip(views, matched_gt, strict=True):
        pos, neg = select_view_nodes(matched, caps, generator)
        for anchors, is_pos in ((pos, True), (neg, False)):
            parts["view"].append(torch.full((anchors.numel(),), v, dtype=torch.long))
            parts["anchor"].append(anchors)
            parts["gt"].append(matched.detach().cpu()[anchors] if is_pos
                               else torch.full((anchors.numel(),), -1, dtype=torch.long))
            parts["pos"].append(torch.full((anchors.numel(),), is_pos, dtype=torch.bool))
    view = torch.cat(parts["view"]) if parts["view"] else torch.zeros(0, dtype=torch.long)
    anchor = torch.cat(parts["anchor"]) if parts["anchor"] else torch.zeros(0, dtype=torch.long)
    gt = torch.cat(parts["gt"]) if parts["gt"] else torch.zeros(0, dtype=torch.long)
    is_pos = torch.cat(parts["pos"]) if parts["pos"] else torch.zeros(0, dtype=torch.bool)

    pos_at, neg_at = torch.nonzero(is_pos).flatten(), torch.nonzero(~is_pos).flatten()
    keep_pos, keep_neg = _fit_budget(pos_at, neg_at, caps.max_nodes_per_scene, generator)
    keep = torch.cat([pos_at[keep_pos], neg_at[keep_neg]]).sort().values
    view, anchor, gt = view[keep], anchor[keep], gt[keep]
    return SceneNodes(view=view, anchor=anchor, gt_index=gt,
                      instance=node_instances(view, gt, views, instance_ids))


def node_instances(view: torch.Tensor, gt_index: torch.Tensor, views: list[int],
                   instance_ids: list[torch.Tensor]) -> torch.Tensor:
    """Instance id of each node (n,): that of its matched gt box, -1 for negatives."""
    instance = torch.full_like(gt_index, -1)
    for v, ids in zip(views, instance_ids, strict=True):
        at = (view == v) & (gt_index >= 0)
        if bool(at.any()):
            instance[at] = ids.detach().cpu().long()[gt_index[at]]
    return instance


def proposal_nodes(views: list[int], anchor_index: list[torch.Tensor]) -> SceneNodes:
    """Inference nodes of one scene: every kept proposal of its views (after NMS).

    anchor_index: per view (d_v,) the anchor of each detection (the decoder's anchor_index).
    """
    view = torch.cat([torch.full((a.numel(),), v, dtype=torch.long)
                      for v, a in zip(views, anchor_index, strict=True)]) \
        if views else torch.zeros(0, dtype=torch.long)
    anchor = torch.cat([a.detach().cpu().long() for a in anchor_index]) \
        if views else torch.zeros(0, dtype=torch.long)
    none = torch.full_like(view, -1)
    return SceneNodes(view=view, anchor=anchor, gt_index=none, instance=none.clone())


def gt_edge_targets(instance: torch.Tensor) -> torch.Tensor:
    """G_gt (n, n) float: 1 iff i != j share an instance id >= 0; else 0."""
    labelled = instance >= 0
    same = (instance[:, None] == instance[None, :]) & labelled[:, None] & labelled[None, :]
    same.fill_diagonal_(False)
    return same.float()


def pad_nodes(node_features: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-scene (n_s, F) -> (S, Nmax, F) zero-padded, mask (S, Nmax) True for real nodes."""
    n_max = max((int(x.shape[0]) for x in node_features), default=0)
    feat_dim = node_features[0].shape[1]
    ref = node_features[0]
    out = ref.new_zeros(len(node_features), n_max, feat_dim)
    mask = torch.zeros(len(node_features), n_max, dtype=torch.bool, device=ref.device)
    for s, x in enumerate(node_features):
        out[s, : x.shape[0]] = x
        mask[s, : x.shape[0]] = True
    return out, mask


def pad_edges(edges: list[torch.Tensor], n_max: int) -> torch.Tensor:
    """Per-scene (n_s, n_s) -> (S, n_max, n_max), zero outside the real block."""
    out = edges[0].new_zeros(len(edges), n_max, n_max)
    for s, e in enumerate(edges):
        out[s, : e.shape[0], : e.shape[1]] = e
    return out
