"""JSON reports for machines (`--json FILE`), written atomically."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from geograph_cli.errors import RunError
from geograph_cli.files import apply_umask, make_staging_file, release_staging, write_failure


def strict_json(value: Any) -> Any:
    """value with every NaN or infinite float as None: strict JSON (RFC 8259 has no NaN,
    and JavaScript's JSON.parse refuses it), so a missing figure reads as null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        return strict_json(value.item())  # a numpy or torch scalar
    return value


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write payload as indented strict JSON (a missing figure as null, never NaN) to a
    temporary file beside path, then
    rename it into place: a reader never sees half a file. RunError naming path when it
    cannot be written (the disk full, the name too long)."""
    path = Path(path)
    tmp: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = make_staging_file(path)
        with os.fdopen(fd, "w") as fh:
            json.dump(strict_json(payload), fh, indent=2, allow_nan=False)
            fh.write("\n")
        apply_umask(tmp, directory=False)  # mkstemp's 0600 -> what open() would give
        os.replace(tmp, path)
    except OSError as exc:
        raise RunError(write_failure(path, exc)) from exc
    finally:
        if tmp is not None:
            release_staging(tmp)
