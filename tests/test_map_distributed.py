"""geograph map under torchrun: tiles over ranks, refinement per tile on the ranks, one
merge on rank 0, per-rank resume.

The torchrun tests launch 2 CPU processes (gloo) on a 16-panorama street at 256x128 with
a random tiny model, and compare with the one-process map made with the same tiles.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import geopandas as gpd
import numpy as np
import pytest
from map_fixtures import save_tiny_checkpoint, synth_data, tiny_model

from geograph_cli.errors import UsageError
from geograph_cli.mapping.distributed import balance_tiles, check_distributed_options, plan_tiles
from geograph_cli.mapping.global_association import claim_detections
from geograph_cli.mapping.options import MapOptions
from geograph_cli.mapping.store import (
    RANK_DIR,
    PartialStore,
    partial_dir,
    refuse_single_process_resume,
)

# Random weights score about 0.01 everywhere: a low threshold keeps detections to map.
# Tiles of 40 m with 20 m of margin: each rank reads its cores and margins, not the street.
# The default --association-rounds (2): the ranks refine and re-associate between rounds.
MAP_ARGS = ["--score-thr", "0.005", "--workers", "0", "--tile-size", "40", "--tile-margin",
            "20", "--window-radius", "12"]
TILE_SIZE, MARGIN = 40.0, 20.0


# --- the plan, without processes ------------------------------------------------------------
def test_tiles_are_balanced_by_image_count() -> None:
    loads = [10, 1, 1, 8, 2, 5, 5]
    rank = balance_tiles(loads, 3)
    totals = np.bincount(rank, weights=loads, minlength=3)
    assert totals.sum() == sum(loads)
    assert totals.max() - totals.min() <= max(loads)
    assert sorted(totals.tolist()) == [10.0, 11.0, 11.0]  # LPT: 10+1 | 8+2+1 | 5+5
    assert balance_tiles([], 2).tolist() == []
    assert balance_tiles([3], 4).tolist() == [0]  # more ranks than tiles: the rest idle


def test_each_rank_reads_only_its_tiles_and_margins() -> None:
    rng = np.random.default_rng(0)
    cam = rng.uniform(0, 300, size=(200, 2))
    plan = plan_tiles(cam, 100.0, 30.0, 3)
    assert (plan.owner_rank >= 0).all()  # every image is in exactly one tile's core
    seen = np.zeros(len(cam), dtype=bool)
    for rank in range(3):
        mine = plan.images_of(rank)
        seen[mine] = True
        tiles = [t for t, r in zip(plan.tiles, plan.rank_of_tile, strict=True) if r == rank]
        near = np.zeros(len(cam), dtype=bool)
        for t in tiles:
            xmin, ymin, xmax, ymax = t.bounds
            near |= ((cam[:, 0] >= xmin - 30) & (cam[:, 0] < xmax + 30)
                     & (cam[:, 1] >= ymin - 30) & (cam[:, 1] < ymax + 30))
        assert np.array_equal(np.flatnonzero(near), mine)
        assert set(np.flatnonzero(plan.owner_rank == rank)) <= set(mine.tolist())
        assert len(mine) < len(cam)
    assert seen.all()
    assert plan.digest(0) != plan.digest(1)


def test_overlap_detections_go_to_the_first_tile() -> None:
    a, b, c = np.array([0, 1, 2]), np.array([2, 3]), np.array([4])
    objects = claim_detections([[a], [b, np.array([1])], [c]], 5)
    assert [g.tolist() for g in objects] == [[0, 1, 2], [3], [4]]


def test_settings_a_torchrun_map_cannot_honour_are_refused() -> None:
    with pytest.raises(UsageError, match="--tile-size"):
        check_distributed_options(MapOptions())
    with pytest.raises(UsageError, match="--association scenes"):
        check_distributed_options(MapOptions(tile_size_m=50.0, association="scenes"))
    with pytest.raises(UsageError, match="--viz"):
        check_distributed_options(MapOptions(tile_size_m=50.0, viz=Path("v")))
    # Association rounds run under torchrun as in one process (the default, 2, or more).
    check_distributed_options(MapOptions(tile_size_m=50.0))
    check_distributed_options(MapOptions(tile_size_m=50.0, association_rounds=3))


def test_one_process_refuses_to_resume_a_torchrun_store(tmp_path) -> None:
    top = partial_dir(tmp_path / "m.gpkg")
    (top / RANK_DIR.format(rank=0)).mkdir(parents=True)
    with pytest.raises(UsageError, match="made by a torchrun run"):
        refuse_single_process_resume(top)
    (top / "manifest.json").write_text("{}")  # a one-process store: not refused here
    refuse_single_process_resume(top)


# --- two processes --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def street(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """16 panoramas along a street (GPS noise 1 m, so refinement moves cameras), a random
    tiny model beside them."""
    root = tmp_path_factory.mktemp("dstreet")
    data = synth_data(root, cameras=16, width=256, height=128, seed=5, gps_noise=1.0,
                      heading_noise=1.0)
    save_tiny_checkpoint(root / "random.pt", tiny_model(), ["tree"])
    return data


def _torchrun() -> str:
    found = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if found is None:
        pytest.skip("torchrun not installed beside this Python")
    return found


def _command(street: Path, out: Path, *extra: str) -> list[str]:
    return [_torchrun(), "--standalone", "--nproc-per-node", "2", "-m", "geograph_cli", "map",
            str(street), "--model", str(street.parent / "random.pt"), "--out", str(out),
            *MAP_ARGS, *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                           os.environ.get("PYTHONPATH", "")])}


def _launch(street: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(_command(street, out, *extra), capture_output=True, text=True,
                          timeout=300, env=_env())


def _one_process_map(street: Path, out: Path, *extra: str) -> Path:
    from geograph_cli.cli.main import run

    with pytest.raises(SystemExit) as exit_info:
        run(["map", str(street), "--model", str(street.parent / "random.pt"), "--out",
             str(out), *MAP_ARGS, *extra])
    assert exit_info.value.code in (0, None)
    return out


@pytest.fixture(scope="module")
def one_process(street: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The map made by one process with the same tiles (the default rounds, 2)."""
    return _one_process_map(street, tmp_path_factory.mktemp("one") / "one.gpkg")


def _rank_rows(stdout: str) -> dict[int, list[str]]:
    """The rank table's rows: rank -> its cells."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in re.split(r"[│|]", line) if c.strip()]
        if len(cells) == 13 and cells[0].isdigit():
            rows[int(cells[0])] = cells
    return rows


def _plan(street: Path):  # noqa: ANN202 - the TilePlan of the street, as the ranks make it
    from geograph_cli.mapping.associate import map_cameras
    from geograph_cli.mapping.detect import MapImages
    from geograph_cli.mapping.input import read_map_input
    from geograph_cli.mapping.run import map_frame

    inputs = read_map_input(street)
    images = MapImages.from_records(inputs.records, inputs.paths, (128, 256))
    cameras = map_cameras(images, map_frame(images))
    return plan_tiles(cameras.pos, TILE_SIZE, MARGIN, 2)


def _same_map(a: Path, b: Path) -> None:
    """Same objects within 1 cm, same detections, same grouping up to renumbering."""
    oa, ob = gpd.read_file(a, layer="objects"), gpd.read_file(b, layer="objects")
    da, db = gpd.read_file(a, layer="detections"), gpd.read_file(b, layer="detections")
    assert len(oa) == len(ob) > 0 and len(da) == len(db)
    key = ["image", "xmin", "ymin", "xmax", "ymax"]
    da, db = da.sort_values(key).reset_index(drop=True), db.sort_values(key).reset_index(drop=True)
    assert np.allclose(da[["xmin", "ymin", "xmax", "ymax"]], db[["xmin", "ymin", "xmax", "ymax"]],
                       atol=1e-3)
    assert (da["image"] == db["image"]).all()
    pairs = set(zip(da["object_id"], db["object_id"], strict=True))
    renumber = dict(pairs)
    assert len(renumber) == len(pairs) == len(set(renumber.values()))  # a bijection
    assert renumber.get(-1, -1) == -1
    metres = np.array([111_320 * np.cos(np.radians(oa.geometry.y.mean())), 110_540])
    for i, j in renumber.items():
        if i < 0:
            continue
        pa = np.array([oa.geometry.x[oa["id"] == i].item(), oa.geometry.y[oa["id"] == i].item()])
        pb = np.array([ob.geometry.x[ob["id"] == j].item(), ob.geometry.y[ob["id"] == j].item()])
        assert np.hypot(*((pa - pb) * metres)) < 0.01


def test_two_processes_map_the_same_objects_as_one(street, one_process, tmp_path) -> None:
    out = tmp_path / "two.gpkg"
    proc = _launch(street, out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_map(one_process, out)
    assert not partial_dir(out).exists()
    rows = _rank_rows(proc.stdout)
    plan = _plan(street)
    assert sorted(rows) == [0, 1]
    for rank, cells in rows.items():
        # Each rank read exactly its tiles' cores and margins: not the whole street.
        assert int(cells[2]) == len(plan.images_of(rank)) < 16
        assert int(cells[3]) == int((plan.owner_rank == rank).sum())
        assert int(cells[4]) == int(cells[2])  # a fresh run detects all it reads
        # Each rank got the labels of its tiles back and refined them (refine s shown).
        assert float(cells[8]) > 0 and re.fullmatch(r"\d+\.\d", cells[12])
    assert "time: exchange" in proc.stdout and "time: refine" in proc.stdout


def test_two_processes_with_one_round_map_as_one_process_with_one(street, tmp_path) -> None:
    # At --gps-sigma 2 the second round changes this street's map (17 objects with one
    # round, 15 with two), so the default-rounds test above checks what round 2 does on
    # the ranks (its fixes read as 1 m, where the two rounds agree on this street).
    sigma = ("--gps-sigma", "2")
    one = _one_process_map(street, tmp_path / "one1.gpkg", "--association-rounds", "1", *sigma)
    proc = _launch(street, tmp_path / "two1.gpkg", "--association-rounds", "1", *sigma)
    assert proc.returncode == 0, proc.stderr[-3000:]
    _same_map(one, tmp_path / "two1.gpkg")
    two_rounds = _one_process_map(street, tmp_path / "one2.gpkg", *sigma)
    assert len(gpd.read_file(one, layer="objects")) != len(
        gpd.read_file(two_rounds, layer="objects"))


def test_a_killed_rank_is_completed_by_resume(street, one_process, tmp_path) -> None:
    out = tmp_path / "k.gpkg"
    rank1 = partial_dir(out) / RANK_DIR.format(rank=1)
    proc = subprocess.Popen(_command(street, out), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())
    killed = False
    deadline = time.monotonic() + 240
    try:
        # Kill rank 1 once its detections are stored (it is then associating its tiles).
        while proc.poll() is None and time.monotonic() < deadline:
            stored = PartialStore(rank1).load_detections() if (rank1 / "manifest.json").is_file() \
                else []
            if stored:
                pid = int((rank1 / "lock").read_text().split()[0])
                os.kill(pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.02)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode == 0:
        pytest.skip("rank 1 finished before it could be killed")
    assert killed, stderr[-3000:]
    assert not out.exists()  # nothing was written
    stored = {}
    for rank in (0, 1):
        root = partial_dir(out) / RANK_DIR.format(rank=rank)
        stored[rank] = sum(len(c.done) for c in PartialStore(root).load_detections()) \
            if (root / "manifest.json").is_file() else 0
    assert stored[1] > 0

    resumed = _launch(street, out, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    _same_map(one_process, out)
    rows = _rank_rows(resumed.stdout)
    for rank, cells in rows.items():  # only what was not stored is detected again
        assert int(cells[4]) == int(cells[2]) - stored[rank]
    assert int(rows[1][4]) == 0
    assert not partial_dir(out).exists()


def test_a_failing_rank_fails_the_run_with_its_rank_and_nothing_is_written(street,
                                                                           tmp_path) -> None:
    out = tmp_path / "f.gpkg"
    partial_dir(out).mkdir()
    (partial_dir(out) / RANK_DIR.format(rank=1)).write_text("not a folder")  # rank 1 fails
    proc = _launch(street, out, "--resume")
    assert proc.returncode != 0
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    # One line per rank: rank 0 names the failed rank and why, rank 1 its own failure;
    # the only traceback is torchrun's launcher's, none from geograph.
    assert any("rank 1 failed (opening the partial results)" in e for e in errors), errors
    assert any("rank 1: " in e and "File exists" in e for e in errors), errors
    assert "geograph_cli/" not in proc.stderr
    assert not out.exists()
