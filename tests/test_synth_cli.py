"""`geograph synth` on the command line: outputs, one-line usage errors, safe overwrite."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

SMALL = ("--cameras", "4", "--width", "64", "--height", "32")


def test_writes_a_city_and_reports_on_stderr(cli, tmp_path: Path) -> None:
    out = tmp_path / "world"
    res = cli("synth", out, *SMALL, "--seed", "4")
    assert res.code == 0, res.stderr
    assert res.stdout == ""
    assert "4 images" in res.stderr and "annotations" in res.stderr
    assert len(list((out / "Images").glob("*.jpg"))) == 4
    assert json.loads((out / "synth.json").read_text())["seed"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"]  # no temp folder left


def test_dashcam_kind_and_fov(cli, tmp_path: Path) -> None:
    out = tmp_path / "dash"
    res = cli("synth", out, "--kind", "dashcam", "--fov", "70", *SMALL)
    assert res.code == 0, res.stderr
    data = json.loads((out / "annotations/instances.json").read_text())
    assert {im["projection"]["hfov_deg"] for im in data["images"]} == {70.0}
    assert data["categories"][0]["name"] == "sign"


@pytest.mark.parametrize(("args", "option"), [
    (("--cameras", "0"), "--cameras"),
    (("--width", "-5"), "--width"),
    (("--height", "0"), "--height"),
    (("--val-fraction", "1.5"), "--val-fraction"),
    (("--test-fraction", "-0.1"), "--test-fraction"),
    (("--val-fraction", "0.6", "--test-fraction", "0.6"), "--test-fraction"),
    (("--distractors", "2"), "--distractors"),
    (("--density", "0"), "--density"),
    (("--gps-noise", "-1"), "--gps-noise"),
    (("--heading-noise", "-1"), "--heading-noise"),
    (("--origin", "pasadena"), "--origin"),
    (("--origin", "95,10"), "--origin"),
    (("--origin", "34.1,-118.1,3"), "--origin"),
    (("--kind", "fisheye"), "--kind"),
    (("--quality", "0"), "--quality"),
    (("--fov", "180"), "--fov"),
    (("--max-range", "0"), "--max-range"),
    (("--street-cameras", "3"), "--street-cameras"),
])
def test_bad_arguments_exit_2_with_one_line_naming_the_option(cli, tmp_path: Path,
                                                              args: tuple[str, ...],
                                                              option: str) -> None:
    out = tmp_path / "w"
    res = cli("synth", out, "--cameras", "4", *args)
    assert res.code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("geograph synth: error:")
    assert option in lines[0]
    assert "Traceback" not in res.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_non_empty_output_needs_overwrite_and_is_kept_without_it(cli, tmp_path: Path) -> None:
    out = tmp_path / "world"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    res = cli("synth", out, *SMALL)
    assert res.code == 2
    assert "--overwrite" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert (out / "keep.txt").read_text() == "mine"
    res = cli("synth", out, *SMALL, "--overwrite")
    assert res.code == 0, res.stderr
    assert not (out / "keep.txt").exists() and (out / "synth.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"]


def test_output_path_that_is_a_file_is_refused(cli, tmp_path: Path) -> None:
    target = tmp_path / "afile"
    target.write_text("x")
    res = cli("synth", target, *SMALL, "--overwrite")
    assert res.code == 2 and "not a folder" in res.stderr
    assert target.read_text() == "x"


def test_help_has_an_example(cli) -> None:
    res = cli("synth", "--help")
    assert res.code == 0
    assert "Example: geograph synth" in res.stdout
    assert "--gps-noise" in res.stdout and "--overwrite" in res.stdout


def test_street_cameras_sets_how_many_cameras_share_a_street(cli, tmp_path: Path) -> None:
    # 16 cameras, 8 to a street: two streets, each its own drive (far apart).
    out = tmp_path / "w"
    res = cli("synth", out, "--cameras", "16", "--width", "64", "--height", "32",
              "--street-cameras", "8", "--val-fraction", "0", "--test-fraction", "0")
    assert res.code == 0, res.stderr
    assert json.loads((out / "synth.json").read_text())["parameters"]["cameras_per_street"] == 8
    rows = (out / "truth" / "cameras.csv").read_text().splitlines()[1:]
    lat = np.array([float(r.split(",")[1]) for r in rows])
    lon = np.array([float(r.split(",")[2]) for r in rows])
    step_m = np.hypot(np.diff(lat) * 111_000, np.diff(lon) * 92_000)
    assert len(rows) == 16 and int((step_m > 25).sum()) == 1  # one jump: two streets
