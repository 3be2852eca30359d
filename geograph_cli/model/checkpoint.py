"""Checkpoints that rebuild their model alone: weights, the model config, training state.

A checkpoint is one ``torch.save`` file holding plain data only (tensors, dicts, lists,
numbers, strings), so it loads with ``weights_only=True``. It is written to a temporary
file beside the target and renamed, so an interrupted save never leaves a broken file.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from geograph_cli import __version__
from geograph_cli.errors import RunError
from geograph_cli.files import apply_umask

CHECKPOINT_FORMAT = 1
BEST_NAME = "best.pt"
LAST_NAME = "last.pt"
DETECTOR_KIND = "detector"  # an EfficientDetNet alone
GEOGRAPH_KIND = "geograph"  # detector + GNN + geo net


@dataclass
class Checkpoint:
    """What a checkpoint holds; model_config is the model config's to_dict()."""

    model_kind: str
    model_config: dict[str, Any]
    model_state: dict[str, torch.Tensor]
    optimizer_state: dict[str, Any] | None = None
    epoch: int = 0
    step: int = 0
    train_config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    rng_state: dict[str, Any] = field(default_factory=dict)
    classes: list[str] = field(default_factory=list)
    geograph_version: str = __version__
    format: int = CHECKPOINT_FORMAT


def save_checkpoint(path: Path, ckpt: Checkpoint) -> None:
    """Write ckpt to path atomically (temporary file + rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(ckpt.__dict__, tmp)
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def inference_checkpoint(ckpt: Checkpoint, dtype: torch.dtype = torch.float16) -> Checkpoint:
    """The weights to ship: floating tensors cast to dtype (fp16 halves the file), the
    optimiser state and RNG state dropped; configs, classes, counters and metrics kept.
    Loading casts the weights back to the model's own dtype (load_state_dict copies)."""
    state = {k: v.to(dtype) if v.is_floating_point() else v
             for k, v in ckpt.model_state.items()}
    return replace(ckpt, model_state=state, optimizer_state=None, rng_state={})


REFERENCE_WORD = "reference"  # --model reference: the model packaged with geograph


def resolve_checkpoint(model: Path) -> Path:
    """A run folder (its best.pt, else last.pt), a checkpoint file, or the word
    'reference' (the packaged model, unless a file or folder of that name exists)."""
    if str(model) == REFERENCE_WORD and not model.exists():
        from geograph_cli.model.reference import REFERENCE_MODEL

        if not REFERENCE_MODEL.is_file():
            raise RunError("reference: this build of geograph has no packaged model")
        return REFERENCE_MODEL
    if model.is_dir():
        for name in (BEST_NAME, LAST_NAME):
            if (model / name).is_file():
                return model / name
        raise RunError(f"{model}: no {BEST_NAME} or {LAST_NAME} in this run folder")
    if not model.is_file():
        raise RunError(f"{model}: no such checkpoint or run folder")
    return model


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint file; RunError naming the file if it is not one of ours."""
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        raise RunError(f"{path}: not a readable GeoGraph checkpoint ({exc.__class__.__name__})"
                       ) from exc
    if not isinstance(raw, dict) or "model_kind" not in raw or "model_state" not in raw:
        raise RunError(f"{path}: not a GeoGraph checkpoint")
    if raw.get("format") != CHECKPOINT_FORMAT:
        raise RunError(f"{path}: checkpoint format {raw.get('format')} is not supported "
                       f"(this geograph {__version__} reads format {CHECKPOINT_FORMAT})")
    bad = first_non_finite(raw["model_state"], "")
    if bad is None and raw.get("optimizer_state") is not None:
        bad = first_non_finite(raw["optimizer_state"], "optimizer_state")
    if bad is not None:
        raise RunError(f"{path}: tensor {bad} holds NaN or infinite values (the weights of a "
                       "diverged or damaged run); train again or use an earlier checkpoint")
    known = set(Checkpoint.__dataclass_fields__)
    return Checkpoint(**{k: v for k, v in raw.items() if k in known})


def first_non_finite(value: Any, name: str, depth: int = 0) -> str | None:
    """The dotted name of the first floating tensor under value (a tensor, or dicts and
    lists of them, as a state dict or an optimiser state holds) with a NaN or infinite
    entry; None when all are finite. A NaN weight loads without complaint and only shows
    late as a NaN position, or as a map whose every object vanished."""
    if isinstance(value, torch.Tensor):
        if (value.is_floating_point() or value.is_complex()) and value.numel() \
                and not bool(torch.isfinite(value).all()):
            return name
        return None
    if depth > 8:  # deeper than any state dict nests
        return None
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = first_non_finite(item, f"{name}.{key}" if name else str(key), depth + 1)
        if found is not None:
            return found
    return None
