"""File-system helpers for the commands' outputs: permissions, uninterruptible steps,
staging names, and the one-line words for a write that failed.

``tempfile.mkstemp`` and ``mkdtemp`` create files 0600 and folders 0700 whatever the
user's umask, and a file written to a temporary name and renamed into place keeps that
mode; ``apply_umask`` gives such an output the mode a plain ``open()`` or ``mkdir()``
would have given it. ``deferred_interrupts`` holds Ctrl-C (SIGINT) and SIGTERM back
during a few steps that must not be cut in half, such as the two renames that swap a
new output folder in for an old one.

Staging: every output is written under a temporary name beside it,
``.<name>.<pid>-<random>.tmp`` (a file or a folder), then renamed into place. A long
output name is cut to 48 bytes plus a hash of the whole name in that temporary name, so
an output whose own name fits the file system also fits its staging name. A staging
entry whose process is gone (killed before it could clean up) is stale: the next process
to write into that folder removes it (once per folder), and ``remove_stale_staging``
removes one output's on demand.

``spreadsheet_text`` guards CSV text cells against formula injection (a spreadsheet runs a
cell that starts with ``=``, ``+``, ``-`` or ``@``); ``plain_text`` undoes it on reading.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

NAME_MAX = 255  # bytes in one file name (ext4, xfs, btrfs, APFS, NTFS in UTF-16 units)
# The longest tail a writer adds to an output's name beside it or in its staging folder:
# OUT.partial/ (map), a GeoPackage's journal (OUT-journal).
NAME_TAIL = 8
WRITE_FAILED = "cannot write it"  # what write_failure's lines say (callers add advice)
_SHORT_NAME = 48  # bytes of an output's name kept in its staging name
STAGING_SUFFIX = ".tmp"
# Staging entries this process is using (a same-pid entry not listed here is a dead
# process's whose pid came round again).
_ACTIVE: set[str] = set()
# The characters tempfile's random names are made of.
_RANDOM = "[a-z0-9_]{8}"
_ANY_OURS = re.compile(rf"\..+\.(\d+)-{_RANDOM}{re.escape(STAGING_SUFFIX)}")
_SWEPT: set[str] = set()  # folders this process has removed stale staging from
_WHY = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
        errno.ENAMETOOLONG: "file name too long", errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted", errno.EROFS: "read-only file system",
        errno.EFBIG: "file too large", errno.EIO: "input/output error"}
# Cell starts a spreadsheet reads as a formula (tab and CR: OWASP's list; a cell that
# starts with a quote before one of these is quoted too, so plain_text can undo it).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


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
    fd, tmp = make_staging_file(path)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    finally:
        release_staging(tmp)


def backup_prefix(out: Path | str) -> str:
    """The name start of the hidden folder an existing output is moved aside into while
    a new one takes its place (swap_folder_into_place's old_prefix)."""
    return f".{short_name(Path(out).name)}.old-"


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


def write_failure(path: Path | str, exc: BaseException) -> str:
    """One line for an output that could not be written: the path and why (the disk full,
    the name too long, permission denied), without the OS's own path repeated."""
    if isinstance(exc, OSError) and exc.errno is not None:
        why = _WHY.get(exc.errno, exc.strerror or str(exc))
    else:  # a library's own error (GDAL's): what failed, without the SQL before it
        text = " ".join(str(exc).split())
        why = text.rsplit("failed: ", 1)[-1]
        why = (why[:157] + "..." if len(why) > 160 else why) or type(exc).__name__
    return f"{printable(path)}: {WRITE_FAILED} ({why}){free_space_note(Path(path).parent)}"


def environment_error(exc: BaseException) -> str | None:
    """One line for an OSError the machine caused (the disk full, a name too long,
    permission denied) rather than the program: 'PATH: why'; None for any other error."""
    if not isinstance(exc, OSError) or exc.errno not in _WHY:
        return None
    where = f"{printable(exc.filename)}: " if exc.filename is not None else ""
    note = free_space_note(Path(exc.filename).parent) if exc.filename is not None else ""
    return f"{where}{_WHY[exc.errno]}{note}"


def free_space_note(folder: Path | str) -> str:
    """'; the disk is full (N KiB free in FOLDER)' when under 1 MiB is left there, else
    '': a library that failed on a full disk often says only that a write failed."""
    folder = Path(folder)
    try:
        folder = next(p for p in (folder, *folder.parents) if p.is_dir())
        st = os.statvfs(folder)
    except (OSError, AttributeError, StopIteration):
        return ""
    free = st.f_bavail * st.f_frsize
    if free >= 1 << 20:
        return ""
    return f"; the disk is full ({free // 1024} KiB free in {printable(folder)})"


def printable(path: Path | str) -> str:
    """path as text that can always be printed: bytes that are not UTF-8 (a file name
    from another system) as backslash escapes."""
    return str(path).encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def undecodable(text: str) -> bool:
    """True for a name read from the file system that is not valid UTF-8 (Python keeps
    its bytes as lone surrogates, which no UTF-8 writer accepts)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def name_too_long(path: Path | str, tail: int = NAME_TAIL) -> str | None:
    """Why path cannot be written (a part of it, or its name plus the tail a writer adds,
    over the file system's limit per name), or None when it fits."""
    path = Path(path)
    limit = NAME_MAX
    with contextlib.suppress(OSError, ValueError, AttributeError):
        existing = next(p for p in (path.parent, *path.parent.parents) if p.is_dir())
        limit = os.pathconf(existing, "PC_NAME_MAX")
    for part in path.parent.parts:
        if len(os.fsencode(part)) > limit:
            return f"the folder name {printable(part)[:40]}... is over {limit} bytes"
    size = len(os.fsencode(path.name))
    if size + tail > limit:
        if not tail:
            return f"its file name is {size} bytes long, over the file system's {limit}"
        return (f"its file name is {size} bytes long; at most {limit - tail} fit here "
                f"(the file system's limit of {limit}, less {tail} for the names written "
                "beside it)")
    return None


def short_name(name: str) -> str:
    """name, or its first bytes and a hash of it when it is long (for temporary names)."""
    if len(os.fsencode(name)) <= _SHORT_NAME:
        return name
    tag = hashlib.sha1(os.fsencode(name)).hexdigest()[:8]
    cut = name[:_SHORT_NAME - 9]
    while len(os.fsencode(cut)) > _SHORT_NAME - 9:
        cut = cut[:-1]
    return f"{cut}~{tag}"


def _staging_prefix(target: Path) -> str:
    return f".{short_name(target.name)}.{os.getpid()}-"


def _sweep_once(folder: Path) -> None:
    """Remove the stale staging entries in folder (any output's), the first time this
    process writes there: once, so writing thousands of files into one folder does not
    list it thousands of times."""
    key = os.path.abspath(folder)
    if key in _SWEPT:
        return
    _SWEPT.add(key)
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        match = _ANY_OURS.fullmatch(entry.name)
        if match is not None and _process_gone(int(match.group(1)), Path(entry.path)):
            release_staging(entry.path)


def make_staging_dir(target: Path | str) -> Path:
    """A fresh staging folder beside target (stale staging there removed first)."""
    target = Path(target)
    _sweep_once(target.parent)
    path = Path(tempfile.mkdtemp(prefix=_staging_prefix(target), suffix=STAGING_SUFFIX,
                                 dir=target.parent))
    _ACTIVE.add(str(path))
    return path


def make_staging_file(target: Path | str) -> tuple[int, Path]:
    """A fresh staging file beside target, open (fd, path); stale staging there removed
    first."""
    target = Path(target)
    _sweep_once(target.parent)
    fd, name = tempfile.mkstemp(prefix=_staging_prefix(target), suffix=STAGING_SUFFIX,
                                dir=target.parent)
    _ACTIVE.add(name)
    return fd, Path(name)


def release_staging(path: Path | str) -> None:
    """Remove a staging file or folder (if still there) and forget it."""
    path = Path(path)
    _ACTIVE.discard(str(path))
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


def _process_gone(pid: int, path: Path) -> bool:
    if pid == os.getpid():
        return str(path) not in _ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # alive, another user's
        return False
    return False


def stale_staging(target: Path | str, legacy: bool = False) -> list[Path]:
    """The staging entries of target beside it whose process is gone. legacy: also the
    older names without a pid (.<name>.<random>.tmp), for a caller that knows no other
    run is writing target (it holds target's lock)."""
    target = Path(target)
    ours = re.compile(rf"\.{re.escape(short_name(target.name))}\.(\d+)-{_RANDOM}"
                      rf"{re.escape(STAGING_SUFFIX)}")
    old = re.compile(rf"\.{re.escape(target.name)}\.{_RANDOM}{re.escape(STAGING_SUFFIX)}")
    found = []
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return []
    for entry in entries:
        match = ours.fullmatch(entry.name)
        if match is not None:
            if _process_gone(int(match.group(1)), entry):
                found.append(entry)
        elif legacy and old.fullmatch(entry.name) and str(entry) not in _ACTIVE:
            found.append(entry)
    return sorted(found)


def remove_stale_staging(target: Path | str, legacy: bool = False) -> list[Path]:
    """Remove stale_staging(target, legacy); returns what was removed."""
    removed = []
    for entry in stale_staging(target, legacy):
        release_staging(entry)
        if not entry.exists():
            removed.append(entry)
    return removed


def _needs_quote(text: str) -> bool:
    return text.startswith(_FORMULA_START) or (text.startswith("'")
                                                and _needs_quote(text[1:]))


def spreadsheet_text(value: object) -> object:
    """A CSV cell value made safe for a spreadsheet: text starting with = + - @ (or tab,
    CR) gets a leading ' so it shows as text instead of running as a formula. Numbers
    (a longitude of -118.1) and anything else are returned as they are."""
    if isinstance(value, str) and _needs_quote(value):
        return "'" + value
    return value


def plain_text(value: object) -> object:
    """spreadsheet_text undone: the text as it was before it was written to a CSV."""
    if isinstance(value, str) and value.startswith("'") and _needs_quote(value[1:]):
        return value[1:]
    return value
