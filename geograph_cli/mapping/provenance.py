"""What a map GeoPackage records about how it was made, and the QGIS styles it carries.

``meta`` (key/value, as the prepared index's): format_version, created_by (geograph and
its version), created (UTC, ISO 8601), command_line, source (the mapped folder), model
(the checkpoint file) and model_sha256 (its bytes), classes (JSON, model order), options
(every MapOptions setting, JSON, with edge_thr and cluster resolved to the model's).
``layer_styles``: export.qgis's styles, so the layers open coloured in QGIS.
"""

from __future__ import annotations

import hashlib
import json
import shlex
import sys
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from geograph_cli import __version__
from geograph_cli.mapping.options import MapOptions

MAP_FORMAT_VERSION = "1"


def file_sha256(path: Path, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def map_provenance(src: Path, model_path: Path, options: MapOptions, classes: list[str],
                   now: datetime | None = None, score_cut: dict[str, float] | None = None
                   ) -> dict[str, str]:
    """The ``meta`` rows of a map (see the module notes); the command line is
    options.command_line, else this process's arguments; score_cut: per class the object
    score under which objects were dropped (MapStats.score_cut), recorded beside
    min_score."""
    settings: dict[str, Any] = {k: (str(v) if isinstance(v, Path) else v)
                                for k, v in asdict(options).items() if k != "command_line"}
    settings["association_rounds"] = options.rounds()  # the rounds that ran, not None
    if score_cut:
        settings["score_cut"] = score_cut  # what min_score (None: auto) came to, per class
    command = options.command_line or " ".join(shlex.quote(a) for a in sys.argv)
    return {
        "format_version": MAP_FORMAT_VERSION,
        "created_by": f"geograph {__version__}",
        "geograph_version": __version__,
        "created": (now or datetime.now(timezone.utc)).isoformat(timespec="seconds"),
        "command_line": command,
        "source": str(Path(src).resolve()),
        "model": str(Path(model_path).resolve()),
        "model_sha256": file_sha256(model_path),
        "classes": json.dumps(list(classes)),
        "options": json.dumps(settings, sort_keys=True),
    }


def map_tables(src: Path, model_path: Path, options: MapOptions, classes: list[str],
               score_cut: dict[str, float] | None = None) -> dict[str, Any]:
    """The attribute tables of a map GeoPackage: ``meta`` and ``layer_styles``."""
    from geograph_cli.export.qgis import layer_styles_table, map_styles, meta_table

    return {"meta": meta_table(map_provenance(src, model_path, options, classes,
                                              score_cut=score_cut)),
            "layer_styles": layer_styles_table(map_styles(classes))}
