"""OUT.partial/: what a map run has done so far, so an interrupted run can resume.

A manifest (``run_manifest``: the model file, the images with each file's size and
modification time, the scenes and the options that change the result; and the list of
chunks written so far), ``detections/NNNNN-XXXXXXXX.npz`` (a chunk of images' detections
and failures) and ``scenes/NNNNN-XXXXXXXX.npz`` (a chunk of scenes' objects), each file
written atomically and then added to the manifest's list. Only listed chunks are read, and
a chunk name is never reused, so a missing or stray file cannot shadow another. A resumed
run whose manifest differs is refused (UsageError naming what changed: a re-exported
image changes its size or mtime); a listed chunk that is missing or damaged (a truncated
.npz) is dropped and its images or scenes are done again, with a message.

``OUT.partial/lock`` is held (fcntl.flock) while a run uses the store: a second run on
the same OUT, --overwrite included, is refused instead of deleting a running run's files.
Holding it, a run also removes the staging folders a killed run left beside OUT.

A store either holds a manifest or is not there: a fresh store whose manifest cannot be
written (the disk full) is removed again, so the advice after a failure is one: a chunk
that cannot be written leaves the manifest as it was (continue with --resume once there
is space); a store without a manifest holds nothing to resume (run again, no --resume).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import uuid
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geograph_cli.errors import RunError, UsageError
from geograph_cli.files import apply_umask, remove_stale_staging, write_failure
from geograph_cli.mapping.detect import DetectChunk, DetectionTable, MapImages
from geograph_cli.mapping.options import MapOptions

PARTIAL_SUFFIX = ".partial"
# Under torchrun each rank keeps its own store in OUT.partial/rank-NNNNN/.
RANK_DIR = "rank-{rank:05d}"


PARTIAL_FORMAT = 2  # 2: chunk lists in the manifest, image sizes and mtimes, lock file
MANIFEST_NAME = "manifest.json"
LOCK_NAME = "lock"
# What reading a missing, truncated or foreign .npz chunk raises.
_CHUNK_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)
# Locks this process holds, by store folder: a run that died in this process (an exception
# in a test, a notebook) left its lock held; the next run here takes it over.
_HELD_LOCKS: dict[str, int] = {}


def _atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        apply_umask(tmp, directory=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _atomic_json(path: Path, payload: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=1)
        apply_umask(tmp, directory=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def partial_dir(out: Path) -> Path:
    """Where a run writing OUT keeps its partial results."""
    return out.with_name(out.name + PARTIAL_SUFFIX)


def holds_interrupted_run(partial: Path) -> bool:
    """Whether OUT.partial/ holds a run --resume can continue: a manifest (its own, or a
    torchrun run's per rank). A folder without one stopped before anything was kept."""
    partial = Path(partial)
    return (partial / MANIFEST_NAME).is_file() or any(
        (rank / MANIFEST_NAME).is_file() for rank in partial.glob("rank-*"))


class PartialStore:
    """OUT.partial/: a manifest, detection chunks and scene chunks, each written atomically.

    dropped: messages about listed chunks that could not be read (their work is redone);
    take_dropped() hands them to the caller once.
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.det_dir = self.root / "detections"
        self.scene_dir = self.root / "scenes"
        self.manifest: dict[str, Any] = {}
        self.dropped: list[str] = []
        self._lock_fd: int | None = None

    # --- the lock ----------------------------------------------------------------------
    def _lock(self) -> None:
        """Hold OUT.partial/lock for this process; UsageError if another run holds it."""
        if self._lock_fd is not None:
            return
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunError(write_failure(self.root, exc)) from exc
        path = self.root / LOCK_NAME
        key = str(self.root.resolve())
        held = _HELD_LOCKS.get(key)
        if held is not None:
            try:
                if os.stat(path).st_ino == os.fstat(held).st_ino:
                    self._lock_fd = held
                    return
            except OSError:
                pass
            os.close(held)
            del _HELD_LOCKS[key]
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as exc:
                raise RunError(write_failure(path, exc)) from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 32).decode("ascii", "replace").strip() or "unknown"
                os.close(fd)
                raise UsageError(f"{self.root} is in use by another map run (pid {holder}): "
                                 "wait for it to finish or stop it first") from None
            try:  # the file may have been removed and made anew while we waited
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        with contextlib.suppress(OSError):  # the pid is only for the message of a refusal
            os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        _HELD_LOCKS[key] = fd
        if self.root.name.endswith(PARTIAL_SUFFIX):
            # No other run writes OUT while we hold its lock: what is staged beside OUT is
            # a killed run's (older names without a pid included).
            remove_stale_staging(self.root.with_name(self.root.name[:-len(PARTIAL_SUFFIX)]),
                                 legacy=True)

    def lock(self) -> None:
        """Hold the store's lock without opening it (a torchrun run's rank 0 holds
        OUT.partial/ while the ranks keep their own stores inside)."""
        self._lock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            for key, fd in list(_HELD_LOCKS.items()):
                if fd == self._lock_fd:
                    del _HELD_LOCKS[key]
            os.close(self._lock_fd)  # closing releases the flock
            self._lock_fd = None

    # --- the manifest ------------------------------------------------------------------
    def open(self, manifest: dict[str, Any], resume: bool) -> None:
        """Start a store (fresh) or check that the one on disk was made by the same run.

        Takes the lock first, so a second run never deletes (fresh) or mixes into (resume)
        the store of a run that is still going.
        """
        path = self.root / MANIFEST_NAME
        if resume and not path.is_file():
            raise UsageError(f"--resume: {self.root} holds no interrupted run (it stopped "
                             "before anything was kept): run again without --resume")
        self._lock()
        if resume:
            try:
                saved = json.loads(path.read_text())
                chunks = saved.pop("chunks")
                if not isinstance(saved, dict) or not isinstance(chunks, dict):
                    raise ValueError("not a manifest")
            except (OSError, ValueError, KeyError, AttributeError, TypeError):
                raise UsageError(f"--resume: {path} is not a readable manifest (from an "
                                 "older geograph, or damaged); use --overwrite to start "
                                 "over") from None
            if saved != manifest:
                changed = sorted(k for k in set(saved) | set(manifest)
                                 if saved.get(k) != manifest.get(k))
                raise UsageError(f"--resume: {self.root} was made with other "
                                 f"{', '.join(changed)}; use --overwrite to start over")
            self.manifest = {**saved, "chunks": {"detections": list(chunks.get("detections", [])),
                                                 "scenes": list(chunks.get("scenes", [])),
                                                 "next": int(chunks.get("next", 0))}}
            self.det_dir.mkdir(exist_ok=True)
            self.scene_dir.mkdir(exist_ok=True)
            return
        try:
            for entry in self.root.iterdir():  # everything but the lock we hold
                if entry.name == LOCK_NAME:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
            self.det_dir.mkdir()
            self.scene_dir.mkdir()
            self.manifest = {**manifest, "chunks": {"detections": [], "scenes": [], "next": 0}}
            _atomic_json(path, self.manifest)
        except OSError as exc:
            failed = exc.filename or path
            self.remove()  # nothing is kept yet: no store that --resume would take for one
            raise RunError(f"{write_failure(failed, exc)}; nothing was kept: run again "
                           "once it can be written") from exc

    def _add_chunk(self, kind: str, folder: Path, arrays: dict[str, np.ndarray]) -> None:
        """Write a chunk under a name never used before, then list it in the manifest."""
        chunks = self.manifest["chunks"]
        name = f"{chunks['next']:05d}-{uuid.uuid4().hex[:8]}.npz"
        chunks["next"] += 1
        try:
            _atomic_npz(folder / name, arrays)
        except OSError as exc:
            raise self._write_error(folder / name, exc) from exc
        chunks[kind].append(name)
        self._save_manifest()

    def _save_manifest(self) -> None:
        """The manifest rewritten; on failure the one on disk is still whole (atomic)."""
        try:
            _atomic_json(self.root / MANIFEST_NAME, self.manifest)
        except OSError as exc:
            raise self._write_error(self.root / MANIFEST_NAME, exc) from exc

    def _write_error(self, path: Path, exc: OSError) -> RunError:
        return RunError(f"{write_failure(path, exc)}; what was done is kept in {self.root}: "
                        "continue with --resume once it can be written")

    def _listed(self, kind: str, folder: Path) -> list[Path]:
        if not self.manifest:  # a store looked at without open(): read what is on disk
            try:
                saved = json.loads((self.root / MANIFEST_NAME).read_text())
            except (OSError, ValueError):
                saved = {}
            if isinstance(saved, dict) and isinstance(saved.get("chunks"), dict):
                self.manifest = saved
        return [folder / name for name in self.manifest.get("chunks", {}).get(kind, [])]

    def _drop(self, kind: str, path: Path, exc: BaseException, redo: str) -> None:
        self.manifest["chunks"][kind].remove(path.name)
        self._save_manifest()
        self.dropped.append(f"{path}: damaged partial result ({type(exc).__name__}): {redo}")

    def take_dropped(self) -> list[str]:
        """The messages about dropped chunks not yet reported (then forgotten)."""
        messages, self.dropped = self.dropped, []
        return messages

    # --- chunks ------------------------------------------------------------------------
    def save_detections(self, chunk: DetectChunk) -> None:
        def strings(values: list[str]) -> np.ndarray:
            return np.array(values, dtype=np.str_) if values else np.zeros(0, "U1")

        self._add_chunk("detections", self.det_dir, {
            "done": chunk.done,
            "failed_index": np.array([f[0] for f in chunk.failed], np.int64),
            "failed_reason": strings([f[1] for f in chunk.failed]),
            "failed_message": strings([f[2] for f in chunk.failed]),
            **chunk.table.to_arrays()})

    def load_detections(self) -> list[DetectChunk]:
        """The listed detection chunks; a damaged one is dropped (its images redone)."""
        chunks = []
        for path in self._listed("detections", self.det_dir):
            try:
                with np.load(path, allow_pickle=False) as z:
                    failed = list(zip(z["failed_index"].tolist(), z["failed_reason"].tolist(),
                                      z["failed_message"].tolist(), strict=True))
                    chunks.append(DetectChunk(np.asarray(z["done"]),
                                              DetectionTable.from_arrays(z), failed))
            except _CHUNK_ERRORS as exc:
                self._drop("detections", path, exc, "its images are detected again")
        return chunks

    def save_scenes(self, scenes: np.ndarray, groups: list[list[np.ndarray]],
                    scores: list[np.ndarray]) -> None:
        """scenes (s,) scene indices; per scene its objects' detection indices and scores.

        Detection indices refer to the run's DetectionTable, whose row order (images in
        order, detections in decoder order) a resumed run rebuilds identically.
        """
        flat = [g for per_scene in groups for g in per_scene]
        self._add_chunk("scenes", self.scene_dir, {
            "scene": scenes,
            "objects_per_scene": np.array([len(g) for g in groups], np.int64),
            "members_per_object": np.array([len(g) for g in flat], np.int64),
            "members": np.concatenate(flat).astype(np.int64) if flat else np.zeros(0, np.int64),
            "score": np.concatenate(scores) if scores else np.zeros(0),
        })

    def load_scenes(self) -> tuple[list[int], list[np.ndarray], list[float]]:
        """Scene indices done, and every stored scene object's members and score."""
        done, groups, scores = [], [], []
        for path in self._listed("scenes", self.scene_dir):
            try:
                with np.load(path, allow_pickle=False) as z:
                    scene = z["scene"].tolist()
                    members = np.split(z["members"], np.cumsum(z["members_per_object"])[:-1]) \
                        if len(z["members_per_object"]) else []
                    score = z["score"].tolist()
            except _CHUNK_ERRORS as exc:
                self._drop("scenes", path, exc, "its scenes are associated again")
                continue
            done.extend(scene)
            groups.extend(members)
            scores.extend(score)
        return done, groups, scores

    def load_scene_groups(self) -> dict[int, list[np.ndarray]]:
        """Scene (or tile) index -> its stored objects' members, for every stored scene."""
        out: dict[int, list[np.ndarray]] = {}
        for path in self._listed("scenes", self.scene_dir):
            try:
                with np.load(path, allow_pickle=False) as z:
                    members = np.split(z["members"], np.cumsum(z["members_per_object"])[:-1]) \
                        if len(z["members_per_object"]) else []
                    counts = z["objects_per_scene"].tolist()
                    starts = np.cumsum([0] + counts)
                    chunk = {int(s): members[a:b] for s, a, b in
                             zip(z["scene"].tolist(), starts[:-1], starts[1:], strict=True)}
            except _CHUNK_ERRORS as exc:
                self._drop("scenes", path, exc, "its scenes are associated again")
                continue
            out.update(chunk)
        return out

    def remove(self) -> None:
        """Delete the store (the map is written) and release the lock."""
        shutil.rmtree(self.root, ignore_errors=True)
        self._unlock()


def run_manifest(model_path: Path, images: MapImages, scenes: Sequence[Sequence[int]],
                 options: MapOptions) -> dict[str, Any]:
    """What must match for --resume: the model file, the images (ids, paths, each file's
    size and mtime), the scenes and the options."""
    stat = Path(model_path).stat()
    digest = hashlib.sha1()
    for i, p in zip(images.ids, images.paths, strict=True):
        try:  # a re-exported image keeps its path but not its size and mtime
            st = Path(p).stat()
            size, mtime = st.st_size, st.st_mtime_ns
        except OSError:
            size = mtime = -1
        # surrogateescape: a file name that is not UTF-8 hashes as its own bytes
        digest.update(f"{i}\0{p}\0{size}\0{mtime}\n".encode("utf-8", "surrogateescape"))
    scene_digest = hashlib.sha1(json.dumps([list(s) for s in scenes]).encode())
    return {"format": PARTIAL_FORMAT, "model": str(Path(model_path).resolve()),
            "model_bytes": stat.st_size, "model_mtime_ns": stat.st_mtime_ns,
            "images": digest.hexdigest(), "scenes": scene_digest.hexdigest(),
            "options": options.fingerprint()}


def refuse_single_process_resume(top: Path) -> None:
    """UsageError when one process is asked to resume the per-rank store of a torchrun
    run (it would find no manifest of its own)."""
    if not (top / MANIFEST_NAME).is_file() and any(top.glob("rank-*")):
        raise UsageError(f"--resume: {top} was made by a torchrun run (one folder per "
                         "rank): resume it under torchrun with the same processes, or use "
                         "--overwrite to start over")
