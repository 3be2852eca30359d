"""Argument checks shared by the commands; each raises UsageError with a one-line message."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

from geograph_cli.errors import UsageError
from geograph_cli.files import name_too_long, printable


def positive(name: str, value: float) -> None:
    """Require value > 0."""
    if not value > 0:
        raise UsageError(f"{name} must be positive (got {value})")


def non_negative(name: str, value: float) -> None:
    """Require value >= 0."""
    if not value >= 0:
        raise UsageError(f"{name} must not be negative (got {value})")


def fraction(name: str, value: float) -> None:
    """Require 0 <= value <= 1."""
    if not 0.0 <= value <= 1.0:
        raise UsageError(f"{name} must lie between 0 and 1 (got {value})")


def existing_path(name: str, path: Path) -> None:
    """Require that path exists."""
    if not path.exists():
        raise UsageError(f"{name} {path} does not exist")


# A prepared dataset (geograph prepare) holds this file; no command's --overwrite removes it.
DATASET_MARKER = "index.gpkg"


def _overlaps(out: Path, item: Path) -> bool:
    """True when item is out or lies inside it (both resolved, symlinks followed)."""
    out, item = out.resolve(), item.resolve()
    return item == out or item.is_relative_to(out)


def output_dir(path: Path, overwrite: bool, inputs: Sequence[Path | None] = (),
               markers: Sequence[str] = (), what: str = "") -> None:
    """Require that an output folder is absent, empty, or may be replaced (--overwrite).

    With --overwrite a non-empty folder is emptied; a path that is a file is refused. Call
    it once the inputs are validated (nothing is removed before that). inputs: paths the
    command reads (--data, a checkpoint...): a folder that is or contains one of them is
    never removed. markers: when given, a non-empty folder is removed only if it holds at
    least one of these names, i.e. it looks like what the command writes (what: its name
    for the message, e.g. 'run folder'). A prepared dataset (index.gpkg) is never removed.
    """
    if path.exists() and not path.is_dir():
        raise UsageError(f"{path} exists and is not a folder")
    for item in inputs:
        if item is not None and item.exists() and _overlaps(path, item):
            same = item.resolve() == path.resolve()
            raise UsageError(f"{path} {'is' if same else 'contains'} the input {item}; "
                             "choose another output folder")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise UsageError(f"{path} exists and is not empty (use --overwrite to replace it)")
        if (path / DATASET_MARKER).exists():
            raise UsageError(f"{path} is a prepared dataset ({DATASET_MARKER}); --overwrite "
                             "does not delete it: choose another output folder")
        if markers and not any((path / name).exists() for name in markers):
            raise UsageError(f"{path} does not look like a {what or 'folder this command writes'}"
                             f" (none of {', '.join(markers)}); "
                             "--overwrite does not delete it: remove it yourself or choose "
                             "another folder")
        shutil.rmtree(path)


def output_file(path: Path, overwrite: bool) -> None:
    """Require that an output file is absent or may be replaced (--overwrite), and that
    its name fits the file system (checked before any work)."""
    why = name_too_long(path, tail=0)
    if why is not None:
        raise UsageError(f"{printable(path)}: {why}")
    if path.exists() and not overwrite:
        raise UsageError(f"{path} exists (use --overwrite to replace it)")
    if path.is_dir():
        raise UsageError(f"{path} is a folder, not a file")


def parse_size(text: str) -> tuple[int, int]:
    """'1024x512' (width x height) -> (height, width); UsageError if malformed."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--image-size must look like 1024x512 (width x height), got {text!r}"
                         ) from None
    if w % 128 or h % 128 or w <= 0 or h <= 0:
        raise UsageError(f"--image-size {text}: width and height must be positive multiples "
                         "of 128")
    return h, w
