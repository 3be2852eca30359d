"""Staging names: a killed run's staging folder is removed by the next run writing the same
output (and only then: a live run's, or anything not ours, is left alone); long output
names get short staging names, and a name the file system cannot hold is refused before
any work."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hostile_fixtures import (
    VocImage,
    assert_one_line,
    hidden_leftovers,
    make_voc,
    tiny_city_with_random_model,
)
from test_triangulate_cli import write_synthetic

from geograph_cli.export.jsonfile import write_json
from geograph_cli.files import (
    NAME_MAX,
    make_staging_dir,
    release_staging,
    remove_stale_staging,
    stale_staging,
)

LOW = ["--score-thr", "0.005", "--workers", "0", "--views", "3"]

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")

# Run the CLI, killed (SIGKILL) right after the first map layer is staged: between the
# merge and the rename of the map into place.
KILLED_WHILE_WRITING = """
import os, signal, sys
from geograph_cli.export import vector
real = vector._write_one
def write_then_die(*args, **kwargs):
    real(*args, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)
vector._write_one = write_then_die
from geograph_cli.cli.main import run
run(sys.argv[1:])
"""


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared city of 8 panoramas with a random model beside it."""
    return tiny_city_with_random_model(tmp_path_factory.mktemp("staging"))


def _dead_pid() -> int:
    """The pid of a process that has ended."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _stale_folder(target: Path, pid: int, random: str = "abcd1234") -> Path:
    folder = target.with_name(f".{target.name}.{pid}-{random}.tmp")
    folder.mkdir()
    (folder / target.name).write_bytes(b"half a map")
    return folder


def test_a_killed_map_runs_staging_is_removed_by_the_next_run(city, tmp_path, cli) -> None:
    out = tmp_path / "m.gpkg"
    args = ["map", str(city), "--model", str(city.parent / "random.pt"), "--out", str(out),
            "--threads", "1", *LOW]
    killed = subprocess.run([sys.executable, "-c", KILLED_WHILE_WRITING, *args],
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == -9, killed.stderr
    left = hidden_leftovers(tmp_path)
    assert len(left) == 1 and left[0].startswith(".m.gpkg.") and left[0].endswith(".tmp")
    assert not out.exists()
    legacy = tmp_path / ".m.gpkg.k3j_x9q0.tmp"  # the name older versions gave it
    legacy.mkdir()
    (legacy / "m.gpkg").write_bytes(b"half a map")
    res = cli(*args, "--resume")
    assert res.code == 0, res.stderr
    assert out.is_file() and hidden_leftovers(tmp_path) == []


def test_only_a_dead_runs_staging_of_the_same_output_is_removed(tmp_path) -> None:
    target = tmp_path / "m.gpkg"
    ours = make_staging_dir(target)  # in use by this process
    dead = _stale_folder(target, _dead_pid())
    live_other = _stale_folder(target, 1)  # pid 1 is always running
    other_output = _stale_folder(tmp_path / "other.gpkg", _dead_pid())
    not_staging = tmp_path / ".m.gpkg.notes"
    not_staging.mkdir()
    assert stale_staging(target) == [dead]
    assert remove_stale_staging(target) == [dead]
    assert not dead.exists()
    for kept in (live_other, ours, other_output, not_staging):
        assert kept.exists(), kept
    release_staging(ours)
    assert not ours.exists()


def test_prepare_synth_and_json_remove_a_dead_runs_staging(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage(f"p{i}") for i in range(4)],
                   {"train": [f"p{i}" for i in range(4)]})
    data, world, report = tmp_path / "data", tmp_path / "world", tmp_path / "eval.json"
    stale = [_stale_folder(data, _dead_pid()), _stale_folder(world, _dead_pid())]
    stale_file = report.with_name(f".{report.name}.{_dead_pid()}-zz00zz00.tmp")
    stale_file.write_text('{"half": ')
    assert cli("prepare", src, "--out", data).code == 0
    assert cli("synth", world, "--cameras", "4", "--width", "128", "--height", "64").code == 0
    write_json(report, {"done": True})
    for path in (*stale, stale_file):
        assert not path.exists(), path
    assert hidden_leftovers(tmp_path) == []


def test_a_long_output_name_gets_a_short_staging_name(tmp_path) -> None:
    target = tmp_path / ("t" * 240 + ".gpkg")
    staging = make_staging_dir(target)
    try:
        assert len(os.fsencode(staging.name)) < 100
        assert stale_staging(target) == []  # ours, in use
    finally:
        release_staging(staging)
    dead = target.with_name(staging.name.replace(f".{os.getpid()}-", f".{_dead_pid()}-"))
    dead.mkdir()
    assert remove_stale_staging(target) == [dead]


def test_long_output_names_work_or_fail_before_any_work(city, tmp_path, cli) -> None:
    bearings, _ = write_synthetic(tmp_path)
    fits = tmp_path / ("t" * 240 + ".gpkg")
    res = cli("triangulate", bearings, "--out", fits)
    assert res.code == 0, res.stderr
    assert fits.is_file() and hidden_leftovers(tmp_path) == []

    too_long = tmp_path / ("t" * 250 + ".gpkg")
    res = cli("triangulate", bearings, "--out", too_long)
    assert res.code == 2
    assert_one_line(res.stderr, "file name is 255 bytes long", "at most")
    res = cli("triangulate", bearings, "--out", tmp_path / "ok.csv", "--json",
              tmp_path / ("j" * 260 + ".json"))
    assert res.code == 2
    assert_one_line(res.stderr, "265 bytes long")
    assert not (tmp_path / "ok.csv").exists()
    res = cli("triangulate", bearings, "--out", tmp_path / ("t" * 240 + ".csv"),
              "--all-layers")
    assert res.code == 2  # <stem>.objects.csv is over the limit
    assert_one_line(res.stderr, ".objects.csv", "bytes long")

    model = city.parent / "random.pt"
    res = cli("map", city, "--model", model, "--out", too_long, *LOW)
    assert res.code == 2  # before the model is loaded or an image read
    assert_one_line(res.stderr, "--out", "at most")
    assert "detect" not in res.stderr
    long_map = tmp_path / ("m" * 240 + ".gpkg")
    res = cli("map", city, "--model", model, "--out", long_map, *LOW)
    assert res.code == 0, res.stderr
    assert long_map.is_file() and hidden_leftovers(tmp_path) == []
    assert len(os.fsencode(long_map.name)) <= NAME_MAX
