"""The data pipeline: decoding, resizing, honest augmentation, collation into SceneBatch."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from geograph_cli.data.images import read_image_rgb
from geograph_cli.data.records import NO_INSTANCE, AnnotationRecord, CameraRecord, SceneRecord
from geograph_cli.errors import DataError
from geograph_cli.geometry import Equirectangular, camera_from_dict, pixel_to_local
from geograph_cli.training.samples import (
    AugmentConfig,
    SceneDataset,
    collate_scenes,
    roll_panorama,
    seam_safe_shift,
)


def _bearing_of_boxes(camera: dict, heading: float, boxes: np.ndarray) -> np.ndarray:
    cam = camera_from_dict(camera)
    x = (boxes[:, 0] + boxes[:, 2]) / 2
    _, _, az, _ = pixel_to_local(cam, heading, x, boxes[:, 3])
    return az


def test_roll_keeps_every_box_bearing() -> None:
    rng = np.random.default_rng(3)
    image = rng.random((64, 128, 3)).astype(np.float32)
    boxes = np.array([[10, 30, 20, 50], [100, 35, 126, 60], [60, 33, 70, 40]], dtype=np.float32)
    cam = Equirectangular(128, 64).to_dict()
    for _ in range(20):
        shift = seam_safe_shift(boxes, 128, rng)
        rolled, new_boxes, heading = roll_panorama(image, boxes, 37.0, shift)
        assert np.all(new_boxes[:, 0] >= 0) and np.all(new_boxes[:, 2] <= 128)
        np.testing.assert_allclose(new_boxes[:, 2] - new_boxes[:, 0], boxes[:, 2] - boxes[:, 0])
        before = _bearing_of_boxes(cam, 37.0, boxes)
        after = _bearing_of_boxes(cam, heading, new_boxes)
        np.testing.assert_allclose(np.cos(np.radians(after - before)), 1.0, atol=1e-9)
        # The pixels moved with the boxes.
        x0 = int(boxes[0, 0])
        np.testing.assert_array_equal(rolled[:, int(new_boxes[0, 0])], image[:, x0])


def test_seam_safe_shift_gives_up_when_no_shift_fits() -> None:
    wide = np.array([[0, 0, 100, 10], [100, 0, 128, 10], [50, 0, 60, 10]], dtype=np.float32)
    assert seam_safe_shift(wide, 128, np.random.default_rng(0)) == 0


def _write_scene(tmp_path: Path) -> tuple[dict, dict, list[SceneRecord], list[str]]:
    cameras, annotations = {}, {}
    ids = []
    for k in range(3):
        image = np.full((100, 200, 3), 40 * k, dtype=np.uint8)
        image[60:90, 50:70] = (0, 200, 0)
        path = tmp_path / f"v{k}.png"
        cv2.imwrite(str(path), image)
        iid = f"v{k}"
        ids.append(iid)
        cameras[iid] = CameraRecord(iid, str(path), 34.0 + k * 1e-4, -118.0, 10.0 * k,
                                    Equirectangular(200, 100).to_dict())
        annotations[iid] = [
            AnnotationRecord(iid, (50.0, 60.0, 70.0, 90.0), "tree", 7, False, 34.00005, -118.0),
            AnnotationRecord(iid, (10.0, 60.0, 20.0, 80.0), "tree", NO_INSTANCE),
            AnnotationRecord(iid, (30.0, 60.0, 40.0, 80.0), "bench", 3),
        ]
    return cameras, annotations, [SceneRecord("s0", ids)], ids


def test_scene_dataset_resizes_and_collates(tmp_path: Path) -> None:
    cameras, annotations, scenes, _ = _write_scene(tmp_path)
    ds = SceneDataset(scenes + scenes, cameras, annotations, lambda i: Path(cameras[i].image_path),
                      ["tree"], (64, 128), AugmentConfig.off())
    batch = collate_scenes([ds[0], ds[1]])
    assert batch.images.shape == (6, 3, 64, 128)
    assert batch.num_scenes == 2 and batch.view_scene.tolist() == [0, 0, 0, 1, 1, 1]
    # The class filter drops the bench; boxes scale by 128/200 and 64/100.
    np.testing.assert_allclose(batch.boxes[0][0].numpy(), [32.0, 38.4, 44.8, 57.6], rtol=1e-6)
    assert batch.labels[0].tolist() == [0, 0]
    # Instance ids unique per scene across the batch; unlabelled stays -1.
    assert batch.instance_ids[0].tolist()[1] == NO_INSTANCE
    assert batch.instance_ids[0][0] == batch.instance_ids[2][0]
    assert batch.instance_ids[0][0] != batch.instance_ids[3][0]
    assert np.isnan(batch.obj_local[0][1].numpy()).all()
    assert np.isfinite(batch.obj_local[0][0].numpy()).all()
    assert batch.cameras[0]["width"] == 128 and batch.cameras[0]["height"] == 64
    # Cameras are placed in the scene frame: the first is south of the second by ~11 m.
    d = batch.cam_local[1] - batch.cam_local[0]
    assert d[1].item() == pytest.approx(11.09, abs=0.05) and abs(d[0].item()) < 0.01


def test_augmentation_is_repeatable_per_seed_and_epoch(tmp_path: Path) -> None:
    cameras, annotations, scenes, _ = _write_scene(tmp_path)

    def make(seed: int) -> SceneDataset:
        return SceneDataset(scenes, cameras, annotations, lambda i: Path(cameras[i].image_path),
                            ["tree"], (64, 128), AugmentConfig(), seed=seed)

    a, b, c = make(1), make(1), make(2)
    va, vb, vc = a[0][0], b[0][0], c[0][0]
    np.testing.assert_array_equal(va.image, vb.image)
    assert va.heading_deg == vb.heading_deg
    assert va.heading_deg != vc.heading_deg
    a.set_epoch(1)
    assert a[0][0].heading_deg != va.heading_deg


def test_unreadable_image_is_a_data_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg at all")
    with pytest.raises(DataError, match="bad.jpg"):
        read_image_rgb(bad)
    with pytest.raises(DataError, match="missing.jpg"):
        read_image_rgb(tmp_path / "missing.jpg")
