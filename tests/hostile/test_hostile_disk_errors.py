"""Writers on a full disk, a name too long, no permission: one line naming the path, exit 1,
no traceback, nothing half-written; a map run says whether --resume goes on.

The failures are injected at the lowest write each writer makes (a test cannot mount a
small file system); by hand, ``mount -t tmpfs -o size=200k tmpfs /tmp/small`` shows the
same lines."""

from __future__ import annotations

import errno
import json
import pathlib
import shutil
from pathlib import Path

import numpy as np
import pyogrio.errors
import pytest
from hostile_fixtures import (
    VocImage,
    assert_one_line,
    hidden_leftovers,
    make_voc,
    tiny_city_with_random_model,
)

from geograph_cli import files as files_module
from geograph_cli.data import index as index_module
from geograph_cli.data import prepare as prepare_module
from geograph_cli.errors import RunError
from geograph_cli.export import vector as vector_module
from geograph_cli.export.jsonfile import write_json
from geograph_cli.export.vector import objects_layer, write_layers
from geograph_cli.mapping import store as store_module
from geograph_cli.mapping.store import MANIFEST_NAME, partial_dir

LOW = ["--score-thr", "0.005", "--workers", "0", "--views", "3"]
FULL = "no space left on the device"

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


def _enospc(*_args: object, **_kwargs: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared city of 8 panoramas with a random model beside it."""
    return tiny_city_with_random_model(tmp_path_factory.mktemp("disk-errors"))


def _map(cli, data: Path, out: Path, *extra: str):
    return cli("map", data, "--model", data.parent / "random.pt", "--out", out, *LOW, *extra)


def test_a_full_disk_in_a_map_run_is_one_line_and_resume_continues(city, tmp_path, cli,
                                                                   monkeypatch) -> None:
    out = tmp_path / "m.gpkg"
    partial = partial_dir(out)
    real_savez = np.savez

    def half_then_full(fh, **_arrays: object) -> None:
        fh.write(b"PK\x03\x04 half a chunk")
        _enospc()

    monkeypatch.setattr(np, "savez", half_then_full)
    res = _map(cli, city, out)
    assert res.code == 1
    line = assert_one_line(res.stderr, str(partial / "detections"), FULL, "--resume")
    assert ".npz" in line
    assert not out.exists()
    assert not list((partial / "detections").iterdir())  # no half chunk, no temporary file
    assert json.loads((partial / MANIFEST_NAME).read_text())["chunks"]["detections"] == []

    # Space again for the chunks, but not for the map: the chunks are kept for --resume.
    monkeypatch.setattr(np, "savez", real_savez)
    monkeypatch.setattr(vector_module, "_write_one", _enospc)
    res = _map(cli, city, out, "--resume")
    assert res.code == 1
    assert_one_line(res.stderr, str(out), FULL, "--resume")
    assert not out.exists() and hidden_leftovers(tmp_path) == []
    assert json.loads((partial / MANIFEST_NAME).read_text())["chunks"]["detections"]

    monkeypatch.undo()
    res = _map(cli, city, out, "--resume")
    assert res.code == 0, res.stderr
    assert out.is_file() and not partial.exists() and hidden_leftovers(tmp_path) == []


def test_a_full_disk_before_the_manifest_leaves_nothing_to_resume(city, tmp_path, cli,
                                                                  monkeypatch) -> None:
    out = tmp_path / "m.gpkg"
    partial = partial_dir(out)
    monkeypatch.setattr(store_module, "_atomic_json", _enospc)
    res = _map(cli, city, out)
    assert res.code == 1
    assert_one_line(res.stderr, str(partial / MANIFEST_NAME), FULL, "run again")
    assert not partial.exists() and not out.exists()
    monkeypatch.undo()

    # A store that stopped before its manifest (an older geograph, a kill at that moment):
    # both commands agree there is nothing to resume, and the plain run takes it over.
    partial.mkdir()
    (partial / "lock").write_text("12345\n")
    res = _map(cli, city, out, "--resume")
    assert res.code == 2
    assert_one_line(res.stderr, "--resume", str(partial), "no interrupted run",
                    "without --resume")
    res = _map(cli, city, out)
    assert res.code == 0, res.stderr
    assert out.is_file() and not partial.exists()


def test_a_full_disk_in_prepare_is_one_line_naming_data(tmp_path, cli, monkeypatch) -> None:
    src = make_voc(tmp_path / "src", [VocImage(f"p{i}") for i in range(4)],
                   {"train": [f"p{i}" for i in range(4)]})
    data = tmp_path / "out" / "data"

    def disk_full(*_args: object, **_kwargs: object) -> None:
        raise pyogrio.errors.FeatureError(
            "Could not add feature to layer at index 0: sqlite3_exec(CREATE TABLE "
            '"cameras" ( "fid" INTEGER PRIMARY KEY)) failed: database or disk is full')

    monkeypatch.setattr(index_module.pyogrio, "write_dataframe", disk_full)
    res = cli("prepare", src, "--out", data)
    assert res.code == 1
    line = assert_one_line(res.stderr, str(data / "index.gpkg"), "database or disk is full")
    assert "sqlite3_exec" not in line  # GDAL's SQL is not the user's business
    assert not data.exists() and hidden_leftovers(data.parent) == []
    monkeypatch.undo()

    monkeypatch.setattr(prepare_module.shutil, "copy2", _enospc)
    res = cli("prepare", src, "--out", data, "--copy")
    assert res.code == 1
    assert_one_line(res.stderr, str(data / "images"), FULL)
    assert not data.exists() and hidden_leftovers(data.parent) == []


def test_a_full_disk_in_synth_is_one_line_naming_the_city(tmp_path, cli,
                                                          monkeypatch) -> None:
    out = tmp_path / "world"
    monkeypatch.setattr(pathlib.Path, "write_bytes", _enospc)
    res = cli("synth", out, "--cameras", "4", "--width", "128", "--height", "64")
    assert res.code == 1
    assert_one_line(res.stderr, str(out), FULL)
    assert not out.exists() and hidden_leftovers(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_map_layers_without_permission_or_space_are_a_run_error(tmp_path,
                                                                monkeypatch) -> None:
    layer = objects_layer(np.array([34.1]), np.array([-118.1]), np.array([0.9]),
                          np.array([2]), np.array([1.0]))
    target = tmp_path / "m.gpkg"

    def no_permission(*_args: object, **_kwargs: object) -> None:
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path))

    monkeypatch.setattr(files_module.tempfile, "mkdtemp", no_permission)
    with pytest.raises(RunError, match="permission denied") as info:
        write_layers(target, {"objects": layer})
    assert str(target) in str(info.value) and "\n" not in str(info.value)
    monkeypatch.undo()

    real_replace = vector_module.os.replace
    monkeypatch.setattr(vector_module.os, "replace", _enospc)
    with pytest.raises(RunError, match=FULL):
        write_layers(target, {"objects": layer})
    monkeypatch.setattr(vector_module.os, "replace", real_replace)
    assert not target.exists() and hidden_leftovers(tmp_path) == []


def test_a_json_report_on_a_full_disk_leaves_nothing(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(json, "dump", _enospc)
    with pytest.raises(RunError, match=FULL) as info:
        write_json(tmp_path / "eval.json", {"a": 1})
    assert str(tmp_path / "eval.json") in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_a_machine_error_no_writer_caught_is_still_one_line(tmp_path, cli,
                                                           monkeypatch) -> None:
    from geograph_cli.cli.commands import synth as synth_command

    where = tmp_path / "deep" / "file.jpg"

    def disk_full(*_args: object, **_kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(where))

    monkeypatch.setattr(synth_command, "generate_city", disk_full)
    res = cli("synth", tmp_path / "world", "--cameras", "4")
    assert res.code == 1
    assert_one_line(res.stderr, str(where), FULL)

    def a_bug(*_args: object, **_kwargs: object) -> None:
        raise OSError(errno.EBADF, "Bad file descriptor")

    monkeypatch.setattr(synth_command, "generate_city", a_bug)
    with pytest.raises(OSError, match="Bad file descriptor"):  # a bug keeps its traceback
        cli("synth", tmp_path / "world2", "--cameras", "4")
    shutil.rmtree(tmp_path / "world", ignore_errors=True)
