"""OUT.partial/: what a map run has done so far, so an interrupted run can resume.

A manifest (``run_manifest``: the model file, the images, the scenes and the options that
change the result), ``detections/NNNNN.npz`` (a chunk of images' detections and failures)
and ``scenes/NNNNN.npz`` (a chunk of scenes' objects), each file written atomically; a
resumed run whose manifest differs is refused (UsageError naming what changed).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.errors import UsageError
from geograph_cli.mapping.detect import DetectChunk, DetectionTable, MapImages
from geograph_cli.mapping.options import MapOptions

PARTIAL_SUFFIX = ".partial"


PARTIAL_FORMAT = 1


def _atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def partial_dir(out: Path) -> Path:
    """Where a run writing OUT keeps its partial results."""
    return out.with_name(out.name + PARTIAL_SUFFIX)


class PartialStore:
    """OUT.partial/: a manifest, detection chunks and scene chunks, each written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.det_dir = self.root / "detections"
        self.scene_dir = self.root / "scenes"

    def open(self, manifest: dict[str, Any], resume: bool) -> None:
        """Start a store (fresh) or check that the one on disk was made by the same run."""
        path = self.root / "manifest.json"
        if resume:
            if not path.is_file():
                raise UsageError(f"--resume: {self.root} holds no interrupted run")
            saved = json.loads(path.read_text())
            if saved != manifest:
                changed = sorted(k for k in set(saved) | set(manifest)
                                 if saved.get(k) != manifest.get(k))
                raise UsageError(f"--resume: {self.root} was made with other "
                                 f"{', '.join(changed)}; use --overwrite to start over")
            return
        if self.root.exists():
            shutil.rmtree(self.root)
        self.det_dir.mkdir(parents=True)
        self.scene_dir.mkdir(parents=True)
        fd, tmp = tempfile.mkstemp(prefix=".manifest.", dir=self.root)
        with os.fdopen(fd, "w") as fh:
            json.dump(manifest, fh, indent=1)
        os.replace(tmp, path)

    def _next(self, folder: Path) -> Path:
        return folder / f"{len(list(folder.glob('*.npz'))):05d}.npz"

    def save_detections(self, chunk: DetectChunk) -> None:
        def strings(values: list[str]) -> np.ndarray:
            return np.array(values, dtype=np.str_) if values else np.zeros(0, "U1")

        _atomic_npz(self._next(self.det_dir), {
            "done": chunk.done,
            "failed_index": np.array([f[0] for f in chunk.failed], np.int64),
            "failed_reason": strings([f[1] for f in chunk.failed]),
            "failed_message": strings([f[2] for f in chunk.failed]),
            **chunk.table.to_arrays()})

    def load_detections(self) -> list[DetectChunk]:
        chunks = []
        for path in sorted(self.det_dir.glob("*.npz")):
            with np.load(path) as z:
                failed = list(zip(z["failed_index"].tolist(), z["failed_reason"].tolist(),
                                  z["failed_message"].tolist(), strict=True))
                chunks.append(DetectChunk(z["done"], DetectionTable.from_arrays(z), failed))
        return chunks

    def save_scenes(self, scenes: np.ndarray, groups: list[list[np.ndarray]],
                    scores: list[np.ndarray]) -> None:
        """scenes (s,) scene indices; per scene its objects' detection indices and scores.

        Detection indices refer to the run's DetectionTable, whose row order (images in
        order, detections in decoder order) a resumed run rebuilds identically.
        """
        flat = [g for per_scene in groups for g in per_scene]
        _atomic_npz(self._next(self.scene_dir), {
            "scene": scenes,
            "objects_per_scene": np.array([len(g) for g in groups], np.int64),
            "members_per_object": np.array([len(g) for g in flat], np.int64),
            "members": np.concatenate(flat).astype(np.int64) if flat else np.zeros(0, np.int64),
            "score": np.concatenate(scores) if scores else np.zeros(0),
        })

    def load_scenes(self) -> tuple[list[int], list[np.ndarray], list[float]]:
        """Scene indices done, and every stored scene object's members and score."""
        done, groups, scores = [], [], []
        for path in sorted(self.scene_dir.glob("*.npz")):
            with np.load(path) as z:
                done.extend(z["scene"].tolist())
                members = np.split(z["members"], np.cumsum(z["members_per_object"])[:-1]) \
                    if len(z["members_per_object"]) else []
                groups.extend(members)
                scores.extend(z["score"].tolist())
        return done, groups, scores

    def load_scene_groups(self) -> dict[int, list[np.ndarray]]:
        """Scene (or tile) index -> its stored objects' members, for every stored scene."""
        out: dict[int, list[np.ndarray]] = {}
        for path in sorted(self.scene_dir.glob("*.npz")):
            with np.load(path) as z:
                members = np.split(z["members"], np.cumsum(z["members_per_object"])[:-1]) \
                    if len(z["members_per_object"]) else []
                counts = z["objects_per_scene"].tolist()
                starts = np.cumsum([0] + counts)
                for s, a, b in zip(z["scene"].tolist(), starts[:-1], starts[1:], strict=True):
                    out[int(s)] = members[a:b]
        return out

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


def run_manifest(model_path: Path, images: MapImages, scenes: Sequence[Sequence[int]],
                 options: MapOptions) -> dict[str, Any]:
    """What must match for --resume: the model file, the images, the scenes and options."""
    stat = Path(model_path).stat()
    digest = hashlib.sha1()
    for i, p in zip(images.ids, images.paths, strict=True):
        digest.update(f"{i}\0{p}\n".encode())
    scene_digest = hashlib.sha1(json.dumps([list(s) for s in scenes]).encode())
    return {"format": PARTIAL_FORMAT, "model": str(Path(model_path).resolve()),
            "model_bytes": stat.st_size, "model_mtime_ns": stat.st_mtime_ns,
            "images": digest.hexdigest(), "scenes": scene_digest.hexdigest(),
            "options": options.fingerprint()}
