"""The cache of validated episodes: one folder per (source content, episode-stage configuration, seed),
one robomimic HDF5 file per completed stage (states, actions, low-dim observations, datagen_info: no camera
frames), so a second construction reuses it, a changed configuration builds anew, and an interrupted build
resumes after its last completed stage. Every file is written under a temporary name and renamed when
complete, and the manifest is written last: a folder without one is never taken as a finished cache.
Each stage's marker holds its file's size and SHA-256: a stage file damaged afterwards (a partial copy, a
full disk, an edit) is found on load, reported with a warning and rebuilt from the stage before it."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..episodes import EpisodeSet
from ..io.robomimic import read_robomimic, write_robomimic
from ..io.validate import DatasetError

FORMAT_VERSION = 1


def default_root() -> Path:
    return Path(os.environ.get("ROCODA_CACHE", Path.home() / ".cache" / "rocoda_torch"))


def fingerprint(episodes: EpisodeSet) -> str:
    """A digest of what the episode stages read: names, states, actions, datagen_info and metadata (not
    the camera frames, which they never read)."""
    h = hashlib.sha256()
    h.update(episodes.meta.to_json().encode())
    h.update(json.dumps(episodes.meta.env_args, sort_keys=True, default=str).encode())
    for ep in episodes:
        h.update(ep.name.encode())
        for arr in (ep.states, ep.actions):
            a = np.ascontiguousarray(arr)
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.tobytes())
        dg = ep.datagen
        if dg is not None:
            for name in ("eef_pose", "target_pose", "gripper_action"):
                value = getattr(dg, name)
                if value is not None:
                    h.update(name.encode() + np.ascontiguousarray(value).tobytes())
            for group in (dg.object_poses, dg.subtask_term_signals):
                for k in sorted(group):
                    h.update(k.encode() + np.ascontiguousarray(group[k]).tobytes())
    return h.hexdigest()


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
    def manifest(self) -> Path:
        return self.dir / "manifest.json"

    def load_stage(self, i: int) -> EpisodeSet | None:
        """Stage i's episodes if it completed (its file and its marker both exist) and its file is sound,
        else None (a damaged stage is removed, with a warning, so that the build makes it again)."""
        path = self.stage_file(i)
        if not (path.exists() and self._marker(i).exists()):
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

    def stage_report(self, i: int) -> dict[str, Any]:
        """What stage i reported when it was built (its file's digest aside)."""
        return {k: v for k, v in json.loads(self._marker(i).read_text()).items() if k != "file"}

    def save_stage(self, i: int, episodes: EpisodeSet, report: dict[str, Any]) -> EpisodeSet:
        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.stage_file(i)
        write_robomimic(episodes, path)
        report = {**report, "file": {"bytes": path.stat().st_size, "sha256": _sha256(path)}}
        _atomic_write(self._marker(i), json.dumps(report, default=str, indent=1))
        return read_robomimic(path)

    def finish(self, summary: dict[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        _atomic_write(self.manifest, json.dumps(summary, default=str, indent=1))

    @property
    def complete(self) -> bool:
        return self.manifest.exists()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
