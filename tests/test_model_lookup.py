"""A model when none is named: the newest run, $GEOGRAPH_RUNS, the reference model, a clear
error without any; train without --out numbers its runs; the README's two-line workflow."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.errors import UsageError
from geograph_cli.model import runs
from geograph_cli.model.checkpoint import BEST_NAME, LAST_NAME

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]
LOW = ["--score-thr", "0.01", "--limit", "3"]


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared street of 8 panoramas at 256x128 (train split only)."""
    return synth_data(tmp_path_factory.mktemp("lookup"), cameras=8, width=256, height=128,
                      seed=4)


@pytest.fixture(scope="module")
def tiny_pt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("pt") / "tiny.pt", tiny_model(),
                                ["tree"])


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty working folder, no $GEOGRAPH_RUNS, and no reference model in the package."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(runs.RUNS_ENV, raising=False)
    monkeypatch.setattr(runs, "REFERENCE_MODEL", tmp_path / "no-reference.pt")
    return tmp_path


def _run_folder(root: Path, name: str, source: Path, age_s: float, kind: str = "geograph",
                file: str = BEST_NAME) -> Path:
    """root/name/<file>, a copy of source, last modified age_s seconds ago."""
    folder = root / name
    folder.mkdir(parents=True)
    (folder / file).write_bytes(source.read_bytes())
    (folder / "config.json").write_text(json.dumps({"model_kind": kind}))
    stamp = os.path.getmtime(folder / file) - age_s
    os.utime(folder / file, (stamp, stamp))
    return folder / file


def test_newest_geograph_best_is_chosen(workdir, tiny_pt) -> None:
    root = workdir / "runs"
    _run_folder(root, "old", tiny_pt, age_s=100)
    newest = _run_folder(root, "new", tiny_pt, age_s=10)
    _run_folder(root, "detector", tiny_pt, age_s=1, kind="detector")  # map cannot use it
    _run_folder(root, "unvalidated", tiny_pt, age_s=0, file=LAST_NAME)  # no best.pt
    assert runs.runs_root().absolute() == root
    assert runs.newest_run(root) == newest
    choice = runs.default_model()
    assert choice.path == Path("runs/new/best.pt") and "runs/new/best.pt" in choice.note


def test_env_var_names_the_runs_folder(workdir, tiny_pt, monkeypatch) -> None:
    _run_folder(workdir / "runs", "here", tiny_pt, age_s=0)
    elsewhere = _run_folder(workdir / "elsewhere", "r", tiny_pt, age_s=1000)
    monkeypatch.setenv(runs.RUNS_ENV, str(workdir / "elsewhere"))
    assert runs.default_model().path == elsewhere
    assert runs.next_run_dir() == workdir / "elsewhere" / "train"


def test_reference_model_then_error(workdir, tiny_pt, monkeypatch) -> None:
    with pytest.raises(UsageError) as err:
        runs.default_model()
    message = str(err.value)
    assert "geograph train" in message and "geograph demo" in message
    assert str(workdir / "runs") in message and "\n" not in message
    monkeypatch.setattr(runs, "REFERENCE_MODEL", tiny_pt)
    choice = runs.default_model()
    assert choice.path == tiny_pt and "reference model" in choice.note
    assert "trained on" in choice.note and "--init-detector reference" in choice.note


def test_next_run_dir_numbers_like_ultralytics(tmp_path) -> None:
    assert runs.next_run_dir(tmp_path) == tmp_path / "train"
    (tmp_path / "train").mkdir()
    assert runs.next_run_dir(tmp_path) == tmp_path / "train"  # empty: reused
    (tmp_path / "train" / LAST_NAME).write_text("x")
    assert runs.next_run_dir(tmp_path) == tmp_path / "train2"
    (tmp_path / "train2").mkdir()
    (tmp_path / "train2" / "log.csv").write_text("x")
    assert runs.next_run_dir(tmp_path) == tmp_path / "train3"


def test_map_and_eval_use_the_newest_run(cli, city, workdir, tiny_pt) -> None:
    _run_folder(workdir / "runs", "old", tiny_pt, age_s=100)
    newest = _run_folder(workdir / "runs", "new", tiny_pt, age_s=1)
    res = cli("map", city, "-o", "trees.gpkg", *LOW)
    assert res.code == 0, res.stderr
    relative = newest.relative_to(workdir)  # shown as the user would type it
    assert f"using the newest run's model {relative}" in res.stderr
    assert (workdir / "trees.gpkg").is_file()
    res = cli("eval", "--data", city, "--split", "all", "--device", "cpu")
    assert res.code == 0, res.stderr
    assert str(relative) in res.stderr and "on cpu" in res.stderr


def test_map_without_any_model_is_one_line_exit_2(cli, city, workdir) -> None:
    res = cli("map", city, "-o", "trees.gpkg")
    assert res.code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no model" in lines[0] and "geograph train" in lines[0]
    assert not (workdir / "trees.gpkg").exists()
    res = cli("eval", "--data", city)
    assert res.code == 2 and "geograph train" in res.stderr


def test_map_falls_back_to_the_reference_model(cli, city, workdir, tiny_pt, monkeypatch) -> None:
    monkeypatch.setattr(runs, "REFERENCE_MODEL", tiny_pt)
    res = cli("map", city, "-o", "trees.gpkg", *LOW)
    assert res.code == 0, res.stderr
    assert "using the reference model (trained on " in res.stderr


def test_train_without_out_then_map_without_model(cli, workdir, tmp_path_factory) -> None:
    """The README's workflow: geograph train --data data/, then geograph map images/ -o ..."""
    root = tmp_path_factory.mktemp("flow")
    for args in (["synth", root / "world", "--cameras", "12", "--width", "256", "--height",
                  "128", "--seed", "2", "--val-fraction", "0.34", "--test-fraction", "0"],
                 ["prepare", root / "world", "-o", root / "data"]):
        assert cli(*args).code == 0
    (workdir / "runs" / "train").mkdir(parents=True)
    (workdir / "runs" / "train" / "log.csv").write_text("an older run\n")
    res = cli("train", "--data", root / "data", "--max-steps", "1", "--epochs", "1", *TINY)
    assert res.code == 0, res.stderr
    run_dir = Path("runs") / "train2"
    assert f"run folder: {run_dir}" in res.stderr
    assert json.loads(res.stdout)["run"] == str(run_dir)
    assert (workdir / run_dir / BEST_NAME).is_file()
    # Progress off a terminal: one line for the epoch and one for its validation.
    assert "epoch 1: " in res.stderr and "validate 1: " in res.stderr
    res = cli("map", root / "data", "-o", "trees.gpkg", *LOW)
    assert res.code == 0, res.stderr
    assert str(run_dir / BEST_NAME) in res.stderr


def test_train_without_out_refuses_resume(cli, workdir) -> None:
    res = cli("train", "--data", workdir, "--resume")
    assert res.code == 2 and "--resume needs --out" in res.stderr


def test_the_reference_note_names_what_the_model_learnt_from_and_scored(tmp_path) -> None:
    from geograph_cli.model.reference import reference_note

    card = tmp_path / "card.json"
    card.write_text('{"trained_on": "real photos of two towns", "real_test_ap50": 0.61234, '
                    '"real_test_images": 125, "real_test_places": "Lund and Lège"}')
    note = reference_note(card)
    assert "trained on real photos of two towns" in note
    assert "tree AP@0.5 0.61 on 125 real test photos of Lund and Lège" in note
    assert "trained on synthetic streets" in reference_note(tmp_path / "no-card.json")
