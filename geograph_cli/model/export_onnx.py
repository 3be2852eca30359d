"""The detector network exported to ONNX once per checkpoint and input size, and cached.

``export_detector_onnx(net, path, input_hw)`` writes the BN-folded network as an ONNX
graph: input ``images`` (B, 3, H, W) float32 ImageNet-normalised (B free, H and W fixed),
outputs the pyramid features ``p3``..``p7`` (B, C, H/2^l, W/2^l), ``cls_logits`` (B, A, K)
and ``box_deltas`` (B, A, 4) — the fields of ``DetectorOutput``, so decoding and NMS stay
in the library. ``cached_detector_onnx`` keeps the file beside the checkpoint, named by the
checkpoint's content hash and the input size, written to a temporary name and renamed (an
interrupted export never leaves a broken file); where the checkpoint's folder cannot be
written it uses the user cache folder (``$GEOGRAPH_CACHE``, else
``$XDG_CACHE_HOME/geograph``, else ``~/.cache/geograph``) and says so.

The TorchScript-based exporter (``dynamo=False``) is used: it is in every torch 2.x this
project supports, writes one self-contained file and takes ~8 s for the cpu preset where
the dynamo exporter takes ~30 s and writes the weights to a second file.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from geograph_cli import __version__
from geograph_cli.errors import RunError
from geograph_cli.files import apply_umask

from .detector import EfficientDetNet, fuse_for_inference

# Part of the cache key: a change of the exported graph's layout bumps it.
EXPORT_FORMAT = 1
OPSET = 17
INPUT_NAME = "images"


def output_names(num_levels: int) -> list[str]:
    """ONNX output names, in order: p3..p(2+L), cls_logits, box_deltas."""
    return [f"p{3 + i}" for i in range(num_levels)] + ["cls_logits", "box_deltas"]


class _FlatOutputs(nn.Module):
    """The network with its DetectorOutput flattened into a tuple (ONNX has no structs)."""

    def __init__(self, net: EfficientDetNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(images)
        return (*out.features, out.cls_logits, out.box_deltas)


def export_detector_onnx(net: EfficientDetNet, path: Path, input_hw: tuple[int, int]) -> None:
    """Write net (BN folded here, on the CPU, eval mode) to path as ONNX for (H, W) input.

    Written to a temporary file in path's folder and renamed: OSError if the folder cannot
    be written, and then nothing is left there.
    """
    fused = fuse_for_inference(net).to("cpu").float().eval()
    h, w = input_hw
    example = torch.zeros(1, 3, h, w)
    names = output_names(net.config.num_levels)
    kwargs: dict[str, object] = {
        "input_names": [INPUT_NAME], "output_names": names, "opset_version": OPSET,
        "dynamic_axes": {n: {0: "batch"} for n in [INPUT_NAME, *names]},
    }
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        kwargs["dynamo"] = False  # torch >= 2.5 defaults to the dynamo exporter
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            # Tracing warns that the 'same' padding sizes become constants: they are,
            # for the fixed input size this file is keyed by.
            warnings.simplefilter("ignore")
            torch.onnx.export(_FlatOutputs(fused), (example,), tmp, **kwargs)
        apply_umask(tmp, directory=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def file_digest(path: Path, length: int = 16) -> str:
    """The first `length` hex digits of the file's SHA-256."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:length]


def user_cache_dir() -> Path:
    """$GEOGRAPH_CACHE, else $XDG_CACHE_HOME/geograph, else ~/.cache/geograph."""
    if os.environ.get("GEOGRAPH_CACHE"):
        return Path(os.environ["GEOGRAPH_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "geograph"


def onnx_cache_name(checkpoint: Path, input_hw: tuple[int, int]) -> str:
    """'<stem>.<sha256[:16]>.<H>x<W>.<version>-f<format>.onnx' for a checkpoint file."""
    h, w = input_hw
    return (f"{checkpoint.stem}.{file_digest(checkpoint)}.{h}x{w}."
            f"{__version__}-f{EXPORT_FORMAT}.onnx")


@dataclass
class CachedOnnx:
    """Where the detector's ONNX file is, and whether this call wrote it."""

    path: Path
    exported: bool
    fallback: bool  # True: the checkpoint's folder was not writable, the user cache was used


def cached_detector_onnx(net: EfficientDetNet, checkpoint: Path, input_hw: tuple[int, int],
                         cache_dir: Path | None = None) -> CachedOnnx:
    """The detector's ONNX file for this checkpoint and input size, exported if missing.

    Looked up beside the checkpoint, then in cache_dir (default user_cache_dir()); exported
    beside the checkpoint, or into cache_dir when that folder cannot be written. RunError
    when neither can be written.
    """
    name = onnx_cache_name(checkpoint, input_hw)
    beside = checkpoint.parent / name
    fallback = (cache_dir or user_cache_dir()) / "onnx" / name
    for path, is_fallback in ((beside, False), (fallback, True)):
        if path.is_file():
            return CachedOnnx(path, False, is_fallback)
    problems = []
    for path, is_fallback in ((beside, False), (fallback, True)):
        try:
            export_detector_onnx(net, path, input_hw)
        except OSError as exc:
            problems.append(f"{path.parent}: {exc.strerror or exc}")
            continue
        return CachedOnnx(path, True, is_fallback)
    raise RunError("cannot write the detector's ONNX file: " + "; ".join(problems))


def remove_quietly(path: Path) -> None:
    """Delete a cached file that turned out unusable, ignoring a folder we cannot write."""
    with contextlib.suppress(OSError):
        path.unlink()
