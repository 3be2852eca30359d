"""--overwrite never loses a dataset; prepare's swap survives Ctrl-C."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from hostile_fixtures import VocImage, assert_one_line, hidden_leftovers, make_voc, snapshot

from geograph_cli import files as files_module
from geograph_cli.data.index import INDEX_NAME, PreparedDataset


@pytest.fixture
def prepared(tmp_path: Path, cli) -> Path:
    src = make_voc(tmp_path / "src", [VocImage(f"p{i}") for i in range(4)],
                   {"train": [f"p{i}" for i in range(4)]})
    assert cli("prepare", src, "--out", tmp_path / "data", "--copy").code == 0
    return tmp_path / "data"


def test_train_out_is_its_own_data(prepared, tmp_path, cli) -> None:
    before = snapshot(tmp_path)
    res = cli("train", "--data", prepared, "--out", prepared, "--overwrite")
    assert res.code == 2
    assert_one_line(res.stderr, str(prepared), "is the input")
    assert snapshot(tmp_path) == before  # nothing deleted
    res = cli("train", "--data", prepared, "--out", tmp_path, "--overwrite")
    assert res.code == 2
    assert_one_line(res.stderr, "contains the input")
    assert snapshot(tmp_path) == before


def test_train_overwrite_only_replaces_a_run_folder(prepared, tmp_path, cli) -> None:
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("years of work")
    res = cli("train", "--data", prepared, "--out", other, "--overwrite")
    assert res.code == 2
    assert_one_line(res.stderr, "notes", "does not look like a run folder")
    assert (other / "thesis.tex").read_text() == "years of work"
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / INDEX_NAME).write_bytes((prepared / INDEX_NAME).read_bytes())
    res = cli("train", "--data", prepared, "--out", copy, "--overwrite")
    assert res.code == 2 and "is a prepared dataset" in res.stderr
    assert (copy / INDEX_NAME).is_file()


def test_train_checks_inputs_before_removing_out(tmp_path, cli) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "last.pt").write_bytes(b"weights")
    res = cli("train", "--data", tmp_path / "missing", "--out", run, "--overwrite")
    assert res.code == 2 and (run / "last.pt").read_bytes() == b"weights"
    empty = tmp_path / "empty"
    empty.mkdir()
    res = cli("train", "--data", empty, "--out", run, "--overwrite")
    assert res.code == 1 and "index.gpkg" in res.stderr
    assert (run / "last.pt").read_bytes() == b"weights"


class _InterruptingOs:
    """os for files.py only (prepare's folder swap): its first rename (DATA moved aside) is
    followed by Ctrl-C."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def __getattr__(self, name: str):
        return getattr(os, name)

    def replace(self, a, b) -> None:
        os.replace(a, b)
        self.calls.append((str(a), str(b)))
        if len(self.calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)


def test_ctrl_c_between_the_renames_keeps_data(prepared, tmp_path, cli, monkeypatch) -> None:
    # As in a terminal: Python's own Ctrl-C handler (a shell starts background jobs, as CI
    # may run us, with SIGINT ignored).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _ctrl_c_between_the_renames(prepared, tmp_path, cli, monkeypatch)
    finally:
        signal.signal(signal.SIGINT, previous)


def _ctrl_c_between_the_renames(prepared, tmp_path, cli, monkeypatch) -> None:  # noqa: ANN001
    fake = _InterruptingOs()
    monkeypatch.setattr(files_module, "os", fake)
    res = cli("prepare", tmp_path / "src", "--out", prepared, "--overwrite")
    assert res.code == 130  # the interrupt is acted on, once DATA is whole again
    assert len(fake.calls) == 2 and fake.calls[1][1] == str(prepared)
    assert len(PreparedDataset.open(prepared).cameras) == 4
    assert hidden_leftovers(tmp_path) == []  # neither the staging nor the old copy is left


def test_killed_between_the_renames_is_recovered(prepared, tmp_path, cli) -> None:
    # What a kill -9 between the two renames leaves: DATA missing, the old copy hidden.
    hidden = tmp_path / ".data.old-abc123"
    hidden.mkdir()
    os.replace(prepared, hidden / "data")
    res = cli("prepare", tmp_path / "src", "--out", prepared)
    assert res.code == 2 and "--overwrite" in res.stderr  # restored, so DATA is not empty
    assert len(PreparedDataset.open(prepared).cameras) == 4 and not hidden.exists()
