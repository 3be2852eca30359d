"""Argument checks shared by the commands; each raises UsageError with a one-line message."""

from __future__ import annotations

import shutil
from pathlib import Path

from geograph_cli.errors import UsageError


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


def output_dir(path: Path, overwrite: bool) -> None:
    """Require that an output folder is absent, empty, or may be replaced (--overwrite).

    With --overwrite a non-empty folder is emptied; a path that is a file is refused.
    """
    if path.exists() and not path.is_dir():
        raise UsageError(f"{path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise UsageError(f"{path} exists and is not empty (use --overwrite to replace it)")
        shutil.rmtree(path)


def output_file(path: Path, overwrite: bool) -> None:
    """Require that an output file is absent or may be replaced (--overwrite)."""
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
