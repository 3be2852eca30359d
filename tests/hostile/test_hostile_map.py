"""The guarded decode, the partial store, umask."""

from __future__ import annotations

import functools
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hostile_fixtures import assert_one_line, png_claiming
from map_fixtures import save_tiny_checkpoint, tiny_model

from geograph_cli.data.index import PreparedDataset
from geograph_cli.errors import UsageError
from geograph_cli.mapping import options as map_options
from geograph_cli.mapping import store as store_module
from geograph_cli.mapping.store import PartialStore, partial_dir

LOW = ["--score-thr", "0.005", "--workers", "0", "--views", "3"]

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


@pytest.fixture(scope="module")
def city(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A prepared city of 8 panoramas (images copied in) with a random model beside it."""
    from geograph_cli.cli.main import run

    root = tmp_path_factory.mktemp("hostile-map")
    for args in (["synth", root / "world", "--cameras", "8", "--width", "256", "--height",
                  "128", "--seed", "3", "--val-fraction", "0", "--test-fraction", "0"],
                 ["prepare", root / "world", "--out", root / "data", "--copy"]):
        with pytest.raises(SystemExit) as exit_info:
            run([str(a) for a in args])
        assert exit_info.value.code in (0, None)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return root / "data"


def _map(cli, data: Path, out: Path, *extra: str):
    return cli("map", data, "--model", data.parent / "random.pt", "--out", out, *LOW, *extra)


@pytest.fixture(scope="module")
def interrupted(city: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """OUT.partial/ of a run stopped by Ctrl-C after two detection chunks (umask 022)."""
    import pytest as _pytest

    from geograph_cli.cli.main import run

    out = tmp_path_factory.mktemp("interrupted") / "m.gpkg"
    patch = _pytest.MonkeyPatch()
    patch.setattr(map_options, "MapOptions",
                  functools.partial(map_options.MapOptions, chunk_images=2))
    real = PartialStore.save_detections
    calls = {"n": 0}

    def ctrl_c_after_two(self, chunk):  # noqa: ANN001, ANN202
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real(self, chunk)

    patch.setattr(PartialStore, "save_detections", ctrl_c_after_two)
    old = os.umask(0o022)
    try:
        with _pytest.raises(SystemExit) as exit_info:
            run(["map", str(city), "--model", str(city.parent / "random.pt"), "--out", str(out),
                 "--batch-size", "2", *LOW])
    finally:
        os.umask(old)
        patch.undo()
    assert exit_info.value.code == 130
    return partial_dir(out)


def _copy_partial(partial: Path, tmp_path: Path) -> Path:
    """The interrupted store copied beside a fresh OUT (the manifest names no OUT)."""
    out = tmp_path / "m.gpkg"
    shutil.copytree(partial, partial_dir(out), ignore=shutil.ignore_patterns("lock"))
    return out


def test_huge_header_image_is_skipped_by_map(city, tmp_path, cli, monkeypatch) -> None:
    data = tmp_path / "data"
    shutil.copytree(city, data)
    ds = PreparedDataset.open(data)
    victim = ds.image_path(sorted(ds.cameras)[2])
    victim.write_bytes(png_claiming(tmp_path / "bomb.png", 50_000, 50_000).read_bytes())
    (tmp_path / "random.pt").symlink_to(city.parent / "random.pt")
    res = _map(cli, data, tmp_path / "m.gpkg")
    assert res.code == 0, res.stderr
    assert victim.name in res.stderr and "image too large" in res.stderr
    assert "Traceback" not in res.stderr
    monkeypatch.setenv("COLUMNS", "200")  # the help text on one line, whatever the terminal
    # rich draws boxes: a wrapped description continues after the frame's bars.
    help_text = " ".join(cli("map", "--help").stdout.replace("│", " ").split())
    assert "--max-pixels" in help_text and "100 Mpx" in help_text


def test_chunks_are_listed_and_follow_the_umask(interrupted) -> None:
    manifest = json.loads((interrupted / "manifest.json").read_text())
    listed = manifest["chunks"]["detections"]
    assert len(listed) == 2 and len(set(listed)) == 2
    assert sorted(p.name for p in (interrupted / "detections").glob("*.npz")) == sorted(listed)
    for path in [interrupted / "manifest.json", *(interrupted / "detections").glob("*.npz")]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path


def test_resume_refuses_reexported_images(city, interrupted, tmp_path, cli) -> None:
    out = _copy_partial(interrupted, tmp_path)
    image = PreparedDataset.open(city).image_path(sorted(PreparedDataset.open(city).cameras)[0])
    st = image.stat()
    try:
        os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # same path, new file
        res = _map(cli, city, out, "--resume")
    finally:
        os.utime(image, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert res.code == 2
    assert_one_line(res.stderr, "--resume", "images", "--overwrite")
    assert (partial_dir(out) / "manifest.json").is_file()  # refused, not deleted


def test_truncated_chunk_is_redone_with_a_message(city, interrupted, tmp_path, cli) -> None:
    out = _copy_partial(interrupted, tmp_path)
    manifest = json.loads((partial_dir(out) / "manifest.json").read_text())
    first = partial_dir(out) / "detections" / manifest["chunks"]["detections"][0]
    first.write_bytes(first.read_bytes()[:100])  # a truncated .npz
    old = os.umask(0o022)
    try:
        res = _map(cli, city, out, "--resume", "--viz", tmp_path / "viz")
    finally:
        os.umask(old)
    assert res.code == 0, res.stderr
    assert "damaged partial result" in res.stderr and first.name in res.stderr
    assert "BadZipFile" in res.stderr and "Traceback" not in res.stderr
    assert out.is_file() and not partial_dir(out).exists()
    assert {stat.S_IMODE(p.stat().st_mode) for p in (tmp_path / "viz").glob("*.jpg")} == {0o644}


def test_a_running_runs_store_is_not_deleted(city, interrupted, tmp_path, cli) -> None:
    out = _copy_partial(interrupted, tmp_path)
    partial = partial_dir(out)
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time\n"
         "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\n"
         "os.write(fd, b'4242')\n"
         "print('locked', flush=True)\n"
         "time.sleep(120)\n", str(partial / "lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = sorted(p.name for p in partial.rglob("*"))
        res = _map(cli, city, out, "--overwrite")
        assert res.code == 2
        assert_one_line(res.stderr, str(partial), "in use by another map run", "4242")
        assert sorted(p.name for p in partial.rglob("*")) == before
        res = _map(cli, city, out, "--resume")
        assert res.code == 2 and "in use by another map run" in res.stderr
    finally:
        holder.kill()
        holder.wait()


def test_missing_chunk_never_makes_a_later_one_overwrite_another(tmp_path) -> None:
    store = PartialStore(tmp_path / "p")
    store.open({"run": 1}, resume=False)
    for k in range(3):
        store.save_scenes(np.array([k]), [[np.array([k])]], [np.array([0.5])])
    names = json.loads((tmp_path / "p" / "manifest.json").read_text())["chunks"]["scenes"]
    (tmp_path / "p" / "scenes" / names[0]).unlink()  # lost
    store.save_scenes(np.array([3]), [[np.array([3])]], [np.array([0.5])])
    files = sorted(p.name for p in (tmp_path / "p" / "scenes").glob("*.npz"))
    assert len(files) == 3 and names[1] in files and names[2] in files
    resumed = PartialStore(tmp_path / "p")
    resumed.open({"run": 1}, resume=True)
    done, groups, _ = resumed.load_scenes()
    assert done == [1, 2, 3]  # scene 0 will be done again
    (message,) = resumed.take_dropped()
    assert names[0] in message and "associated again" in message
    with pytest.raises(UsageError, match="not a readable manifest"):
        (tmp_path / "p" / "manifest.json").write_text("{")
        PartialStore(tmp_path / "p").open({"run": 1}, resume=True)
    assert store_module.PARTIAL_FORMAT == 2
