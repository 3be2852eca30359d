"""Shared test fixtures: running the CLI in-process and finding the shared real data."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from geograph_cli.cli.main import run

REPO_ROOT = Path(__file__).resolve().parents[1]
REALDATA = REPO_ROOT.parent / "shared" / "realdata"


@dataclass
class CliResult:
    code: int
    stdout: str
    stderr: str


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]):
    """Call ``cli("synth", "out/", ...)`` -> CliResult(code, stdout, stderr)."""

    def invoke(*args: str | Path) -> CliResult:
        capsys.readouterr()
        try:
            run([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = int(exc.code or 0)
        out, err = capsys.readouterr()
        return CliResult(code, out, err)

    return invoke


@pytest.fixture
def realdata() -> Path:
    """The shared folder of real photos and bearings (skips when it is not beside the repo)."""
    if not REALDATA.is_dir():
        pytest.skip(f"{REALDATA} not found")
    return REALDATA


def _single_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """One torch thread for a test: tiny models on a busy 2-core machine run faster so."""
    yield from _single_thread()


@pytest.fixture(scope="module")
def one_torch_thread_module() -> Iterator[None]:
    """One torch thread for a whole module (its module-scoped fixtures included)."""
    yield from _single_thread()
