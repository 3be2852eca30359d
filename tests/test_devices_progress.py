"""--device and --amp (runtime), -q/-v, and progress: one line per stage off a terminal."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
import torch
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model
from rich.console import Console

from geograph_cli import runtime
from geograph_cli.cli import console
from geograph_cli.cli.progress import Stages
from geograph_cli.errors import RunError, UsageError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LOW = ["--score-thr", "0.01", "--limit", "4"]
TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("devices")
    data = synth_data(root, cameras=8, width=256, height=128, seed=3)
    save_tiny_checkpoint(root / "tiny.pt", tiny_model(), ["tree"])
    return data


def _model(city: Path) -> Path:
    return city.parent / "tiny.pt"


# --- runtime: device names and resolution ---------------------------------------------
@pytest.mark.parametrize("name", ["auto", "CPU", " cuda ", "cuda:0", "cuda:12", "mps"])
def test_device_names_accepted(name) -> None:
    assert runtime.check_device_name(name) == name.strip().lower()


@pytest.mark.parametrize("name", ["tpu", "gpu", "cuda:", "cuda:-1", "cuda:x", "cuda0", ""])
def test_device_names_refused(name) -> None:
    with pytest.raises(UsageError, match="auto\\|cpu\\|cuda\\|cuda:N\\|mps"):
        runtime.check_device_name(name)


def test_cpu_and_auto_resolve_here() -> None:
    assert runtime.pick_device("cpu") == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert runtime.pick_device("auto").type == expected


@no_cuda
@pytest.mark.parametrize("name", ["cuda", "cuda:1"])
def test_absent_cuda_names_the_device(name) -> None:
    with pytest.raises(RunError, match=f"--device {name}: no CUDA device"):
        runtime.pick_device(name)


def test_mps_absent_names_the_device() -> None:
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        pytest.skip("this machine has MPS")
    with pytest.raises(RunError, match="--device mps"):
        runtime.pick_device("mps")


def test_cuda_index_checked_against_the_machine(monkeypatch) -> None:
    """cuda:N on a (pretended) one-GPU machine: N=0 is taken, N=1 refused; under torchrun
    an index is a usage error (each process has its own GPU)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert runtime.pick_device("cuda:0") == torch.device("cuda", 0)
    assert runtime.pick_device("cuda", runtime.DistributedContext(1, 2, 1)) == \
        torch.device("cuda", 1)
    with pytest.raises(RunError, match="1 CUDA device"):
        runtime.pick_device("cuda:1")
    with pytest.raises(UsageError, match="torchrun"):
        runtime.pick_device("cuda:0", runtime.DistributedContext(0, 2, 0))


def test_amp_policy(monkeypatch) -> None:
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    assert runtime.amp_dtype(cpu, True) is None and runtime.amp_dtype(gpu, False) is None
    assert "ignored on cpu" in (runtime.amp_note(cpu, True) or "")
    assert runtime.amp_note(cpu, False) is None and runtime.amp_note(gpu, True) is None
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert runtime.amp_dtype(gpu, True) == torch.bfloat16
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert runtime.amp_dtype(gpu, True) == torch.float16


# --- the commands' --device / --amp -----------------------------------------------------
@no_cuda
def test_map_eval_train_on_absent_cuda_exit_1_naming_it(cli, city, tmp_path) -> None:
    for args in (["map", city, "--model", _model(city), "-o", tmp_path / "m.gpkg",
                  "--device", "cuda"],
                 ["eval", "--model", _model(city), "--data", city, "--device", "cuda:1"],
                 ["train", "--data", city, "-o", tmp_path / "r", "--device", "cuda", *TINY]):
        res = cli(*args)
        lines = res.stderr.strip().splitlines()
        assert res.code == 1 and len(lines) == 1, res.stderr
        assert "--device cuda" in lines[0] and "no CUDA device" in lines[0]
    assert not (tmp_path / "m.gpkg").exists()


def test_eval_runs_on_the_given_device(cli, city) -> None:
    res = cli("eval", "--model", _model(city), "--data", city, "--split", "all",
              "--device", "cpu")
    assert res.code == 0, res.stderr
    assert "on cpu" in res.stderr


def test_amp_on_cpu_is_ignored_with_a_note(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "-o", tmp_path / "m.gpkg", "--amp", *LOW)
    assert res.code == 0, res.stderr
    assert "--amp is for CUDA devices: ignored on cpu" in res.stderr


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_map_runs_under_autocast(cli, city, tmp_path, monkeypatch, dtype) -> None:
    """The --amp code path of map (autocast around the model's forwards), run on the CPU,
    which has both autocast dtypes: low-precision outputs reach no numpy call; the map is
    written. (Training under autocast: tests/test_trainer.py.)"""
    monkeypatch.setattr(runtime, "amp_dtype", lambda device, amp: dtype if amp else None)
    monkeypatch.setattr(runtime, "amp_note", lambda device, amp: None)
    res = cli("map", city, "--model", _model(city), "-o", tmp_path / "m.gpkg", "--amp", *LOW)
    assert res.code == 0, res.stderr
    assert (tmp_path / "m.gpkg").is_file()


# --- -q / -v and progress ----------------------------------------------------------------
def test_map_progress_one_line_per_stage_off_a_terminal(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "-o", tmp_path / "m.gpkg", "--verbose",
              *LOW)
    assert res.code == 0, res.stderr
    assert "seconds per stage: read" in res.stderr  # -v: the timings
    assert console.verbosity() == console.VERBOSE
    starts = [line.split(":")[0] for line in res.stderr.splitlines()]
    for stage in ("read", "detect", "associate", "merge", "write"):
        assert starts.count(stage) == 1, (stage, res.stderr)
    order = [s for s in starts if s in ("read", "detect", "associate", "refine", "merge",
                                        "write")]
    assert order[:3] == ["read", "detect", "associate"] and order[-2:] == ["merge", "write"]
    assert "detect: 4 image(s)" in res.stderr
    assert "\r" not in res.stderr and "━" not in res.stderr  # no bar drawn


def test_quiet_keeps_data_and_errors(cli, city, tmp_path) -> None:
    res = cli("map", city, "--model", _model(city), "-o", tmp_path / "q.gpkg", "-q", *LOW)
    assert res.code == 0 and res.stderr == "", res.stderr
    # The map is the data; its summary table is a report, which -q drops.
    assert res.stdout == "" and (tmp_path / "q.gpkg").is_file()
    res = cli("map", city, "--model", _model(city), "-o", tmp_path / "q.gpkg", "-q")
    assert res.code == 2 and "--overwrite" in res.stderr  # errors still show under -q
    res = cli("group", city, "-q")
    assert res.code == 0 and res.stderr == "" and "scenes" in res.stdout
    assert console.verbosity() == console.QUIET
    cli("group", city)  # the next command starts at the normal level again
    assert console.verbosity() == console.NORMAL


def test_prepare_shows_reading_copying_and_the_index(cli, city, tmp_path) -> None:
    res = cli("prepare", city.parent / "world", "-o", tmp_path / "data", "--copy")
    assert res.code == 0, res.stderr
    assert "read: 8 image(s)" in res.stderr
    assert "copy: 8 image(s)" in res.stderr and "index: " in res.stderr


def test_stages_on_a_terminal_draw_bars_and_keep_the_summaries() -> None:
    buffer = io.StringIO()
    term = Console(file=buffer, force_terminal=True, width=100)
    stages = Stages(console=term)
    stages.start("detect", 3, unit="img")
    stages.advance(3)
    stages.finish("3 image(s), 7 detection(s)")
    with stages.stage("write"):
        pass
    stages.close()
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", buffer.getvalue())  # colours, cursor
    assert "✓ detect: 3 image(s), 7 detection(s) (" in text and "✓ write (" in text
    assert "━" in text  # the live bar was drawn
