"""A dense GraphConv GNN and pairwise edge classifier for fully connected scene graphs.

Scenes are batched with padding: node features (S, N, F) and a mask (S, N), True for real
nodes. On a fully connected graph the GraphConv neighbourhood sum is
``sum_{j != i} x_j = (sum_j x_j) - x_i``, one O(N F) reduction per scene (padding masked
out), so no adjacency matrix or scatter is needed. The edge logit of the paper,
``W [h_i || h_j] + b = W_a h_i + W_b h_j + b``, is a broadcast add of two (S, N) vectors;
the distance head's squared distances are one batched matmul.
"""

from __future__ import annotations

import torch
from torch import nn

from geograph_cli.model.losses import sigmoid_focal_loss

AGGREGATIONS = ("sum", "mean")
EDGE_HEADS = ("distance", "bilinear", "paper")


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
    """num_layers DenseGraphConv layers, each followed by ReLU and dropout.

    residual: every layer after the first adds its output to its input
    (x <- x + dropout(relu(conv(x)))). Without it three plain ReLU layers at PyTorch's
    default init shrink the node embeddings several-fold, and the edge head trained on
    frozen detector features linked nothing after 300 steps (docs/results-synthetic.md).
    """

    def __init__(self, in_dim: int, hidden_dim: int = 128, num_layers: int = 3,
                 dropout: float = 0.2, aggregation: str = "sum", residual: bool = True
                 ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"the GNN needs at least one layer, got {num_layers}")
        dims = [in_dim] + [hidden_dim] * num_layers
        self.layers = nn.ModuleList(
            DenseGraphConv(a, b, aggregation) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.dropout = nn.Dropout(dropout)
        self.residual = residual
        self.out_dim = hidden_dim

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (S, N, in_dim), mask (S, N) -> node embeddings (S, N, hidden_dim)."""
        for k, layer in enumerate(self.layers):
            y = self.dropout(torch.relu(layer(x, mask)))
            x = x + y if self.residual and k > 0 else y
        return x


class EdgeClassifier(nn.Module):
    """Symmetric edge logits (S, N, N) from node embeddings (S, N, H).

    head 'paper': l_ij = W [h_i || h_j] + b, averaged with l_ji; that equals
    u_i + u_j + b with u = (W_a + W_b) h / 2, an additive score. Such a score cannot
    separate two objects: for nodes {1, 2} of one and {3, 4} of another, the positive
    pairs (1,2), (3,4) and the negative pairs (1,3), (2,4) have the same total u1+u2+u3+u4,
    which cannot be both > 0 and < 0. Kept for the paper's configuration.
    head 'bilinear': adds a diagonal bilinear similarity sum_k w_k h_ik h_jk, one
    batched (N, H) x (H, N) matmul per scene.
    head 'distance' (default): adds -exp(s) ||P h_i - P h_j||^2, P a learnt (H -> embed_dim)
    projection: "same object" becomes "close in a learnt space", which a linear P can
    read straight off the positional metadata (two views of one tree project to nearby
    ground points), where a bilinear score must build a distance out of products.
    The additive part stays, so background nodes can be pushed away from everything.
    """

    def __init__(self, hidden_dim: int, head: str = "distance", embed_dim: int = 32) -> None:
        super().__init__()
        if head not in EDGE_HEADS:
            raise ValueError(f"edge head must be one of {EDGE_HEADS}, got {head!r}")
        if embed_dim < 1:
            raise ValueError(f"edge embedding width must be >= 1, got {embed_dim}")
        self.head = head
        self.pair = nn.Linear(2 * hidden_dim, 1)
        self.similarity = nn.Parameter(torch.ones(hidden_dim) / hidden_dim) \
            if head == "bilinear" else None
        self.embed = nn.Linear(hidden_dim, embed_dim) if head == "distance" else None
        self.log_scale = nn.Parameter(torch.zeros(())) if head == "distance" else None
        if head == "distance":
            # Identical embeddings start well above the 0.5 threshold (sigmoid(2) = 0.88),
            # so the loss first pulls different objects apart instead of learning the prior.
            nn.init.constant_(self.pair.bias, 2.0)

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
        if self.embed is not None and self.log_scale is not None:
            logits = logits - self.log_scale.exp() * squared_distances(self.embed(h))
        return logits


def squared_distances(e: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances (S, N, N) of embeddings (S, N, D), exactly
    symmetric and >= 0 (|a|^2 + |b|^2 - 2 a.b, one batched matmul, no (S, N, N, D) tensor)."""
    sq = (e * e).sum(-1)
    d2 = sq.unsqueeze(2) + sq.unsqueeze(1) - 2.0 * e @ e.transpose(1, 2)
    return ((d2 + d2.transpose(1, 2)) / 2.0).clamp(min=0.0)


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
