"""Torn logs, class names, umask, deleted images."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import pytest
from dataset_fixtures import VocObject
from hostile_fixtures import VocImage, assert_one_line, make_voc

from geograph_cli.data.index import PreparedDataset
from geograph_cli.model.checkpoint import LAST_NAME, Checkpoint, load_checkpoint, save_checkpoint
from geograph_cli.training import loop

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained",
        "--max-steps", "1", "--scenes-per-batch", "1"]

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


def _run(args: list[str]) -> None:
    from geograph_cli.cli.main import run

    with pytest.raises(SystemExit) as exit_info:
        run([str(a) for a in args])
    assert exit_info.value.code in (0, None)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A prepared city (images copied into it) and a 2-step run on it, made at umask 022."""
    root = tmp_path_factory.mktemp("hostile-train")
    _run(["synth", root / "world", "--cameras", "8", "--width", "256", "--height", "128",
          "--seed", "5", "--val-fraction", "0", "--test-fraction", "0"])
    old = os.umask(0o022)
    try:
        _run(["prepare", root / "world", "--out", root / "data", "--copy"])
        _run(["train", "--data", root / "data", "--out", root / "run", "--epochs", "1", *TINY])
    finally:
        os.umask(old)
    return {"data": root / "data", "run": root / "run", "root": root}


def test_run_files_follow_the_umask(tiny) -> None:
    for name in ("last.pt", "best.pt", "log.jsonl", "log.csv", "config.json"):
        assert stat.S_IMODE((tiny["run"] / name).stat().st_mode) == 0o644, name
    assert stat.S_IMODE((tiny["root"] / "world").stat().st_mode) == 0o755  # synth's mkdtemp


def test_torn_last_log_line_does_not_break_resume(tiny, tmp_path, cli) -> None:
    run = tmp_path / "run"
    shutil.copytree(tiny["run"], run)
    with (run / "log.jsonl").open("a") as fh:
        fh.write('{"epoch": 2, "train_to')  # what a kill -9 mid-append left
    res = cli("train", "--data", tiny["data"], "--out", run, "--resume", "--epochs", "2",
              "--max-steps", "2", "--workers", "0")
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    assert load_checkpoint(run / LAST_NAME).epoch == 2


def test_checkpoint_is_saved_before_the_log(tiny, tmp_path, cli, monkeypatch) -> None:
    def disk_full(path: Path, text: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(loop, "_atomic_text", disk_full)
    run = tmp_path / "run"
    res = cli("train", "--data", tiny["data"], "--out", run, "--epochs", "1", *TINY)
    assert res.code == 1
    assert_one_line(res.stderr, "log.jsonl", "No space left on device", "checkpoint is saved")
    assert load_checkpoint(run / LAST_NAME).epoch == 1  # the epoch was not lost


def _oak_data(root: Path, cli) -> Path:
    """A prepared dataset of one class, 'oak' (the tiny run knows 'tree')."""
    src = make_voc(root / "oaks", [VocImage(f"p{i}", objects=[VocObject(name="oak")])
                                   for i in range(4)], {"train": [f"p{i}" for i in range(4)]})
    assert cli("prepare", src, "--out", root / "oakdata").code == 0
    return root / "oakdata"


def test_resume_with_other_class_names_is_refused(tiny, tmp_path, cli) -> None:
    oaks = _oak_data(tmp_path, cli)
    assert PreparedDataset.open(oaks).classes == ["oak"]
    run = tmp_path / "run"
    shutil.copytree(tiny["run"], run)
    before = (run / LAST_NAME).read_bytes()
    res = cli("train", "--data", oaks, "--out", run, "--resume", "--epochs", "2",
              "--workers", "0")
    assert res.code == 1
    assert_one_line(res.stderr, "--resume", "tree", "oak")
    assert (run / LAST_NAME).read_bytes() == before


def test_init_detector_compares_class_names(tiny, tmp_path, cli) -> None:
    fake = tmp_path / "det.pt"  # a detector run of the same class count, another class
    save_checkpoint(fake, Checkpoint("detector", {}, {}, classes=["oak"]))
    res = cli("train", "--data", tiny["data"], "--out", tmp_path / "r", "--init-detector",
              fake, "--epochs", "1", *TINY)
    assert res.code == 1
    assert_one_line(res.stderr, "det.pt", "oak", "tree")


def test_image_deleted_after_prepare_is_skipped_and_counted(tiny, tmp_path, cli,
                                                           caplog) -> None:
    data = tmp_path / "data"
    shutil.copytree(tiny["data"], data)
    ds = PreparedDataset.open(data)
    victim = ds.scenes_in("train")[0].image_ids[0]
    ds.image_path(victim).unlink()
    res = cli("train", "--data", data, "--out", tmp_path / "run", "--epochs", "1", *TINY)
    assert res.code == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["skipped_images"] == {"missing image": 1}
    assert "skipped images" in res.stderr and "1 missing image" in res.stderr
    warned = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(warned) == 1 and victim in warned[0] and "image file not found" in warned[0]
    assert "Traceback" not in res.stderr
