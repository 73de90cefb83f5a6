"""The cache of validated episodes: one folder per (source content, episode-stage configuration, seed),
one robomimic HDF5 file per completed stage (states, actions, low-dim observations, datagen_info: no camera
frames), so a second construction reuses it, a changed configuration builds anew, and an interrupted build
resumes after its last completed stage. A stage that a shorter pipeline's cache already holds (the same
source, stage configurations up to it and seed) is taken from there rather than built again. Every file is
written under a temporary name and renamed when complete, and the manifest is written last: a folder
without one is never taken as a finished cache.
Each stage's marker holds its file's size and SHA-256: a stage file damaged afterwards (a partial copy, a
full disk, an edit) is found on load, reported with a warning and rebuilt from the stage before it.

Concurrent builders of one key (two training scripts, DDP ranks, a user's second terminal) do the work
once: a build holds an exclusive `flock` on the folder's `.build.lock`; the others wait for it and then
load what it wrote. The kernel drops the lock of a process that dies, however it dies, so a killed
builder never leaves a stale lock behind (the lock file itself may remain; it holds no state)."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from ..episodes import EpisodeSet
from ..io.robomimic import read_robomimic, write_robomimic
from ..io.validate import DatasetError
from ..paths import default_cache_root

FORMAT_VERSION = 1


def default_root() -> Path:
    return default_cache_root()


def cache_key(source_fingerprint: str, configs: list[dict[str, Any]], seed: int) -> str:
    text = json.dumps(
        {"format": FORMAT_VERSION, "source": source_fingerprint, "stages": configs, "seed": seed},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class EpisodeCache:
    def __init__(self, root: str | os.PathLike | None, key: str) -> None:
        self.dir = Path(root) if root is not None else default_root()
        self.dir = self.dir / key
        self.key = key

    def stage_file(self, i: int) -> Path:
        return self.dir / f"stage_{i}.hdf5"

    def _marker(self, i: int) -> Path:
        return self.dir / f"stage_{i}.json"

    @property
    def lock_path(self) -> Path:
        return self.dir / ".build.lock"

    @contextlib.contextmanager
    def build_lock(self, announce: bool = True):
        """Hold the key's build lock; yields the seconds spent waiting for another builder."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        waited = 0.0
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
                if holder == f"process {os.getppid()}" and _spawned_by_multiprocessing():
                    # Waiting would never end: the parent waits for this process, which it started.
                    raise RuntimeError(
                        f"rocoda: process {os.getpid()}, a worker that process {os.getppid()} started, is "
                        f"building the dataset its parent is building ({self.dir}): the script that builds "
                        f"it runs again in every spawned worker. Put the script's code under "
                        f'`if __name__ == "__main__":`.'
                    ) from None
                if announce:
                    print(
                        f"rocoda: waiting for {holder} to finish building the same cache ({self.dir})",
                        file=sys.stderr,
                        flush=True,
                    )
                start = time.perf_counter()
                fcntl.flock(fd, fcntl.LOCK_EX)
                waited = time.perf_counter() - start
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"process {os.getpid()}".encode(), 0)
            yield waited
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    @contextlib.contextmanager
    def lock_if_free(self):
        """The key's build lock if nobody holds it: yields True holding it, False (not waiting) otherwise."""
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            try:
                yield True
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    @property
    def manifest(self) -> Path:
        return self.dir / "manifest.json"

    def load_stage(self, i: int) -> EpisodeSet | None:
        """Stage i's episodes if it completed (its file and its marker both exist) and its file is sound,
        else None (a damaged stage is removed, with a warning, so that the build makes it again)."""
        path = self.stage_file(i)
        if not self.stage_exists(i):
            return None
        problem = self._damage(i)
        if problem is None:
            try:
                return read_robomimic(path)
            except DatasetError as exc:
                problem = str(exc)
        source = "the source" if i == 0 else f"stage {i - 1}"
        warnings.warn(
            f"cache {self.dir}: stage {i} is damaged ({problem}); rebuilding it from {source}", stacklevel=2
        )
        for stale in (self.manifest, self._marker(i), path):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
        return None

    def _damage(self, i: int) -> str | None:
        """Why stage i's file does not match its marker's size and digest (None: it does, or the marker
        predates digests)."""
        marker = json.loads(self._marker(i).read_text())
        expected = marker.get("file")
        if not expected:
            return None
        size = self.stage_file(i).stat().st_size
        if size != expected["bytes"]:
            return f"{size} bytes, the build wrote {expected['bytes']}"
        if _sha256(self.stage_file(i)) != expected["sha256"]:
            return "its SHA-256 differs from the one the build recorded"
        return None

    def stage_exists(self, i: int) -> bool:
        """Stage i completed here (its file and marker written; soundness is checked on load)."""
        return self.stage_file(i).exists() and self._marker(i).exists()

    def adopt_stage(self, i: int, other: EpisodeCache) -> bool:
        """Take stage i from another cache whose first i + 1 stages are this one's (the same source, stage
        configurations and seed: a shorter pipeline's cache, e.g. SE3Retarget alone before SE3Retarget +
        CausalResample), hard-linked where the filesystem allows, copied otherwise; its marker last, so
        that an interrupted adoption is no stage. False (nothing written) when the other has no sound
        stage i."""
        if other.dir == self.dir or not other.stage_exists(i):
            return False
        if other._damage(i) is not None:
            return False
        with self._writing(f"stage {i}"):
            self.dir.mkdir(parents=True, exist_ok=True)
            tmp = self.stage_file(i).with_name(f".{self.stage_file(i).name}.partial-{os.getpid()}")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            try:
                os.link(other.stage_file(i), tmp)
            except OSError:
                shutil.copyfile(other.stage_file(i), tmp)
            os.replace(tmp, self.stage_file(i))
            marker = json.loads(other._marker(i).read_text())
            marker["adopted_from"] = other.key
            _atomic_write(self._marker(i), json.dumps(marker, default=str, indent=1))
        return True

    def stage_report(self, i: int) -> dict[str, Any]:
        """What stage i reported when it was built (its file's digest and where it was adopted from aside)."""
        marker = json.loads(self._marker(i).read_text())
        return {k: v for k, v in marker.items() if k not in ("file", "adopted_from")}

    def save_stage(self, i: int, episodes: EpisodeSet, report: dict[str, Any]) -> EpisodeSet:
        with self._writing(f"stage {i}"):
            self.dir.mkdir(parents=True, exist_ok=True)
            path = self.stage_file(i)
            write_robomimic(episodes, path)
            report = {**report, "file": {"bytes": path.stat().st_size, "sha256": _sha256(path)}}
            _atomic_write(self._marker(i), json.dumps(report, default=str, indent=1))
        return read_robomimic(path)

    def finish(self, summary: dict[str, Any]) -> None:
        with self._writing("the manifest"):
            self.dir.mkdir(parents=True, exist_ok=True)
            _atomic_write(self.manifest, json.dumps(summary, default=str, indent=1))

    @contextlib.contextmanager
    def _writing(self, what: str):
        """Turn a full disk into one clear error; what was written so far stays a resumable build."""
        try:
            yield
        except OSError as exc:
            if not _no_space(exc):
                raise
            raise CacheWriteError(
                errno.ENOSPC,
                f"cache {self.dir}: no space left on the device while writing {what} "
                f"({_free_bytes(self.dir.parent) / 1e6:.1f} MB free); free some space or set cache_dir "
                "(or ROCODA_CACHE) to a folder on another disk, and run again to resume",
            ) from None

    def read_side_file(self, name: str) -> str | None:
        """A file a Dataset keeps beside the episodes (settle verdicts), or None when there is none."""
        try:
            return (self.dir / name).read_text()
        except FileNotFoundError:
            return None

    def write_side_file(self, name: str, text: str) -> None:
        with self._writing(name):
            self.dir.mkdir(parents=True, exist_ok=True)
            _atomic_write(self.dir / name, text)

    @property
    def complete(self) -> bool:
        return self.manifest.exists()


class CacheWriteError(OSError):
    """The cache could not be written (a full disk); the message says where and what to do."""


def _spawned_by_multiprocessing() -> bool:
    # A spawned process runs its parent's main script again, as a module `__mp_main__` that is not (yet)
    # `__main__`; everywhere else multiprocessing keeps the two names on one module.
    mp_main = sys.modules.get("__mp_main__")
    return mp_main is not None and mp_main is not sys.modules.get("__main__")


def _no_space(exc: OSError) -> bool:
    # h5py reports HDF5's write failures as OSError with the C errno in its message only.
    return exc.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left on device" in str(exc)


def _free_bytes(folder: Path) -> int:
    try:
        st = os.statvfs(folder)
    except OSError:
        return 0
    return st.f_bavail * st.f_frsize


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
