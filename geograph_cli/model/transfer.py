"""A trained detector's weights carried into a detector of other classes or input size.

Fine-tuning starts from a trained model (``geograph train --stage detector
--init-detector RUN``): the backbone, BiFPN, box head and every shared class's row of the
class head come from RUN; a class RUN does not know keeps the new model's initialisation.
The input size may differ (every layer is convolutional; anchors follow the input), the
rest of the detector's architecture may not.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from geograph_cli.errors import RunError
from geograph_cli.model.checkpoint import DETECTOR_KIND, GEOGRAPH_KIND, Checkpoint
from geograph_cli.model.config import DetectorConfig

CLASS_PREDICT = ("class_head.predict.pointwise.weight", "class_head.predict.pointwise.bias")


def _detector_part(ckpt: Checkpoint, source: str) -> tuple[dict[str, torch.Tensor],
                                                           DetectorConfig]:
    """The detector's state and config inside a detector or GeoGraph checkpoint."""
    if ckpt.model_kind == DETECTOR_KIND:
        return dict(ckpt.model_state), DetectorConfig.from_dict(ckpt.model_config)
    if ckpt.model_kind == GEOGRAPH_KIND:
        prefix = "detector."
        state = {k[len(prefix):]: v for k, v in ckpt.model_state.items() if k.startswith(prefix)}
        return state, DetectorConfig.from_dict(ckpt.model_config["detector"])
    raise RunError(f"{source}: a {ckpt.model_kind!r} checkpoint holds no detector")


def transferred_detector_state(ckpt: Checkpoint, source: str, config: DetectorConfig,
                               classes: list[str], fresh: dict[str, torch.Tensor]
                               ) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(state for a detector of ``config`` and ``classes``, the classes carried over).

    fresh: the new detector's own state (its initialisation, kept for new classes).
    RunError naming source when the architectures differ or no class is shared.
    """
    state, old_config = _detector_part(ckpt, source)
    same_shape = replace(old_config, num_classes=config.num_classes,
                         image_size=config.image_size, pretrained=config.pretrained)
    if same_shape != config:
        raise RunError(f"{source}: its detector differs from this run's beyond classes and "
                       "input size (backbone, BiFPN, heads or anchors); train with its "
                       "preset and overrides")
    old_classes = list(ckpt.classes) or [f"class{i}" for i in range(old_config.num_classes)]
    shared = [c for c in classes if c in old_classes]
    if not shared:
        raise RunError(f"{source}: its classes ({', '.join(old_classes)}) share none with "
                       f"this dataset's ({', '.join(classes)})")
    out = {k: v for k, v in state.items() if k not in CLASS_PREDICT}
    k_old, k_new = old_config.num_classes, config.num_classes
    anchors = config.anchors_per_cell
    for name in CLASS_PREDICT:
        new = fresh[name].clone()
        old = state[name]
        for c_new, cls in enumerate(classes):
            if cls in old_classes:
                c_old = old_classes.index(cls)
                # Channel a * K + c: anchor type a's logit for class c (model.heads).
                new[[a * k_new + c_new for a in range(anchors)]] = \
                    old[[a * k_old + c_old for a in range(anchors)]].to(new.dtype)
        out[name] = new
    return {k: v.float() if v.is_floating_point() else v for k, v in out.items()}, shared
