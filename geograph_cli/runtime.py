"""Where a job runs: the device, the CPU threads, and the torchrun process group.

``check_device_name`` checks the spelling of a --device value ('auto' | 'cpu' | 'cuda' |
'cuda:N' | 'mps'; UsageError otherwise), ``pick_device`` turns it into a torch.device on
this machine (RunError naming the device when torch has no such device here);
``amp_dtype`` / ``autocast`` are the mixed-precision policy (CUDA only);
``DistributedContext.from_env`` reads RANK / WORLD_SIZE / LOCAL_RANK (world size 1 when
not launched by torchrun). Training, mapping and evaluation import this module, never
each other, for these settings. torch is imported where it is used, so the CLI can check
a --device spelling without loading it.
"""

from __future__ import annotations

import os
import re
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from datetime import timedelta
from typing import TYPE_CHECKING

from geograph_cli.errors import RunError, UsageError

if TYPE_CHECKING:
    import torch

# What --device accepts; 'auto' is CUDA when present, else the CPU (never MPS, whose
# operator coverage is still partial: ask for it by name).
DEVICE_CHOICES = "auto|cpu|cuda|cuda:N|mps"
_DEVICE_RE = re.compile(r"^(auto|cpu|cuda|cuda:\d+|mps)$")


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
    import torch
    import torch.distributed as dist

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
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def check_device_name(name: str) -> str:
    """The --device value, stripped and lower-cased, if spelled as DEVICE_CHOICES says;
    UsageError otherwise (nothing is asked of torch here)."""
    value = name.strip().lower()
    if not _DEVICE_RE.match(value):
        raise UsageError(f"--device {name!r}: expected one of {DEVICE_CHOICES} "
                         "(N: the GPU index, e.g. cuda:1)")
    return value


def pick_device(name: str, ctx: DistributedContext | None = None) -> torch.device:
    """A --device value -> torch.device on this machine.

    'auto': this rank's GPU when CUDA is present, else the CPU; 'cuda': this rank's GPU
    (LOCAL_RANK under torchrun); 'cuda:N': GPU N (not under torchrun, where each process
    takes its own); 'mps': Apple's GPU. RunError, naming the device, when it is absent.
    """
    import torch

    ctx = ctx or DistributedContext()
    value = check_device_name(name)
    if value == "auto":
        value = "cuda" if torch.cuda.is_available() else "cpu"
    if value == "cpu":
        return torch.device("cpu")
    if value == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise RunError("--device mps: this torch build or machine has no MPS device")
        return torch.device("mps")
    if not torch.cuda.is_available():
        raise RunError(f"--device {value}: no CUDA device is available (this torch build: "
                       f"{'CUDA ' + torch.version.cuda if torch.version.cuda else 'CPU only'})")
    if value == "cuda":
        return torch.device("cuda", ctx.local_rank)
    index = int(value.split(":")[1])
    if ctx.world_size > 1:
        raise UsageError(f"--device {value}: under torchrun each process uses its own GPU "
                         "(LOCAL_RANK); give --device cuda")
    count = torch.cuda.device_count()
    if index >= count:
        raise RunError(f"--device {value}: this machine has {count} CUDA device(s) "
                       f"(cuda:0 ... cuda:{count - 1})")
    return torch.device("cuda", index)


def amp_dtype(device: torch.device, amp: bool) -> torch.dtype | None:
    """The autocast dtype for --amp on device: bfloat16 where the GPU supports it, else
    float16 (with a gradient scaler when training); None when amp is off or the device is
    not CUDA (mixed precision on the CPU is slower than float32 for these models)."""
    import torch

    if not amp or device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def amp_note(device: torch.device, amp: bool) -> str | None:
    """The message for --amp on a device where it is off (None when nothing to say)."""
    if amp and device.type != "cuda":
        return f"--amp is for CUDA devices: ignored on {device.type} (float32 throughout)"
    return None


def autocast(device: torch.device, dtype: torch.dtype | None) -> AbstractContextManager:
    """torch.autocast on device with dtype, or a no-op context when dtype is None."""
    import torch

    if dtype is None:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def set_cpu_threads(threads: int | None = None) -> None:
    """Use every core for the model's intra-op work (the default may be fewer)."""
    import torch

    count = threads or os.cpu_count() or 1
    torch.set_num_threads(max(1, count))
