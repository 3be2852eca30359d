"""The command line of the current CLI call, as given (for the provenance a command
records, e.g. the map's meta table); cli.main sets it, in-process callers included."""

from __future__ import annotations

import shlex
from collections.abc import Sequence

_ARGV: list[str] = []


def set_command_line(args: Sequence[str]) -> None:
    """Remember ``geograph ARGS`` as the current call's command line."""
    _ARGV[:] = ["geograph", *args]


def command_line() -> str | None:
    """The current call's command line, shell-quoted; None outside a CLI call."""
    return shlex.join(_ARGV) if _ARGV else None
