"""Cost of our dense GNN vs torch_geometric's GraphConv on fully connected graphs.

Both sides compute the same function: 3 GraphConv layers (sum over the other nodes, ReLU,
dropout 0.2) then the paper's edge classifier W [h_i || h_j] + b on all N^2 ordered pairs,
symmetrised. PyG works on an explicit edge list of N (N - 1) edges and materialises the
(N^2, 2H) pair features; ours uses sum-minus-self and a broadcast add (see gnn.py).
The weights are shared, and the outputs are checked equal before timing. A last column
times our default configuration (residual layers and the distance edge head), which PyG
is not asked to match.

Times are the best of >= 3 repeats (at least --min-time seconds) after 3 warm-up steps.
Each (implementation, N) runs in a fresh subprocess so its peak memory (VmHWM above the
process's resident size before the run, CPU) or torch.cuda.max_memory_allocated (GPU) is
its own. Not a test: torch_geometric is not a project dependency. Run it in a separate env:

    /work/bench-pyg/bin/python benchmarks/gnn_vs_pyg.py --sizes 16 64 256 1024 2048
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geograph_cli.model.gnn import DenseGNN, EdgeClassifier

FEATURES = 128
HIDDEN = 128
LAYERS = 3


def _pyg_model(dense: DenseGNN) -> nn.Module:
    """A torch_geometric GraphConv stack with the dense model's weights."""
    from torch_geometric.nn import GraphConv

    class PygGNN(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.convs = nn.ModuleList(GraphConv(FEATURES if i == 0 else HIDDEN, HIDDEN, aggr="add")
                                       for i in range(LAYERS))
            self.dropout = nn.Dropout(0.2)

        def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
            for conv in self.convs:
                x = self.dropout(torch.relu(conv(x, edge_index)))
            return x

    pyg = PygGNN()
    with torch.no_grad():
        for conv, ours in zip(pyg.convs, dense.layers, strict=True):
            # PyG: lin_rel (with bias) on the neighbour sum, lin_root (no bias) on x_i.
            conv.lin_rel.weight.copy_(ours.neighbour.weight)
            conv.lin_rel.bias.copy_(ours.root.bias)
            conv.lin_root.weight.copy_(ours.root.weight)
    return pyg


def _pyg_edge_logits(head: EdgeClassifier, h: torch.Tensor, edge_pairs: torch.Tensor
                     ) -> torch.Tensor:
    """The textbook way: gather both ends of every ordered pair, concat, linear, symmetrise."""
    n = h.shape[0]
    pair = torch.cat([h[edge_pairs[0]], h[edge_pairs[1]]], dim=1)  # (N^2, 2H)
    logits = head.pair(pair).view(n, n)
    return (logits + logits.T) / 2.0


def _fully_connected(n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Edge index without self loops (2, N(N-1)) and all ordered pairs (2, N^2)."""
    i, j = torch.meshgrid(torch.arange(n, device=device), torch.arange(n, device=device),
                          indexing="ij")
    pairs = torch.stack([i.flatten(), j.flatten()])
    # PyG messages flow source (row 0) -> target (row 1); the graph is symmetric anyway.
    return pairs[:, pairs[0] != pairs[1]], pairs


def _build(n: int, device: torch.device, seed: int = 0
           ) -> tuple[DenseGNN, EdgeClassifier, torch.Tensor]:
    torch.manual_seed(seed)
    dense = DenseGNN(FEATURES, HIDDEN, LAYERS, dropout=0.2, residual=False).to(device)
    head = EdgeClassifier(HIDDEN, "paper").to(device)
    x = torch.randn(n, FEATURES, device=device)
    return dense, head, x


def check_equal(device: torch.device, n: int = 32) -> float:
    """Max |ours - PyG| of the edge logits on one graph (eval mode: no dropout)."""
    dense, head, x = _build(n, device)
    pyg = _pyg_model(dense).to(device).eval()
    dense.eval()
    edge_index, pairs = _fully_connected(n, device)
    with torch.no_grad():
        ours = head(dense(x[None], torch.ones(1, n, dtype=torch.bool, device=device)))[0]
        theirs = _pyg_edge_logits(head, pyg(x, edge_index), pairs)
    return float((ours - theirs).abs().max())


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _step_fn(impl: str, n: int, device: torch.device, train: bool):
    dense, head, x = _build(n, device)
    mask = torch.ones(1, n, dtype=torch.bool, device=device)
    if impl == "ours":
        def logits() -> torch.Tensor:
            return head(dense(x[None], mask))[0]
        params = [*dense.parameters(), *head.parameters()]
    elif impl == "ours_default":
        default_gnn = DenseGNN(FEATURES, HIDDEN, LAYERS, dropout=0.2, aggregation="mean",
                               residual=True).to(device)
        distance = EdgeClassifier(HIDDEN, "distance").to(device)

        def logits() -> torch.Tensor:
            return distance(default_gnn(x[None], mask))[0]
        params = [*default_gnn.parameters(), *distance.parameters()]
    else:
        pyg = _pyg_model(dense).to(device)
        edge_index, pairs = _fully_connected(n, device)

        def logits() -> torch.Tensor:
            return _pyg_edge_logits(head, pyg(x, edge_index), pairs)
        params = [*pyg.parameters(), *head.parameters()]

    def step() -> None:
        if train:
            for p in params:
                p.grad = None
            torch.sigmoid(logits()).mean().backward()
        else:
            with torch.no_grad():
                logits()
    return step


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def worker(impl: str, n: int, device_name: str, train: bool, min_time_s: float,
           threads: int) -> dict[str, Any]:
    """Time one (implementation, size) and measure its peak memory; runs in a subprocess."""
    device = torch.device(device_name)
    torch.set_num_threads(threads)
    step = _step_fn(impl, n, device, train)
    base_kib = _rss_kib("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated()
    for _ in range(3):  # warm-up (PyG's first calls are slow), also the memory measurement
        step()
    _sync(device)
    if device.type == "cuda":
        peak_mib = (torch.cuda.max_memory_allocated() - base_cuda) / 2**20
    else:
        peak_mib = (_rss_kib("VmHWM") - base_kib) / 1024.0
    times = []
    start = time.perf_counter()
    while len(times) < 3 or (time.perf_counter() - start < min_time_s and len(times) < 200):
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    # Best of the repeats: the machine is shared, and the minimum is the least disturbed run.
    return {"impl": impl, "n": n, "ms": 1000.0 * min(times),
            "median_ms": 1000.0 * sorted(times)[len(times) // 2],
            "peak_mib": peak_mib, "repeats": len(times)}


def run_one(impl: str, n: int, args: argparse.Namespace) -> dict[str, Any] | None:
    cmd = [sys.executable, __file__, "--worker", impl, str(n), "--device", args.device,
           "--min-time", str(args.min_time), "--threads", str(args.threads)]
    cmd += ["--train"] if args.train else []
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout,
                              check=True)
    except (subprocess.TimeoutExpired, subprocess.CalledProcessError) as err:
        print(f"  {impl} N={n}: failed ({type(err).__name__})", file=sys.stderr)
        return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+",
                        default=[16, 32, 64, 128, 256, 512, 1024, 2048])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--train", action="store_true",
                        help="time forward+backward instead of forward only")
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds of repeats per cell")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds per cell")
    parser.add_argument("--pyg-max-nodes", type=int, default=2048,
                        help="skip PyG above this size (its N^2 x 2H pair tensor)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per run (1: steadiest on a shared machine)")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--worker", nargs=2, metavar=("IMPL", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], int(args.worker[1]), args.device, args.train,
                                args.min_time, args.threads)))
        return

    err = check_equal(torch.device(args.device))
    mode = "forward+backward" if args.train else "forward (no grad)"
    print(f"# dense GNN vs torch_geometric GraphConv, F={FEATURES}, H={HIDDEN}, {LAYERS} layers "
          f"+ pairwise edge classifier, {mode}, device={args.device}, "
          f"threads={args.threads}; max |logit difference| = {err:.2e}")
    print(f"{'N':>6} {'ours ms':>10} {'PyG ms':>10} {'speed-up':>9} {'ours MiB':>9} "
          f"{'PyG MiB':>9} {'mem ratio':>9} {'default ms':>11}")
    rows = []
    for n in args.sizes:
        ours = run_one("ours", n, args)
        default = run_one("ours_default", n, args)
        pyg = run_one("pyg", n, args) if n <= args.pyg_max_nodes else None
        rows.append({"n": n, "ours": ours, "default": default, "pyg": pyg})

        def cell(r: dict[str, Any] | None, key: str) -> str:
            return f"{r[key]:.2f}" if r else "-"
        speed = f"{pyg['ms'] / ours['ms']:.1f}x" if pyg and ours else "-"
        mem = (f"{pyg['peak_mib'] / max(ours['peak_mib'], 0.01):.1f}x"
               if pyg and ours else "-")
        print(f"{n:>6} {cell(ours, 'ms'):>10} {cell(pyg, 'ms'):>10} {speed:>9} "
              f"{cell(ours, 'peak_mib'):>9} {cell(pyg, 'peak_mib'):>9} {mem:>9} "
              f"{cell(default, 'ms'):>11}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
