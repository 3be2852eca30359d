"""The packaged reference model: present, small, fp16, and a model that loads and maps."""

from __future__ import annotations

import torch

from geograph_cli.model.checkpoint import (
    Checkpoint,
    inference_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from geograph_cli.model.loading import load_model
from geograph_cli.model.reference import REFERENCE_MODEL

MAX_BYTES = 10 * 1024 * 1024


def test_the_reference_model_ships_small_in_fp16_and_loads() -> None:
    assert REFERENCE_MODEL.is_file()
    assert REFERENCE_MODEL.stat().st_size <= MAX_BYTES
    ckpt = load_checkpoint(REFERENCE_MODEL)
    assert ckpt.model_kind == "geograph" and ckpt.classes == ["tree"]
    assert ckpt.optimizer_state is None
    floats = [t for t in ckpt.model_state.values() if t.is_floating_point()]
    assert floats and all(t.dtype == torch.float16 for t in floats)
    loaded = load_model(REFERENCE_MODEL, torch.device("cpu"), require="geograph")
    # Loading casts back to the model's float32.
    assert all(p.dtype == torch.float32 for p in loaded.model.parameters())
    assert tuple(loaded.config.detector.image_size) == (384, 512)


def test_inference_checkpoint_halves_floats_and_keeps_the_rest(tmp_path) -> None:
    from map_fixtures import tiny_model

    model = tiny_model()
    full = Checkpoint("geograph", model.config.to_dict(), model.state_dict(),
                      optimizer_state={"state": {}}, epoch=3, step=7, classes=["tree"],
                      metrics={"val_det_map": 0.5}, rng_state={"torch": 1})
    small = inference_checkpoint(full)
    assert small.optimizer_state is None and small.rng_state == {}
    assert (small.epoch, small.step, small.classes, small.metrics) == (3, 7, ["tree"],
                                                                      {"val_det_map": 0.5})
    save_checkpoint(tmp_path / "small.pt", small)
    restored = load_model(tmp_path / "small.pt", torch.device("cpu"))
    for name, tensor in model.state_dict().items():
        back = restored.model.state_dict()[name]
        if tensor.is_floating_point():
            assert torch.allclose(back, tensor, rtol=1e-3, atol=1e-3), name
        else:
            assert torch.equal(back, tensor), name
