"""Exceptions the library raises for problems a user can fix.

The CLI turns them into one-line messages and exit codes (2 for usage, 1 for data or
run failures); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class GeoGraphError(Exception):
    """Base class: a problem with the user's input or run, not a bug."""

    exit_code = 1


class UsageError(GeoGraphError):
    """Bad arguments: a value out of range, a missing or non-empty folder."""

    exit_code = 2


class DataError(GeoGraphError):
    """Input data that cannot be used: a file that does not parse, a box outside its image."""

    exit_code = 1

    def __init__(self, message: str, path: object | None = None, reason: str | None = None):
        self.path = None if path is None else str(path)
        self.reason = reason or message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class RunError(GeoGraphError):
    """A run that cannot go on: an incompatible checkpoint, an interrupted write."""

    exit_code = 1
