"""Re-ID training cost per scene: our GNN vs a siamese network scoring pairs independently.

A scene has N detections (image crops, or feature vectors) of N / 2 objects. Per training
step (forward + backward of the re-ID loss):

- crops, GNN: a small CNN embeds each of the N crops once, then the dense GNN (3 layers)
  and edge classifier score all pairs at once (edge focal loss);
- crops, siamese: the same CNN embeds both crops of every unordered pair independently,
  2 * N (N - 1) / 2 crop passes, and an MLP on (|a - b|, a * b) scores each pair (BCE),
  the Table 2 baseline of the paper (there a ResNet-50 with a contrastive loss);
- features, GNN vs siamese MLP: the crops are replaced by given node features (as in the
  joint model, where the detector's features are shared), and the siamese side is an MLP
  on [f_i || f_j] for every unordered pair.

The paper claims an 8x training-time reduction for the graph. Not a test; run:

    python benchmarks/reid_vs_siamese.py --sizes 8 16 32 64
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from geograph_cli.model.gnn import DenseGNN, EdgeClassifier, edge_focal_loss

EMBED = 128
CROP = 32


def crop_encoder() -> nn.Module:
    """A small CNN: (B, 3, 32, 32) crops -> (B, 128) embeddings."""
    def block(i: int, o: int) -> list[nn.Module]:
        return [nn.Conv2d(i, o, 3, stride=2, padding=1), nn.BatchNorm2d(o), nn.ReLU()]
    return nn.Sequential(*block(3, 32), *block(32, 64), *block(64, 64), *block(64, EMBED),
                         nn.AdaptiveAvgPool2d(1), nn.Flatten())


def pair_head(in_dim: int) -> nn.Module:
    return nn.Sequential(nn.Linear(in_dim, EMBED), nn.ReLU(), nn.Linear(EMBED, 1))


def scene(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """N crops, N features and the (N, N) same-object targets of N / 2 objects."""
    obj = torch.arange(n) // 2
    same = (obj[:, None] == obj[None, :]).float()
    same.fill_diagonal_(0.0)
    return torch.randn(n, 3, CROP, CROP), torch.randn(n, EMBED), same


def gnn_step(encoder: nn.Module | None, n: int) -> Callable[[], None]:
    crops, feats, same = scene(n)
    gnn, edges = DenseGNN(EMBED, EMBED, 3, dropout=0.2, aggregation="mean"), EdgeClassifier(EMBED)
    params = [*gnn.parameters(), *edges.parameters()]
    params += list(encoder.parameters()) if encoder is not None else []
    mask = torch.ones(1, n, dtype=torch.bool)

    def step() -> None:
        for p in params:
            p.grad = None
        x = encoder(crops) if encoder is not None else feats
        logits = edges(gnn(x[None], mask))
        edge_focal_loss(logits, same[None], mask).backward()
    return step


def siamese_step(encoder: nn.Module | None, n: int) -> Callable[[], None]:
    crops, feats, same = scene(n)
    i, j = torch.triu_indices(n, n, offset=1)
    target = same[i, j]
    head = pair_head(2 * EMBED)
    params = list(head.parameters())
    params += list(encoder.parameters()) if encoder is not None else []

    def step() -> None:
        for p in params:
            p.grad = None
        if encoder is not None:
            # Each pair is a separate siamese evaluation: both crops go through the CNN.
            emb = encoder(torch.cat([crops[i], crops[j]]))
            a, b = emb[: i.numel()], emb[i.numel():]
            pair = torch.cat([(a - b).abs(), a * b], dim=1)
        else:
            pair = torch.cat([feats[i], feats[j]], dim=1)
        logits = head(pair).squeeze(1)
        F.binary_cross_entropy_with_logits(logits, target).backward()
    return step


def best_ms(step: Callable[[], None], min_time_s: float) -> float:
    for _ in range(2):
        step()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - start < min_time_s and len(times) < 200):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    # Best of the repeats: the machine is shared, and the minimum is the least disturbed run.
    return 1000.0 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--min-time", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (1: steadiest on a shared machine)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"# re-ID training step (forward + backward) per scene of N detections, CPU, "
          f"threads={torch.get_num_threads()}, crops {CROP}x{CROP}, embedding {EMBED}")
    print(f"{'N':>4} {'pairs':>6} {'crops GNN ms':>13} {'crops siamese ms':>17} {'ratio':>7} "
          f"{'feat GNN ms':>12} {'feat siamese ms':>16} {'ratio':>7}")
    for n in args.sizes:
        pairs = n * (n - 1) // 2
        crop_gnn = best_ms(gnn_step(crop_encoder(), n), args.min_time)
        crop_siam = best_ms(siamese_step(crop_encoder(), n), args.min_time)
        feat_gnn = best_ms(gnn_step(None, n), args.min_time)
        feat_siam = best_ms(siamese_step(None, n), args.min_time)
        print(f"{n:>4} {pairs:>6} {crop_gnn:>13.2f} {crop_siam:>17.2f} "
              f"{crop_siam / crop_gnn:>6.1f}x {feat_gnn:>12.2f} {feat_siam:>16.2f} "
              f"{feat_siam / feat_gnn:>6.1f}x", flush=True)


if __name__ == "__main__":
    main()
