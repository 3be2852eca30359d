"""Where trained models live when none is named: run folders and the reference model.

``runs_root()`` is the folder of run folders: ``$GEOGRAPH_RUNS`` when set, else ``runs/``
under the working folder. ``default_model()`` is the model ``map`` and ``eval`` use
without ``--model``, in this order:

1. the newest ``ROOT/*/best.pt`` (newest by the file's modification time) whose run is
   a GeoGraph run (its ``config.json`` says model_kind 'geograph'; a run without
   config.json is taken as one). A folder with only ``last.pt`` does not count: training
   writes best.pt after its first validation (and on Ctrl-C when there is none yet), so
   last.pt alone is a run still in its first epoch or one that never validated;
2. the reference model shipped in the package (``REFERENCE_MODEL``), if this build has it;
3. none: a UsageError saying how to get one.

``next_run_dir()`` is where ``train`` writes without ``--out``: ROOT/train, ROOT/train2, ...
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from geograph_cli.errors import UsageError
from geograph_cli.model.checkpoint import BEST_NAME, GEOGRAPH_KIND
from geograph_cli.model.reference import REFERENCE_MODEL, reference_note

RUNS_ENV = "GEOGRAPH_RUNS"
RUNS_DIR = "runs"
RUN_NAME = "train"


@dataclass(frozen=True)
class ModelChoice:
    """The model picked without --model: its path and the line that says why it was."""

    path: Path
    note: str


def runs_root(cwd: Path | None = None) -> Path:
    """$GEOGRAPH_RUNS when set (and not empty), else cwd/runs (cwd None: 'runs', relative
    to the working folder, as the messages show it)."""
    env = os.environ.get(RUNS_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    return Path(RUNS_DIR) if cwd is None else cwd / RUNS_DIR


def _is_geograph_run(run: Path) -> bool:
    """False only when the run's config.json names another kind (e.g. a detector stage)."""
    try:
        config = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return True
    kind = config.get("model_kind") if isinstance(config, dict) else None
    return kind in (None, GEOGRAPH_KIND)


def newest_run(root: Path) -> Path | None:
    """The best.pt of the newest GeoGraph run folder under root (see the module notes)."""
    if not root.is_dir():
        return None
    found = []
    for best in root.glob(f"*/{BEST_NAME}"):
        try:
            if best.is_file() and _is_geograph_run(best.parent):
                found.append((best.stat().st_mtime, str(best), best))
        except OSError:  # a run removed while we look
            continue
    return max(found)[2] if found else None


def default_model(cwd: Path | None = None, reference: Path | None = None) -> ModelChoice:
    """The model to use when --model is not given (see the module notes); UsageError when
    there is none. reference: the reference model's path (default REFERENCE_MODEL)."""
    root = runs_root(cwd)
    best = newest_run(root)
    if best is not None:
        return ModelChoice(best, f"using the newest run's model {best} (--model to choose)")
    reference = REFERENCE_MODEL if reference is None else reference
    if reference.is_file():
        return ModelChoice(reference, reference_note())
    where = (f"${RUNS_ENV} = {root}" if os.environ.get(RUNS_ENV, "").strip()
             else str(root.absolute()))
    raise UsageError(f"no model: no run with a {BEST_NAME} under {where}; train one with "
                     "'geograph train --data DATA/' (it lands there), or give --model RUN "
                     "(after 'geograph demo': --model geograph-demo/run)")


def next_run_dir(root: Path | None = None, name: str = RUN_NAME) -> Path:
    """root/name, root/name2, root/name3 ...: the first that does not exist yet, or is
    an empty folder (root: runs_root())."""
    root = runs_root() if root is None else root
    for n in range(1, 100_000):
        path = root / (name if n == 1 else f"{name}{n}")
        if not path.exists() or (path.is_dir() and not any(path.iterdir())):
            return path
    raise UsageError(f"{root}: no free run folder name {name}N; give --out")
