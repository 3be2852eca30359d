"""Scene pickles that crashed or stalled prepare.

The crash and the expansion run `geograph prepare` in a subprocess with a time limit: a
segfault must not take the test run with it, and a stall must fail, not hang.
"""

from __future__ import annotations

import pickle
import subprocess
import time
from pathlib import Path

import pytest
from hostile_fixtures import PYTHON, REPO_ROOT, VocImage, assert_one_line, make_voc

from geograph_cli.data.pasadena import read_scene_pickle, safe_unpickle
from geograph_cli.errors import DataError


def deep_tuple_key_pickle(depth: int = 200_000) -> bytes:
    """{((...(('a',),)...),): []}: a dict whose key is a tuple nested depth deep (~200 KB).

    Building it is fine; hashing it (as the dict key) recursed in C until the stack ran out.
    """
    return (b"\x80\x02}" + b"X\x01\x00\x00\x00a" + b"\x85" * depth + b"]" + b"s.")


def memo_expansion_pickle(n: int = 10_000) -> bytes:
    """A ~40 KB pickle of memo back-references: a list of n references to one scene that
    holds n references to one id string, so its scenes name n * n = 10**8 image ids."""
    out = bytearray(b"\x80\x02]")  # the list of scenes
    out += b"("  # MARK: its items follow
    out += b"]q\x01("  # the scene, memo 1
    out += b"X\x03\x00\x00\x00imgq\x02" + b"h\x02" * (n - 1) + b"e"
    out += b"h\x01" * (n - 1) + b"e."
    return bytes(out)


def _prepare_in_subprocess(src: Path, out: Path, timeout: float = 60.0
                           ) -> subprocess.CompletedProcess[str]:
    env = {"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"}
    return subprocess.run([PYTHON, "-m", "geograph_cli", "prepare", str(src), "--out", str(out)],
                          capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=src.parent)


@pytest.fixture
def voc(tmp_path: Path) -> Path:
    return make_voc(tmp_path / "src", [VocImage(f"p{i}") for i in range(4)],
                    {"train": [f"p{i}" for i in range(4)]})


def test_deep_tuple_key_does_not_crash_prepare(voc, tmp_path) -> None:
    data = deep_tuple_key_pickle()
    assert 190_000 < len(data) < 210_000
    (voc / "scenes.pkl").write_bytes(data)
    res = _prepare_in_subprocess(voc, tmp_path / "data")
    assert res.returncode == 0, (res.returncode, res.stderr[-2000:])  # negative = a signal
    assert "Traceback" not in res.stderr
    assert "scenes.pkl" in res.stderr and "nested deeper" in res.stderr
    assert "skipped: bad scene pickle" in res.stdout
    with pytest.raises(pickle.UnpicklingError, match="nested deeper"):
        safe_unpickle(data)


def test_memo_expansion_is_bounded(voc, tmp_path) -> None:
    data = memo_expansion_pickle()
    assert len(data) < 45_000
    (voc / "scenes.pkl").write_bytes(data)
    start = time.monotonic()
    res = _prepare_in_subprocess(voc, tmp_path / "data", timeout=60)
    assert time.monotonic() - start < 60
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and "too many image ids" in res.stdout + res.stderr
    assert "scenes.pkl" in res.stderr


def test_str_with_unknown_encoding_is_a_bad_pickle(voc, tmp_path, cli) -> None:
    # builtins.str(b'a', 'nosuchx') through REDUCE: a LookupError inside the unpickler.
    crafted = b"\x80\x02cbuiltins\nstr\nC\x01aX\x07\x00\x00\x00nosuchx\x86R."
    (voc / "scenes.pkl").write_bytes(crafted)
    with pytest.raises(DataError, match="LookupError"):
        read_scene_pickle(voc / "scenes.pkl")
    res = cli("prepare", voc, "--out", tmp_path / "data")
    assert res.code == 0 and "skipped: bad scene pickle" in res.stdout
    res = cli("prepare", voc, "--out", tmp_path / "strict", "--strict")
    assert res.code == 1 and not (tmp_path / "strict").exists()
    assert_one_line(res.stderr, "scenes.pkl", "LookupError")


def test_str_of_a_container_is_refused_and_limits_hold(voc) -> None:
    # str([...]) would print the list, expanding shared references: only text is allowed.
    crafted = b"\x80\x02cbuiltins\nstr\n]X\x01\x00\x00\x00aa\x85R."
    with pytest.raises(pickle.UnpicklingError, match="refused str"):
        safe_unpickle(crafted)
    assert safe_unpickle(pickle.dumps([["a", "b"], ("c",)], protocol=0)) == [["a", "b"], ("c",)]
    big = voc / "big.pkl"
    big.write_bytes(pickle.dumps(["x" * 1000] * 1) + b"\x00" * (17 * 2**20))
    with pytest.raises(DataError, match="MiB limit"):
        read_scene_pickle(big)
