"""File names that are not UTF-8 (bytes from another system, kept by Python as lone
surrogates): prepare and map skip each one, named and counted, instead of dying when
the index, the map layers or the resume manifest encode it."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
from hostile_fixtures import assert_one_line, gps_exif, photo
from map_fixtures import save_tiny_checkpoint, tiny_model

from geograph_cli.data.index import PreparedDataset
from geograph_cli.export.vector import read_layer
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.store import run_manifest

BAD_NAME = os.fsdecode(b"bad\xff\xfe_0.jpg")
SHOWN = "bad\\xff\\xfe_0.jpg"  # as the messages print it

pytestmark = pytest.mark.usefixtures("one_torch_thread_module")


@pytest.fixture
def photos(tmp_path: Path) -> Path:
    """Four geotagged photos with UTF-8 names and one copy under a name that is not."""
    folder = tmp_path / "photos"
    for i in range(4):
        photo(folder / f"ok_{i}.jpg", gps_exif(34.1478, -118.1445 + i * 1e-4, 90.0),
              size=(256, 128))
    shutil.copy(folder / "ok_0.jpg", folder / BAD_NAME)
    assert BAD_NAME in os.listdir(folder)
    return folder


def test_prepare_skips_and_counts_a_file_name_that_is_not_utf8(photos, tmp_path,
                                                               cli) -> None:
    data = tmp_path / "data"
    res = cli("prepare", photos, "--out", data)
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert SHOWN in res.stderr and "not UTF-8" in res.stderr
    assert "not UTF-8" in res.stdout  # the summary counts it by reason
    assert sorted(PreparedDataset.open(data).cameras) == [f"ok_{i}" for i in range(4)]

    res = cli("prepare", photos, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1
    assert_one_line(res.stderr, SHOWN, "not valid UTF-8")
    assert not (tmp_path / "strict").exists()


def test_map_skips_a_file_name_that_is_not_utf8(photos, tmp_path, cli) -> None:
    save_tiny_checkpoint(tmp_path / "random.pt", tiny_model(), ["tree"])
    out = tmp_path / "m.gpkg"
    res = cli("map", photos, "--model", tmp_path / "random.pt", "--out", out,
              "--score-thr", "0.005", "--workers", "0")
    assert res.code == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert SHOWN in res.stderr and "not UTF-8" in res.stderr
    assert sorted(read_layer(out, "cameras")["image"]) == [f"ok_{i}" for i in range(4)]


def test_the_resume_manifest_hashes_a_name_that_is_not_utf8(photos) -> None:
    def manifest(name: str) -> dict:
        images = SimpleNamespace(ids=[name.removesuffix(".jpg")], paths=[photos / name])
        return run_manifest(photos / "ok_1.jpg", images, [[0]], MapOptions())  # type: ignore[arg-type]

    assert manifest(BAD_NAME) == manifest(BAD_NAME)
    assert manifest(BAD_NAME)["images"] != manifest("ok_0.jpg")["images"]
