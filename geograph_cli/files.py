"""File-system helpers for the commands' outputs: permissions and uninterruptible steps.

``tempfile.mkstemp`` and ``mkdtemp`` create files 0600 and folders 0700 whatever the
user's umask, and a file written to a temporary name and renamed into place keeps that
mode; ``apply_umask`` gives such an output the mode a plain ``open()`` or ``mkdir()``
would have given it. ``deferred_interrupts`` holds Ctrl-C (SIGINT) and SIGTERM back
during a few steps that must not be cut in half, such as the two renames that swap a
new output folder in for an old one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path


def current_umask() -> int:
    """The process's umask (read from /proc where possible, so nothing is changed)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # no /proc: read by setting and restoring at once
    os.umask(mask)
    return mask


def apply_umask(path: Path | str, directory: bool | None = None) -> None:
    """chmod path to 0666 (files) or 0777 (folders) less the umask, as open()/mkdir() do."""
    path = Path(path)
    is_dir = path.is_dir() if directory is None else directory
    os.chmod(path, (0o777 if is_dir else 0o666) & ~current_umask())


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then act on them as usual.

    A Ctrl-C inside the block raises KeyboardInterrupt after it; a SIGTERM runs the
    handler that was in place. Outside the main thread (where Python cannot install
    signal handlers) the block runs unguarded.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):  # not the main interpreter
            previous[signum] = signal.signal(signum, lambda s, _f: received.append(s))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in dict.fromkeys(received):
            handler = previous.get(signum)
            if signum == signal.SIGINT and handler in (signal.default_int_handler, None):
                raise KeyboardInterrupt
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


def write_bytes_atomically(path: Path | str, data: bytes) -> None:
    """Write data to path through a temporary file beside it and a rename, with the
    permissions open() would give (the umask); the parent folder is made. OSError as is."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def swap_folder_into_place(staging: Path, out: Path, old_prefix: str) -> None:
    """Rename the folder staging to out; an existing out is first moved into a fresh
    folder OUT_PARENT/<old_prefix>*/ and removed only once staging is in place. The renames
    run with Ctrl-C held back (deferred_interrupts), so an interrupt never leaves out
    missing; a failed rename puts the old out back and raises its OSError."""
    old: Path | None = None
    swapped = False
    try:
        with deferred_interrupts():
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=old_prefix, dir=out.parent))
                os.replace(out, old / out.name)
            try:
                os.replace(staging, out)
            except OSError:
                if old is not None:
                    os.replace(old / out.name, out)
                raise
            swapped = True
    finally:  # also when a held-back Ctrl-C is raised at the end of the block
        if swapped and old is not None:
            shutil.rmtree(old, ignore_errors=True)
