"""Dense GraphConv GNN and edge classifier: formula, equivariance, symmetry, padding."""

from __future__ import annotations

import pytest
import torch

from geograph_cli.model.gnn import (
    EDGE_HEADS,
    DenseGNN,
    DenseGraphConv,
    EdgeClassifier,
    edge_focal_loss,
    edge_mask,
    squared_distances,
)
from geograph_cli.model.losses import sigmoid_focal_loss

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


def _model(head: str = "distance", aggregation: str = "sum", residual: bool = True
           ) -> tuple[DenseGNN, EdgeClassifier]:
    torch.manual_seed(0)
    gnn = DenseGNN(6, 16, num_layers=3, dropout=0.2, aggregation=aggregation,
                   residual=residual).eval()
    return gnn, EdgeClassifier(16, head, embed_dim=8).eval()


@pytest.mark.parametrize("aggregation", ["sum", "mean"])
def test_graphconv_matches_explicit_neighbour_sum(aggregation: str) -> None:
    torch.manual_seed(1)
    conv = DenseGraphConv(4, 3, aggregation)
    x = torch.randn(1, 5, 4)
    mask = torch.ones(1, 5, dtype=torch.bool)
    out = conv(x, mask)[0]
    for i in range(5):
        others = torch.stack([x[0, j] for j in range(5) if j != i])
        agg = others.sum(0) if aggregation == "sum" else others.mean(0)
        expected = conv.root(x[0, i]) + conv.neighbour(agg)
        assert torch.allclose(out[i], expected, atol=1e-5)


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("head", EDGE_HEADS)
def test_permutation_equivariance(head: str, residual: bool) -> None:
    gnn, edges = _model(head, residual=residual)
    x = torch.randn(1, 7, 6)
    mask = torch.ones(1, 7, dtype=torch.bool)
    perm = torch.randperm(7)
    h, h_p = gnn(x, mask), gnn(x[:, perm], mask)
    assert torch.allclose(h[:, perm], h_p, atol=1e-5)
    logits, logits_p = edges(h), edges(h_p)
    assert torch.allclose(logits[:, perm][:, :, perm], logits_p, atol=1e-5)


@pytest.mark.parametrize("head", EDGE_HEADS)
def test_edge_logits_symmetric(head: str) -> None:
    gnn, edges = _model(head)
    h = gnn(torch.randn(2, 9, 6), torch.ones(2, 9, dtype=torch.bool))
    logits = edges(h)
    assert logits.shape == (2, 9, 9)
    assert torch.allclose(logits, logits.transpose(1, 2), atol=1e-6)


def test_residual_layers_add_their_input() -> None:
    torch.manual_seed(0)
    gnn = DenseGNN(3, 5, num_layers=2, dropout=0.0, aggregation="mean", residual=True)
    x, mask = torch.randn(1, 4, 3), torch.ones(1, 4, dtype=torch.bool)
    first = torch.relu(gnn.layers[0](x, mask))
    expected = first + torch.relu(gnn.layers[1](first, mask))
    assert torch.allclose(gnn(x, mask), expected, atol=1e-6)
    gnn.residual = False
    assert torch.allclose(gnn(x, mask), torch.relu(gnn.layers[1](first, mask)), atol=1e-6)


def test_squared_distances_known_answer() -> None:
    e = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]]])
    expected = torch.tensor([[[0.0, 25.0, 1.0], [25.0, 0.0, 20.0], [1.0, 20.0, 0.0]]])
    d2 = squared_distances(e)
    assert torch.allclose(d2, expected)
    assert bool((d2 == d2.transpose(1, 2)).all()) and bool((d2 >= 0).all())


def test_distance_head_scores_identical_embeddings_highest() -> None:
    edges = EdgeClassifier(4, "distance", embed_dim=3)
    h = torch.tensor([[[1.0, 0.0, 2.0, 0.0], [1.0, 0.0, 2.0, 0.0], [0.0, 3.0, 0.0, 1.0]]])
    with torch.no_grad():
        edges.pair.weight.zero_()  # no additive part: the score is the distance alone
        logits = edges(h)[0]
    assert torch.isclose(logits[0, 1], edges.pair.bias[0])
    assert logits[0, 1] > logits[0, 2] and logits[1, 0] > logits[1, 2]


@pytest.mark.parametrize("aggregation", ["sum", "mean"])
def test_padding_does_not_change_real_outputs(aggregation: str) -> None:
    gnn, edges = _model("distance", aggregation)
    x = torch.randn(1, 5, 6)
    mask = torch.ones(1, 5, dtype=torch.bool)
    padded = torch.cat([x, torch.randn(1, 3, 6) * 50], dim=1)  # garbage in the padding
    pmask = torch.cat([mask, torch.zeros(1, 3, dtype=torch.bool)], dim=1)
    h, hp = gnn(x, mask), gnn(padded, pmask)
    assert torch.allclose(h, hp[:, :5], atol=1e-5)
    assert bool((hp[:, 5:] == 0).all())
    assert torch.allclose(edges(h), edges(hp)[:, :5, :5], atol=1e-5)


def test_scenes_in_a_batch_do_not_interact() -> None:
    gnn, _ = _model()
    a, b = torch.randn(1, 4, 6), torch.randn(1, 6, 6)
    alone = gnn(a, torch.ones(1, 4, dtype=torch.bool))
    batch = torch.zeros(2, 6, 6)
    batch[0, :4], batch[1] = a[0], b[0]
    mask = torch.zeros(2, 6, dtype=torch.bool)
    mask[0, :4], mask[1] = True, True
    assert torch.allclose(gnn(batch, mask)[0, :4], alone[0], atol=1e-5)


def test_edge_loss_ignores_padding_and_diagonal() -> None:
    mask = torch.tensor([[True, True, True, False]])
    valid = edge_mask(mask)
    assert valid.sum() == 6 and not bool(valid[0].diagonal().any()) and not bool(valid[0, 3].any())
    logits = torch.randn(1, 4, 4)
    targets = torch.zeros(1, 4, 4)
    targets[0, 0, 1] = targets[0, 1, 0] = 1.0
    loss = edge_focal_loss(logits, targets, mask)
    changed = logits.clone()
    changed[0, 3, :] = 100.0
    changed[0, :, 3] = -100.0
    changed[0, 0, 0] = 55.0
    assert torch.allclose(loss, edge_focal_loss(changed, targets, mask))
    expected = sigmoid_focal_loss(logits[valid], targets[valid]).sum() / 2.0
    assert torch.allclose(loss, expected)


def _fit_two_objects(head: str) -> float:
    """Train on two objects x two views; return the worst margin over edges (>0: all right)."""
    torch.manual_seed(0)
    gnn = DenseGNN(4, 16, num_layers=3, dropout=0.0)
    edges = EdgeClassifier(16, head, embed_dim=8)
    x = torch.tensor([[[1.0, 0, 1, 0], [1.0, 0, 0, 1], [0, 1.0, 1, 0], [0, 1.0, 0, 1]]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    target = torch.tensor([[0, 0, 1, 1]]).transpose(0, 1) == torch.tensor([[0, 0, 1, 1]])
    target = target.float().unsqueeze(0)
    opt = torch.optim.Adam([*gnn.parameters(), *edges.parameters()], lr=0.02)
    for _ in range(150):
        opt.zero_grad()
        edge_focal_loss(edges(gnn(x, mask)), target, mask, gamma=0.0).backward()
        opt.step()
    with torch.no_grad():
        logits = edges(gnn(x, mask))[0]
    sign = target[0] * 2 - 1
    off = ~torch.eye(4, dtype=torch.bool)
    return float((logits * sign)[off].min())


def test_pairwise_heads_separate_objects_the_paper_head_cannot() -> None:
    assert _fit_two_objects("distance") > 0
    assert _fit_two_objects("bilinear") > 0
    assert _fit_two_objects("paper") <= 0  # additive scores: provably impossible


def test_bad_options() -> None:
    with pytest.raises(ValueError, match="aggregation"):
        DenseGraphConv(2, 2, "max")
    with pytest.raises(ValueError, match="edge head"):
        EdgeClassifier(2, "mlp")
    with pytest.raises(ValueError, match="embedding width"):
        EdgeClassifier(2, "distance", embed_dim=0)
