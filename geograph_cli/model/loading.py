"""One model loader for inference (map, eval, demo): a checkpoint -> its model, eval mode.

``load_model(source, device)`` takes a run folder (its best.pt, else last.pt) or a .pt and
returns a LoadedModel: the model (GeoGraphModel for kind 'geograph', EfficientDetNet for
kind 'detector') in eval mode on ``device``, its class names, its config, the checkpoint
file and its kind. No training task or loss module is built. Refused with a RunError
naming the file: a file that is not a checkpoint, a checkpoint whose config or weights do
not fit this version, class names that do not match the model, and, with ``require``, a
checkpoint of another kind (``refusal`` says why, ``{kind}`` standing for its kind).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from geograph_cli.errors import RunError
from geograph_cli.model.checkpoint import (
    DETECTOR_KIND,
    GEOGRAPH_KIND,
    load_checkpoint,
    resolve_checkpoint,
)
from geograph_cli.model.config import DetectorConfig
from geograph_cli.model.detector import EfficientDetNet
from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel


@dataclass
class LoadedModel:
    """A model rebuilt from its checkpoint, in eval mode, with its class names."""

    model: Any  # GeoGraphModel (kind 'geograph') or EfficientDetNet (kind 'detector')
    classes: list[str]
    config: Any  # GeoGraphConfig or DetectorConfig
    path: Path
    kind: str


def build_model(kind: str, model_config: dict[str, Any]) -> tuple[Any, Any]:
    """(model, config) from a checkpoint's kind and config dict; RunError for another kind."""
    if kind == GEOGRAPH_KIND:
        config: Any = GeoGraphConfig.from_dict(model_config)
        return GeoGraphModel(config), config
    if kind == DETECTOR_KIND:
        config = DetectorConfig.from_dict(model_config)
        return EfficientDetNet(config), config
    raise RunError(f"unknown model kind {kind!r} in checkpoint")


def _num_classes(config: Any) -> int:
    return int(config.detector.num_classes if isinstance(config, GeoGraphConfig)
               else config.num_classes)


def load_model(source: Path, device: torch.device | None = None, require: str | None = None,
               refusal: str = "a {kind!r} checkpoint") -> LoadedModel:
    """A run folder or .pt -> LoadedModel on device (default cpu); see the module notes."""
    path = resolve_checkpoint(Path(source))
    ckpt = load_checkpoint(path)
    if require is not None and ckpt.model_kind != require:
        raise RunError(f"{path}: {refusal.format(kind=ckpt.model_kind)}")
    try:
        model, config = build_model(ckpt.model_kind, ckpt.model_config)
        model.load_state_dict(ckpt.model_state)
    except RunError:
        raise
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RunError(f"{path}: checkpoint does not fit this geograph version ({first})"
                       ) from None
    n = _num_classes(config)
    classes = list(ckpt.classes) or [f"class{i}" for i in range(n)]
    if len(classes) != n:
        raise RunError(f"{path}: {len(classes)} class names for {n} model classes")
    model = model.to(device or torch.device("cpu")).eval()
    return LoadedModel(model, classes, config, path, ckpt.model_kind)
