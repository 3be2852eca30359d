"""Where the CLI writes: stdout carries data (tables, JSON), stderr messages and progress.

The verbosity (-q/--quiet, -v/--verbose on every command) is set once per command by
``set_verbosity``: quiet keeps errors and the data on stdout only; verbose adds detail()
lines (per-stage timings, the settings a run resolved).
"""

from __future__ import annotations

import logging

from rich.console import Console
from rich.markup import escape

stdout = Console(soft_wrap=True)
stderr = Console(stderr=True, soft_wrap=True)

QUIET, NORMAL, VERBOSE = -1, 0, 1
_level = NORMAL


def set_verbosity(level: int) -> None:
    """QUIET, NORMAL or VERBOSE for the rest of the command (and Python logging with it)."""
    global _level
    _level = level
    logging.getLogger().setLevel(logging.ERROR if level == QUIET else
                                 logging.DEBUG if level == VERBOSE else logging.INFO)


def verbosity() -> int:
    """The current level: QUIET, NORMAL or VERBOSE."""
    return _level


def quiet() -> bool:
    """True under -q: no messages, warnings or progress, only errors and stdout's data."""
    return _level == QUIET


def info(message: str) -> None:
    """A progress or status message for a person (stderr); silent under -q."""
    if _level > QUIET:
        stderr.print(escape(message), highlight=False)


def detail(message: str) -> None:
    """More detail for -v (stderr): timings, resolved settings."""
    if _level >= VERBOSE:
        stderr.print(f"[dim]{escape(message)}[/dim]", highlight=False)


def warn(message: str) -> None:
    """A warning for a person (stderr), e.g. a skipped input; silent under -q."""
    if _level > QUIET:
        stderr.print(f"[yellow]warning:[/yellow] {escape(message)}", highlight=False)
