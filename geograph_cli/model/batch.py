"""The tensors one training or inference step sees: a batch of scenes, each of several views.

All pixel quantities are in model-input pixels (the image resized to the model's input
size; camera models are scaled to match). Metric quantities are in each scene's local
east/north frame in metres, centred on ``scene_origin``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch


@dataclass
class SceneBatch:
    """S scenes with V views in all (views of one scene are contiguous).

    images: (V, 3, H, W) float, ImageNet-normalised.
    view_scene: (V,) long, the scene index 0..S-1 of each view.
    boxes: V tensors (n_v, 4) xyxy model-input pixels; labels: V tensors (n_v,) long class
    index 0..K-1; instance_ids: V tensors (n_v,) long, unique across the batch, -1 for an
    object without instance label; difficult: V tensors (n_v,) bool;
    obj_local: V tensors (n_v, 2) true object (east, north) metres, NaN where unknown.
    cam_local: (V, 2) camera (east, north) metres from the image metadata (coarse pose).
    cam_heading_deg: (V,) heading from the metadata, degrees clockwise from north.
    cam_latlon: (V, 2) camera latitude, longitude in degrees from the metadata.
    cam_height_m: (V,) camera height above the ground, metres.
    cameras: V camera-model dicts (geometry.camera_from_dict) at model-input size.
    scene_origin: (S, 2) latitude, longitude in degrees of each scene frame's origin.
    image_ids: V image ids, for reporting.
    """

    images: torch.Tensor
    view_scene: torch.Tensor
    boxes: list[torch.Tensor]
    labels: list[torch.Tensor]
    instance_ids: list[torch.Tensor]
    difficult: list[torch.Tensor]
    obj_local: list[torch.Tensor]
    cam_local: torch.Tensor
    cam_heading_deg: torch.Tensor
    cam_latlon: torch.Tensor
    cam_height_m: torch.Tensor
    cameras: list[dict[str, Any]]
    scene_origin: torch.Tensor
    image_ids: list[str]

    @property
    def num_scenes(self) -> int:
        return int(self.scene_origin.shape[0])

    @property
    def num_views(self) -> int:
        return int(self.images.shape[0])

    def without_images(self) -> SceneBatch:
        """The same batch without its pixels (labels, poses and metadata kept), to hold
        many batches' annotations in memory."""
        return replace(self, images=self.images.new_zeros((0,)))

    def to(self, device: torch.device | str) -> SceneBatch:
        """The same batch with its tensors on device."""
        def move(t: torch.Tensor) -> torch.Tensor:
            return t.to(device, non_blocking=True)

        return SceneBatch(
            images=move(self.images), view_scene=move(self.view_scene),
            boxes=[move(t) for t in self.boxes], labels=[move(t) for t in self.labels],
            instance_ids=[move(t) for t in self.instance_ids],
            difficult=[move(t) for t in self.difficult],
            obj_local=[move(t) for t in self.obj_local], cam_local=move(self.cam_local),
            cam_heading_deg=move(self.cam_heading_deg), cam_latlon=move(self.cam_latlon),
            cam_height_m=move(self.cam_height_m), cameras=self.cameras,
            scene_origin=move(self.scene_origin), image_ids=self.image_ids,
        )
