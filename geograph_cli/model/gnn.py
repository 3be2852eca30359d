"""A dense GraphConv GNN and pairwise edge classifier for fully connected scene graphs.

Scenes are batched with padding: node features (S, N, F) and a mask (S, N), True for real
nodes. On a fully connected graph the GraphConv neighbourhood sum is
``sum_{j != i} x_j = (sum_j x_j) - x_i``, one O(N F) reduction per scene (padding masked
out), so no adjacency matrix or scatter is needed. The edge logit of the paper,
``W [h_i || h_j] + b = W_a h_i + W_b h_j + b``, is a broadcast add of two (S, N) vectors.
"""

from __future__ import annotations

import torch
from torch import nn

from geograph_cli.model.losses import sigmoid_focal_loss

AGGREGATIONS = ("sum", "mean")
EDGE_HEADS = ("paper", "bilinear")


class DenseGraphConv(nn.Module):
    """x'_i = W1 x_i + b + W2 agg_{j != i} x_j over the real nodes of each scene.

    aggregation 'sum' (GraphConv, Morris et al.) or 'mean' (the sum divided by the
    number of other real nodes).
    """

    def __init__(self, in_dim: int, out_dim: int, aggregation: str = "sum") -> None:
        super().__init__()
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        self.aggregation = aggregation
        self.root = nn.Linear(in_dim, out_dim)
        self.neighbour = nn.Linear(in_dim, out_dim, bias=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (S, N, F), mask (S, N) bool -> (S, N, out_dim), zero at padding."""
        keep = mask.unsqueeze(-1).to(x.dtype)
        x = x * keep
        others = x.sum(dim=1, keepdim=True) - x
        if self.aggregation == "mean":
            count = mask.sum(dim=1, keepdim=True).unsqueeze(-1).to(x.dtype) - 1.0
            others = others / count.clamp(min=1.0)
        return (self.root(x) + self.neighbour(others)) * keep


class DenseGNN(nn.Module):
    """num_layers DenseGraphConv layers, each followed by ReLU and dropout."""

    def __init__(self, in_dim: int, hidden_dim: int = 128, num_layers: int = 3,
                 dropout: float = 0.2, aggregation: str = "sum") -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"the GNN needs at least one layer, got {num_layers}")
        dims = [in_dim] + [hidden_dim] * num_layers
        self.layers = nn.ModuleList(
            DenseGraphConv(a, b, aggregation) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.dropout = nn.Dropout(dropout)
        self.out_dim = hidden_dim

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (S, N, in_dim), mask (S, N) -> node embeddings (S, N, hidden_dim)."""
        for layer in self.layers:
            x = self.dropout(torch.relu(layer(x, mask)))
        return x


class EdgeClassifier(nn.Module):
    """Symmetric edge logits (S, N, N) from node embeddings (S, N, H).

    head 'paper': l_ij = W [h_i || h_j] + b, averaged with l_ji; that equals
    u_i + u_j + b with u = (W_a + W_b) h / 2, an additive score. Such a score cannot
    separate two objects: for nodes {1, 2} of one and {3, 4} of another, the positive
    pairs (1,2), (3,4) and the negative pairs (1,3), (2,4) have the same total u1+u2+u3+u4,
    which cannot be both > 0 and < 0. Kept for the paper's configuration.
    head 'bilinear' (default): adds a diagonal bilinear similarity
    sum_k w_k h_ik h_jk, one batched (N, H) x (H, N) matmul per scene, symmetric by
    construction, so nodes with matching embeddings score high whatever else is there.
    """

    def __init__(self, hidden_dim: int, head: str = "bilinear") -> None:
        super().__init__()
        if head not in EDGE_HEADS:
            raise ValueError(f"edge head must be one of {EDGE_HEADS}, got {head!r}")
        self.head = head
        self.pair = nn.Linear(2 * hidden_dim, 1)
        self.similarity = nn.Parameter(torch.ones(hidden_dim) / hidden_dim) \
            if head == "bilinear" else None

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h (S, N, H) -> logits (S, N, N), logits[s, i, j] == logits[s, j, i]."""
        hidden = h.shape[-1]
        w_a = self.pair.weight[0, :hidden]
        w_b = self.pair.weight[0, hidden:]
        a = h @ w_a
        b = h @ w_b
        directed = a.unsqueeze(2) + b.unsqueeze(1) + self.pair.bias
        logits = (directed + directed.transpose(1, 2)) / 2.0
        if self.similarity is not None:
            logits = logits + (h * self.similarity) @ h.transpose(1, 2)
        return logits


def edge_mask(mask: torch.Tensor) -> torch.Tensor:
    """Pairs of real, distinct nodes (S, N, N) bool, from a node mask (S, N)."""
    pair = mask.unsqueeze(2) & mask.unsqueeze(1)
    eye = torch.eye(mask.shape[1], dtype=torch.bool, device=mask.device)
    return pair & ~eye


def edge_focal_loss(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                    alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Focal loss over the real off-diagonal edges, scalar.

    logits, targets: (S, N, N); mask: node mask (S, N). As for detection, the sum is
    divided by the number of positive edges (at least 1), so scenes with many easy
    negative pairs do not drown the few positives.
    """
    valid = edge_mask(mask)
    per_edge = sigmoid_focal_loss(logits[valid], targets[valid].to(logits.dtype),
                                  alpha=alpha, gamma=gamma, reduction="none")
    positives = targets[valid].sum().clamp(min=1.0)
    return per_edge.sum() / positives
