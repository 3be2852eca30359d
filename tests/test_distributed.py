"""Two CPU processes under torchrun train in sync: DistributedDataParallel over gloo."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from geograph_cli.model.checkpoint import LAST_NAME, load_checkpoint

TINY = ["--image-size", "256x128", "--fpn-channels", "16", "--fpn-cells", "1",
        "--head-repeats", "1", "--gnn-hidden", "16", "--workers", "0", "--no-pretrained"]


def test_two_processes_end_with_identical_weights(cli, tmp_path: Path) -> None:
    assert cli("synth", tmp_path / "w", "--cameras", "16", "--width", "256", "--height", "128",
               "--seed", "3", "--val-fraction", "0.25", "--test-fraction", "0").code == 0
    assert cli("prepare", tmp_path / "w", "--out", tmp_path / "d").code == 0
    torchrun = shutil.which("torchrun", path=str(Path(sys.executable).parent))
    if torchrun is None:
        pytest.skip("torchrun not installed beside this Python")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [torchrun, "--nproc-per-node", "2", "--master-port", "29533", "-m", "geograph_cli",
         "train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r"),
         "--max-steps", "2", "--minutes", "5", *TINY],
        capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert summary["world_size"] == 2
    fingerprints = summary["rank_fingerprints"]
    assert len(fingerprints) == 2 and fingerprints[0] == fingerprints[1]
    ckpt = load_checkpoint(tmp_path / "r" / LAST_NAME)
    assert ckpt.step == 2
