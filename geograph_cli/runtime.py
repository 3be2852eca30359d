"""Where a job runs: the device, the CPU threads, and the torchrun process group.

``pick_device`` maps 'auto' | 'cpu' | 'cuda' to a torch.device (RunError when cuda is asked
for and absent); ``DistributedContext.from_env`` reads RANK / WORLD_SIZE / LOCAL_RANK
(world size 1 when not launched by torchrun). Training, mapping and evaluation import this
module, never each other, for these settings.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from geograph_cli.errors import RunError


@dataclass
class DistributedContext:
    """Rank and world size; world_size 1 when not launched by torchrun."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> DistributedContext:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        return cls(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


def init_distributed(ctx: DistributedContext, timeout: timedelta | None = None) -> None:
    """Join the torchrun process group: nccl on GPUs, gloo on CPU. timeout: how long a
    collective waits for the slowest rank (None: torch's default, 30 min for gloo)."""
    if ctx.world_size > 1 and not dist.is_initialized():
        if torch.cuda.is_available():
            torch.cuda.set_device(ctx.local_rank)
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if timeout is None:
            dist.init_process_group(backend)
        else:
            dist.init_process_group(backend, timeout=timeout)


def close_distributed() -> None:
    """Leave the process group, if one was joined."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def pick_device(name: str, ctx: DistributedContext) -> torch.device:
    """'auto' -> cuda (this rank's GPU) when present, else cpu; otherwise as given."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RunError("--device cuda: no CUDA device is available")
        return torch.device("cuda", ctx.local_rank)
    if name != "cpu":
        raise RunError(f"--device {name}: expected auto, cpu or cuda")
    return torch.device("cpu")


def set_cpu_threads(threads: int | None = None) -> None:
    """Use every core for the model's intra-op work (the default may be fewer)."""
    count = threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, count))
