"""JSON reports for machines (`--json FILE`), written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from geograph_cli.errors import RunError
from geograph_cli.files import apply_umask, make_staging_file, release_staging, write_failure


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write payload as indented JSON (NaN kept) to a temporary file beside path, then
    rename it into place: a reader never sees half a file. RunError naming path when it
    cannot be written (the disk full, the name too long)."""
    path = Path(path)
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = make_staging_file(path)
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=2, allow_nan=True)
            fh.write("\n")
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    except OSError as exc:
        raise RunError(write_failure(path, exc)) from exc
    finally:
        if tmp is not None:
            release_staging(tmp)
