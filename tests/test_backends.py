"""Detector backends (torch, ONNX Runtime, OpenVINO): the same outputs, detections and map
as torch's; the cached ONNX export; choosing a backend and the errors for a missing one.

The ONNX runtimes are optional (the 'fast' extra): their tests skip where they are absent.
Tolerances (float32 everywhere; the runtimes reorder sums and fuse ops): network outputs
within 1e-3 absolute (logits of magnitude ~10), decoded boxes within 0.01 px, scores within
1e-4, and map objects within 1 cm of torch's.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
import torch
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.errors import RunError
from geograph_cli.geometry import haversine_m
from geograph_cli.mapping.detect import BatchDetector, read_model_input
from geograph_cli.model import backends as backends_module
from geograph_cli.model import export_onnx
from geograph_cli.model.backends import (
    FASTEST_FIRST,
    TorchBackend,
    installed_backends,
    make_backend,
    resolve_backend,
)
from geograph_cli.model.export_onnx import cached_detector_onnx, onnx_cache_name

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ONNX_BACKENDS = [
    pytest.param(name, marks=pytest.mark.skipif(
        not backends_module.is_installed(name), reason=f"{name} is not installed "
                                                       f"(pip install 'geograph[fast]')"))
    for name in ("onnxruntime", "openvino")]
CPU = torch.device("cpu")
OUTPUT_ATOL = 1e-3
BOX_ATOL = 0.01  # px
SCORE_ATOL = 1e-4
MAP_TOL_M = 0.01


def spread_model():  # noqa: ANN201 - a GeoGraphModel
    """The tiny random model with its class logits spread over ~±10, so detections are
    well separated in score (random heads score every anchor ~0.01: near ties whose top-k
    order float rounding could flip) and a 0.3 threshold keeps a few per image."""
    model = tiny_model()
    head = model.detector.class_head.predict.pointwise
    with torch.no_grad():
        generator = torch.Generator().manual_seed(0)
        probe = model.detector(torch.randn(1, 3, 128, 256, generator=generator))
        spread = float((probe.cls_logits - head.bias[0]).std())
        head.weight.mul_(4.0 / spread)
        head.bias.fill_(-4.0)
    return model


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared synthetic city of 8 panoramas at 256x128 and a spread model beside it."""
    root = tmp_path_factory.mktemp("backends")
    data = synth_data(root, cameras=8, width=256, height=128, seed=4)
    save_tiny_checkpoint(root / "model.pt", spread_model(), ["tree"])
    return data


@pytest.fixture(scope="module")
def images(city: Path) -> torch.Tensor:
    """(3, 3, 128, 256) model inputs: three real synthetic panoramas."""
    files = sorted((city.parent / "world" / "Images").glob("*.jpg"))[:3]
    return torch.stack([read_model_input(f, (128, 256))[0] for f in files])


def test_torch_backend_equals_the_eval_model(images) -> None:
    model = spread_model()
    with torch.no_grad():
        reference = model.detector.eval()(images)
    output = TorchBackend(model.detector, CPU)(images)
    for got, want in zip([*output.features, output.cls_logits, output.box_deltas],
                         [*reference.features, reference.cls_logits, reference.box_deltas],
                         strict=True):
        torch.testing.assert_close(got, want, atol=OUTPUT_ATOL, rtol=1e-4)


def test_torch_autocast_gives_float32_outputs_close_to_float32(images) -> None:
    model = spread_model()
    want = TorchBackend(model.detector, CPU)(images)
    got = TorchBackend(model.detector, CPU, autocast=torch.bfloat16)(images)
    assert got.cls_logits.dtype == torch.float32 and got.features[0].dtype == torch.float32
    # bfloat16 keeps 8 bits of mantissa: logits of magnitude ~10 move by a few tenths.
    assert float((got.cls_logits - want.cls_logits).abs().max()) < 1.0
    assert not torch.equal(got.cls_logits, want.cls_logits)


@pytest.mark.parametrize("backend", ONNX_BACKENDS)
def test_onnx_backend_matches_torch_outputs_and_detections(backend, city, images,
                                                           tmp_path) -> None:
    model = spread_model()
    checkpoint = save_tiny_checkpoint(tmp_path / "m.pt", model, ["tree"])
    runner = make_backend(backend, model.detector, CPU, checkpoint, threads=1)
    torch_runner = TorchBackend(model.detector, CPU)
    for batch in (images, images[:1]):  # the exported graph takes any batch size
        got, want = runner(batch), torch_runner(batch)
        pairs = zip([*got.features, got.cls_logits, got.box_deltas],
                    [*want.features, want.cls_logits, want.box_deltas], strict=True)
        for g, w in pairs:
            assert g.shape == w.shape
            assert float((g - w).abs().max()) <= OUTPUT_ATOL
    # The same detections through the library's decoding, NMS and feature gather.
    ours = BatchDetector(model, 0.3, 0.5, backend=runner)(images)
    theirs = BatchDetector(model, 0.3, 0.5)(images)
    assert sum(len(s) for _, s, _, _ in theirs) >= 6  # a few per image
    for (b1, s1, l1, f1), (b2, s2, l2, f2) in zip(ours, theirs, strict=True):
        assert len(s1) == len(s2)
        assert np.abs(b1 - b2).max(initial=0) <= BOX_ATOL
        assert np.abs(s1 - s2).max(initial=0) <= SCORE_ATOL
        assert np.array_equal(l1, l2)
        assert np.abs(f1.astype(np.float32) - f2.astype(np.float32)).max(initial=0) <= 1e-2


@pytest.mark.parametrize("backend", ONNX_BACKENDS)
def test_the_map_is_torchs_within_a_centimetre(backend, cli, city, tmp_path) -> None:
    model = city.parent / "model.pt"
    maps = {}
    for name in ("torch", backend):
        out = tmp_path / f"{name}.gpkg"
        res = cli("map", city, "--model", model, "--out", out, "--backend", name,
                  "--threads", "1", "--workers", "0")
        assert res.code == 0, res.stderr
        maps[name] = gpd.read_file(out, layer="objects")
    ref, got = maps["torch"], maps[backend]
    assert len(ref) >= 3 and len(got) == len(ref)
    assert got["n_views"].tolist() == ref["n_views"].tolist()
    error = haversine_m(got.geometry.y.to_numpy(), got.geometry.x.to_numpy(),
                        ref.geometry.y.to_numpy(), ref.geometry.x.to_numpy())
    assert np.max(error) < MAP_TOL_M
    np.testing.assert_allclose(got["score"], ref["score"], atol=1e-3)


def test_auto_picks_the_fastest_installed_and_says_so(cli, city, tmp_path, monkeypatch
                                                      ) -> None:
    monkeypatch.setattr(backends_module, "is_installed", lambda name: name == "torch")
    assert installed_backends() == ["torch"]
    assert resolve_backend("auto", CPU) == "torch"
    res = cli("map", city, "--model", city.parent / "model.pt", "--out",
              tmp_path / "m.gpkg", "--workers", "0")
    assert res.code == 0, res.stderr
    assert "detector backend torch (the fastest installed" in res.stderr
    monkeypatch.undo()
    assert resolve_backend("auto", CPU) == installed_backends()[0]
    assert installed_backends()[-1] == "torch" and set(installed_backends()) <= set(FASTEST_FIRST)
    # On a GPU, torch (the runtimes' CPU speed-ups do not apply there).
    assert resolve_backend("auto", torch.device("cuda")) == "torch"


def test_a_runtime_that_is_missing_or_cannot_run_there_is_a_one_line_error(
        cli, city, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(backends_module, "is_installed", lambda name: name == "torch")
    res = cli("map", city, "--model", city.parent / "model.pt", "--out",
              tmp_path / "m.gpkg", "--backend", "openvino")
    assert res.code == 1
    assert res.stderr.strip().splitlines()[-1].endswith(
        "--backend openvino: openvino is not installed (pip install 'geograph[fast]')")
    assert not (tmp_path / "m.gpkg").exists()
    monkeypatch.setattr(backends_module, "is_installed", lambda name: True)
    with pytest.raises(RunError, match="CPU only"):
        resolve_backend("openvino", torch.device("cuda"))
    with pytest.raises(RunError, match="expected one of"):
        resolve_backend("tensorrt", CPU)


@pytest.mark.parametrize(("args", "message"), [
    (["--backend", "tensorrt"], "'tensorrt' is not one of 'auto', 'torch', 'onnxruntime'"),
    (["--threads", "0"], "--threads must be positive"),
])
def test_bad_backend_options_exit_2(cli, city, tmp_path, args, message) -> None:
    res = cli("map", city, "--model", city.parent / "model.pt", "--out",
              tmp_path / "m.gpkg", *args)
    assert res.code == 2
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1


# --- the cached export ---------------------------------------------------------------

needs_onnx = pytest.mark.skipif(
    importlib.util.find_spec("onnx") is None,
    reason="onnx (torch's exporter writes with it) is not installed (pip install "
           "'geograph[fast]')")


@needs_onnx
def test_export_is_cached_beside_the_checkpoint_by_hash_and_size(tmp_path) -> None:
    model = tiny_model()
    checkpoint = save_tiny_checkpoint(tmp_path / "m.pt", model, ["tree"])
    first = cached_detector_onnx(model.detector, checkpoint, (128, 256))
    assert first.exported and not first.fallback and first.path.parent == tmp_path
    assert first.path.name == onnx_cache_name(checkpoint, (128, 256))
    stamp = first.path.stat().st_mtime_ns
    again = cached_detector_onnx(model.detector, checkpoint, (128, 256))
    assert again.path == first.path and not again.exported
    assert first.path.stat().st_mtime_ns == stamp
    # Another input size, or other weights under the same file name, is another file.
    assert onnx_cache_name(checkpoint, (256, 512)) != first.path.name
    with torch.no_grad():
        model.detector.box_head.predict.pointwise.bias.add_(1.0)
    save_tiny_checkpoint(checkpoint, model, ["tree"])
    assert onnx_cache_name(checkpoint, (128, 256)) != first.path.name
    # Written by rename: no temporary file is left.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["m.pt", first.path.name])


@needs_onnx
def test_read_only_checkpoint_folder_falls_back_to_the_cache_dir(tmp_path, monkeypatch
                                                                 ) -> None:
    model = tiny_model()
    folder = tmp_path / "models"
    folder.mkdir()
    checkpoint = save_tiny_checkpoint(folder / "m.pt", model, ["tree"])
    real_mkstemp = export_onnx.tempfile.mkstemp

    def refuse(*args: object, dir: str | Path, **kwargs: object):  # noqa: A002, ANN202
        if Path(dir) == folder:  # root ignores chmod: refuse as a read-only folder would
            raise PermissionError(13, "Permission denied")
        return real_mkstemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(export_onnx.tempfile, "mkstemp", refuse)
    cached = cached_detector_onnx(model.detector, checkpoint, (128, 256), tmp_path / "cache")
    assert cached.fallback and cached.exported
    assert cached.path.parent == tmp_path / "cache" / "onnx"
    assert sorted(p.name for p in folder.iterdir()) == ["m.pt"]
    notes: list[str] = []
    if installed_backends()[0] != "torch":
        make_backend(installed_backends()[0], model.detector, CPU, checkpoint, 1,
                     tmp_path / "cache", note=notes.append)
        assert notes == [f"detector ONNX: {cached.path} (the checkpoint's folder is "
                         f"read-only: user cache)"]
    # Neither writable: one error naming both folders.
    monkeypatch.setattr(export_onnx.tempfile, "mkstemp",
                        lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "denied")))
    with pytest.raises(RunError, match="cannot write the detector's ONNX file"):
        cached_detector_onnx(model.detector, checkpoint, (64, 128), tmp_path / "cache")


def test_an_interrupted_export_leaves_nothing(tmp_path, monkeypatch) -> None:
    model = tiny_model()
    checkpoint = save_tiny_checkpoint(tmp_path / "m.pt", model, ["tree"])

    def half_written(module: object, args: object, path: str, **kwargs: object) -> None:
        Path(path).write_bytes(b"\x08\x07half")
        raise KeyboardInterrupt

    monkeypatch.setattr(export_onnx.torch.onnx, "export", half_written)
    with pytest.raises(KeyboardInterrupt):
        cached_detector_onnx(model.detector, checkpoint, (128, 256))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.pt"]


@pytest.mark.parametrize("backend", ONNX_BACKENDS)
def test_a_broken_cached_file_is_an_error_naming_it(backend, tmp_path) -> None:
    model = tiny_model()
    checkpoint = save_tiny_checkpoint(tmp_path / "m.pt", model, ["tree"])
    broken = tmp_path / onnx_cache_name(checkpoint, (128, 256))
    broken.write_bytes(b"not an onnx file")
    with pytest.raises(RunError, match="delete it to export it again") as info:
        make_backend(backend, model.detector, CPU, checkpoint, 1)
    assert str(broken) in str(info.value)


@pytest.mark.parametrize("backend", ONNX_BACKENDS)
def test_map_with_a_broken_cached_file_stops_before_writing(backend, cli, city, tmp_path
                                                            ) -> None:
    model = tmp_path / "model.pt"
    model.write_bytes((city.parent / "model.pt").read_bytes())
    (tmp_path / onnx_cache_name(model, (128, 256))).write_bytes(b"truncated")
    out = tmp_path / "out" / "m.gpkg"
    res = cli("map", city, "--model", model, "--out", out, "--backend", backend)
    assert res.code == 1
    assert "delete it to export it again" in res.stderr.strip().splitlines()[-1]
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_user_cache_dir_follows_the_environment(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("GEOGRAPH_CACHE", str(tmp_path / "g"))
    assert export_onnx.user_cache_dir() == tmp_path / "g"
    monkeypatch.delenv("GEOGRAPH_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert export_onnx.user_cache_dir() == tmp_path / "x" / "geograph"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert export_onnx.user_cache_dir() == Path(os.path.expanduser("~")) / ".cache" / "geograph"
