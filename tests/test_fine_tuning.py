"""Fine-tuning a detector for real photos: weights carried across classes, several datasets
in one run, a class subset, photometric augmentation, and detector-only evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from geograph_cli.data.combined import combine_datasets, keep_classes
from geograph_cli.data.index import PreparedDataset
from geograph_cli.errors import RunError
from geograph_cli.metrics.detection import recall_by_size
from geograph_cli.model.checkpoint import DETECTOR_KIND, GEOGRAPH_KIND, Checkpoint
from geograph_cli.model.config import detector_preset
from geograph_cli.model.detector import EfficientDetNet
from geograph_cli.model.transfer import transferred_detector_state
from geograph_cli.training.samples import AugmentConfig, degrade_photo

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--workers", "0", "--no-pretrained"]


def tiny_config(num_classes: int, image_size: tuple[int, int] = (128, 256)):
    from dataclasses import replace

    return replace(detector_preset("cpu", num_classes=num_classes, image_size=image_size),
                   fpn_channels=16, fpn_cells=1, head_repeats=1, pretrained=False)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from geograph_cli.cli.main import run

    root = tmp_path_factory.mktemp("tiny")
    for args in (["synth", root / "world", "--cameras", "12", "--width", "256", "--height", "128",
                  "--seed", "5", "--val-fraction", "0.25", "--test-fraction", "0.25"],
                 ["prepare", root / "world", "--out", root / "data"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    return root / "data"


def test_shared_class_rows_and_every_other_layer_carry_over() -> None:
    torch.manual_seed(0)
    old = EfficientDetNet(tiny_config(1))
    ckpt = Checkpoint(GEOGRAPH_KIND, {"detector": old.config.to_dict()},
                      {f"detector.{k}": v for k, v in old.state_dict().items()},
                      classes=["tree"])
    new_cfg = tiny_config(3, image_size=(256, 256))  # another input size is allowed
    fresh = EfficientDetNet(new_cfg).state_dict()
    state, shared = transferred_detector_state(ckpt, "ref.pt", new_cfg,
                                               ["pole", "sign", "tree"], fresh)
    assert shared == ["tree"]
    EfficientDetNet(new_cfg).load_state_dict(state)  # every tensor fits
    old_w = old.state_dict()["class_head.predict.pointwise.weight"]
    new_w = state["class_head.predict.pointwise.weight"]
    anchors = new_cfg.anchors_per_cell
    for a in range(anchors):  # channel a * K + c (model.heads)
        assert torch.equal(new_w[a * 3 + 2], old_w[a])
        assert torch.equal(new_w[a * 3], fresh["class_head.predict.pointwise.weight"][a * 3])
    old_state = old.state_dict()
    for key in ("class_head.predict.depthwise.weight", "box_head.predict.pointwise.weight",
                next(k for k in old_state if k.startswith("backbone."))):
        assert torch.equal(state[key], old_state[key].float()), key


def test_transfer_refuses_other_architectures_and_disjoint_classes() -> None:
    old = EfficientDetNet(tiny_config(1))
    ckpt = Checkpoint(DETECTOR_KIND, old.config.to_dict(), old.state_dict(), classes=["tree"])
    from dataclasses import replace

    wider = replace(tiny_config(1), fpn_channels=24)
    with pytest.raises(RunError, match="differs from this run's"):
        transferred_detector_state(ckpt, "a.pt", wider, ["tree"],
                                   EfficientDetNet(wider).state_dict())
    cfg = tiny_config(1)
    with pytest.raises(RunError, match="share none"):
        transferred_detector_state(ckpt, "a.pt", cfg, ["sign"], EfficientDetNet(cfg).state_dict())


def test_combined_datasets_keep_every_record_under_distinct_ids(tiny_data: Path) -> None:
    one = PreparedDataset.open(tiny_data)
    both = combine_datasets([one, PreparedDataset.open(tiny_data)])
    assert len(both.cameras) == 2 * len(one.cameras)
    assert len(both.scenes) == 2 * len(one.scenes)
    assert both.classes == one.classes
    for image_id, camera in both.cameras.items():
        assert image_id.split(":", 1)[0] in ("0", "1") and camera.image_id == image_id
        assert Path(camera.image_path).is_absolute() and Path(camera.image_path).is_file()
        assert all(a.image_id == image_id for a in both.annotations[image_id])
    for scene in both.scenes:
        assert all(i in both.cameras for i in scene.image_ids)
    assert combine_datasets([one]) is one
    empty = keep_classes(one, [])
    assert empty.classes == [] and not any(empty.annotations.values())


def test_photometric_augmentation_keeps_shape_and_range_and_is_off_when_asked() -> None:
    rng = np.random.default_rng(0)
    image = rng.random((64, 96, 3), dtype=np.float32)
    cfg = AugmentConfig(blur=1.0, jpeg=1.0, noise=0.05, white_balance=0.2)
    out = degrade_photo(image, cfg, rng)
    assert out.shape == image.shape and out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 1.0 and not np.allclose(out, image)
    assert np.array_equal(degrade_photo(image, AugmentConfig.off(), rng), image)
    assert not AugmentConfig.off().any()
    # A config saved before a setting existed reads it as off.
    old = AugmentConfig.from_dict({"roll": True, "brightness": 0.2, "contrast": 0.2,
                                   "saturation": 0.2})
    assert old.jpeg == 0.0 and old.blur == 0.0 and old.roll
    with pytest.raises(ValueError, match="jpeg"):
        AugmentConfig(jpeg=1.5)


def test_recall_by_size_counts_each_box_in_its_height_bin() -> None:
    truths = [(np.array([[0, 0, 10, 10], [0, 0, 50, 100], [200, 0, 220, 40]], float),
               np.array([0, 0, 0]), np.array([False, False, True]))]
    preds = [(np.array([[0, 0, 50, 98], [1, 1, 10, 10], [0, 0, 50, 100]], float),
              np.array([0.9, 0.2, 0.8]), np.array([0, 0, 0]))]
    sizes = recall_by_size(preds, truths, 0, score_threshold=0.3, edges_px=(0, 16, 64, 1e9))
    # The 10 px box is found only below the score cut; the difficult one is not counted;
    # two detections on the 100 px box find it once.
    assert sizes.total.tolist() == [1, 0, 1] and sizes.found.tolist() == [0, 0, 1]
    assert np.isnan(sizes.recall[1]) and sizes.recall[2] == 1.0


def test_detector_run_fine_tunes_on_two_datasets_and_is_scored_alone(cli, tiny_data: Path,
                                                                    tmp_path: Path) -> None:
    start = tmp_path / "start"
    res = cli("train", "--stage", "detector", "--data", tiny_data, "--max-steps", "1",
              "-o", start, *TINY)
    assert res.code == 0, res.stderr
    run = tmp_path / "tuned"
    res = cli("train", "--stage", "detector", "--data", tiny_data, "--data", tiny_data,
              "--classes", "tree", "--init-detector", start, "--max-steps", "1", "-o", run,
              *TINY)
    assert res.code == 0, res.stderr
    assert "detector initialised from" in res.stderr
    config = json.loads((run / "config.json").read_text())
    assert config["data"] == [str(tiny_data), str(tiny_data)] and config["classes"] == ["tree"]
    res = cli("eval", "--model", run, "--data", tiny_data, "--split", "test",
              "--json", tmp_path / "eval.json")
    assert res.code == 0, res.stderr
    assert "detector-only run" in res.stderr and "Traceback" not in res.stderr
    ours = json.loads((tmp_path / "eval.json").read_text())["model"]["methods"]["ours"]
    assert 0.0 <= ours["det_map"] <= 1.0 and 0.0 <= ours["det_map_50_95"] <= 1.0


def test_an_unknown_class_to_train_is_refused_by_name(cli, tiny_data: Path, tmp_path: Path
                                                      ) -> None:
    res = cli("train", "--stage", "detector", "--data", tiny_data, "--classes", "tree,lamp",
              "--max-steps", "1", "-o", tmp_path / "r", *TINY)
    assert res.code == 2
    assert "--classes: lamp not in the data's classes (tree)" in res.stderr
    assert not (tmp_path / "r").exists()


def test_the_word_reference_names_the_packaged_model_unless_a_path_has_that_name(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from geograph_cli.model.checkpoint import resolve_checkpoint
    from geograph_cli.model.reference import REFERENCE_MODEL

    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint(Path("reference")) == REFERENCE_MODEL
    (tmp_path / "reference").mkdir()
    (tmp_path / "reference" / "best.pt").write_bytes(b"")
    assert resolve_checkpoint(Path("reference")) == Path("reference") / "best.pt"


def test_json_reports_are_strict_json_with_null_for_a_missing_figure(tmp_path: Path) -> None:
    from geograph_cli.export.jsonfile import strict_json, write_json

    payload = {"a": float("nan"), "b": [1.0, float("inf"), np.float32(2.5)],
               "c": {"d": np.float64("nan"), "e": "text"}, "n": np.int64(3)}
    write_json(tmp_path / "r.json", payload)
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None, 2.5], "c": {"d": None, "e": "text"},
                                "n": 3}
    assert strict_json((1.0, float("-inf"))) == [1.0, None]
