"""Outputs get the user's umask, not mkdtemp's 0700."""

from __future__ import annotations

import os
import stat

from hostile_fixtures import VocImage, make_voc


def test_prepared_folder_follows_the_umask(tmp_path, cli) -> None:
    src = make_voc(tmp_path / "src", [VocImage("p0"), VocImage("p1")])
    old = os.umask(0o022)
    try:
        res = cli("prepare", src, "--out", tmp_path / "data", "--copy")
    finally:
        os.umask(old)
    assert res.code == 0, res.stderr
    data = tmp_path / "data"
    assert stat.S_IMODE(data.stat().st_mode) == 0o755
    assert stat.S_IMODE((data / "index.gpkg").stat().st_mode) == 0o644
    assert stat.S_IMODE((data / "images").stat().st_mode) == 0o755
    assert {stat.S_IMODE(p.stat().st_mode) for p in (data / "images").iterdir()} == {0o644}
