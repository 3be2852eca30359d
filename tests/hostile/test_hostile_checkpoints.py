"""Checkpoints whose tensors hold NaN or inf (a diverged run, a damaged file): refused when
loaded, in one line naming the file and the first bad tensor, by every command that loads
one (map, eval --model, train --init-detector and --resume)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hostile_fixtures import assert_one_line
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.errors import DataError, RunError
from geograph_cli.mapping.store import partial_dir
from geograph_cli.model.checkpoint import (
    LAST_NAME,
    Checkpoint,
    first_non_finite,
    load_checkpoint,
    save_checkpoint,
)
from geograph_cli.model.pretrained import read_state_dict

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained",
        "--max-steps", "1", "--scenes-per-batch", "1"]
GEO_TENSOR = "geonet.mlp.0.weight"

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bad-weights")
    data = synth_data(root, cameras=4, width=256, height=128, seed=3)
    save_tiny_checkpoint(root / "good.pt", tiny_model(), ["tree"])
    return data


def _poisoned(source: Path, target: Path, name: str, value: float) -> Path:
    """source with one entry of tensor name set to value."""
    ckpt = load_checkpoint(source)
    state = dict(ckpt.model_state)
    state[name] = state[name].clone()
    state[name].view(-1)[0] = value
    ckpt.model_state = state
    save_checkpoint(target, ckpt)
    return target


# --- the check ---------------------------------------------------------------------------
def test_the_first_non_finite_tensor_is_named_through_nested_states() -> None:
    fine = {"a.weight": torch.ones(2), "steps": torch.tensor([3]), "empty": torch.zeros(0)}
    assert first_non_finite(fine, "") is None
    half = torch.ones(2, dtype=torch.float16)
    half[1] = float("inf")
    assert first_non_finite({"a": torch.ones(1), "b": half}, "") == "b"
    optimiser = {"state": {0: {"step": torch.tensor(1.0), "exp_avg": torch.ones(3)},
                           1: {"exp_avg_sq": torch.tensor([1.0, float("nan")])}},
                 "param_groups": [{"lr": 0.1, "params": [0, 1]}]}
    assert first_non_finite(optimiser, "optimizer_state") == \
        "optimizer_state.state.1.exp_avg_sq"
    assert first_non_finite(torch.tensor([1, 2]), "ints") is None  # integers cannot be NaN


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_checkpoint_with_non_finite_weights_is_refused_naming_the_tensor(
        city, tmp_path, value) -> None:
    bad = _poisoned(city.parent / "good.pt", tmp_path / "bad.pt", GEO_TENSOR, value)
    with pytest.raises(RunError) as info:
        load_checkpoint(bad)
    message = str(info.value)
    assert "bad.pt" in message and GEO_TENSOR in message and "\n" not in message


def test_a_checkpoint_with_a_non_finite_optimiser_state_is_refused(tmp_path) -> None:
    path = tmp_path / "opt.pt"
    save_checkpoint(path, Checkpoint("detector", {}, {"w": torch.ones(2)},
                                     optimizer_state={"state": {0: {
                                         "exp_avg": torch.tensor([float("nan")])}}}))
    with pytest.raises(RunError, match="optimizer_state.state.0.exp_avg"):
        load_checkpoint(path)


def test_a_weights_file_with_non_finite_tensors_is_refused(tmp_path) -> None:
    path = tmp_path / "imagenet.pth"
    torch.save({"_conv_stem.weight": torch.tensor([1.0, float("nan")])}, path)
    with pytest.raises(DataError, match=r"imagenet.pth: tensor _conv_stem.weight holds NaN"):
        read_state_dict(path)


# --- the commands ------------------------------------------------------------------------
def test_map_refuses_non_finite_weights_before_any_work(city, tmp_path, cli) -> None:
    bad = _poisoned(city.parent / "good.pt", tmp_path / "bad.pt", GEO_TENSOR, float("nan"))
    out = tmp_path / "m.gpkg"
    res = cli("map", city, "--model", bad, "--out", out, "--score-thr", "0.01")
    assert res.code == 1
    assert_one_line(res.stderr, "bad.pt", GEO_TENSOR, "NaN or infinite")
    assert not out.exists() and not partial_dir(out).exists()
    assert not list(tmp_path.glob("*.onnx"))  # no detector exported from bad weights


def test_eval_refuses_non_finite_weights(city, tmp_path, cli) -> None:
    bad = _poisoned(city.parent / "good.pt", tmp_path / "bad.pt", GEO_TENSOR, float("inf"))
    res = cli("eval", "--model", bad, "--data", city, "--split", "all")
    assert res.code == 1
    assert_one_line(res.stderr, "bad.pt", GEO_TENSOR)


def test_train_init_detector_refuses_non_finite_weights(city, tmp_path, cli) -> None:
    model = tiny_model()
    detector = save_tiny_checkpoint(tmp_path / "det.pt", model, ["tree"], kind="detector")
    name = next(iter(load_checkpoint(detector).model_state))
    bad = _poisoned(detector, tmp_path / "baddet.pt", name, float("nan"))
    out = tmp_path / "run"
    res = cli("train", "--data", city, "--out", out, "--stage", "detector", "--init-detector",
              bad, "--epochs", "1", *TINY)
    assert res.code == 1
    assert_one_line(res.stderr, "baddet.pt", name)
    assert not (out / LAST_NAME).exists()


def test_train_resume_refuses_non_finite_weights(city, tmp_path, cli) -> None:
    run = tmp_path / "run"
    res = cli("train", "--data", city, "--out", run, "--epochs", "1", *TINY)
    assert res.code == 0, res.stderr
    last = run / LAST_NAME
    _poisoned(last, last, GEO_TENSOR, float("nan"))
    before = last.read_bytes()
    res = cli("train", "--data", city, "--out", run, "--resume", "--epochs", "2",
              "--workers", "0")
    assert res.code == 1
    assert_one_line(res.stderr, str(last), GEO_TENSOR)
    assert last.read_bytes() == before  # refused, not overwritten
