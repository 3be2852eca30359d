"""Where the CLI writes: stdout carries data (tables, JSON), stderr messages and progress."""

from __future__ import annotations

from rich.console import Console

stdout = Console(soft_wrap=True)
stderr = Console(stderr=True, soft_wrap=True)


def info(message: str) -> None:
    """A progress or status message for a person (stderr)."""
    stderr.print(message, highlight=False)


def warn(message: str) -> None:
    """A warning for a person (stderr), e.g. a skipped input."""
    stderr.print(f"[yellow]warning:[/yellow] {message}", highlight=False)
