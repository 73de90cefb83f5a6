"""The cache of validated episodes: one folder per (source content, episode-stage configuration, seed),
one robomimic HDF5 file per completed stage (states, actions, low-dim observations, datagen_info: no camera
frames), so a second construction reuses it, a changed configuration builds anew, and an interrupted build
resumes after its last completed stage. Every file is written under a temporary name and renamed when
complete, and the manifest is written last: a folder without one is never taken as a finished cache."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..episodes import EpisodeSet
from ..io.robomimic import read_robomimic, write_robomimic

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
        """Stage i's episodes if it completed (its file and its marker both exist), else None."""
        if not (self.stage_file(i).exists() and self._marker(i).exists()):
            return None
        return read_robomimic(self.stage_file(i))

    def stage_report(self, i: int) -> dict[str, Any]:
        return json.loads(self._marker(i).read_text())

    def save_stage(self, i: int, episodes: EpisodeSet, report: dict[str, Any]) -> EpisodeSet:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_robomimic(episodes, self.stage_file(i))
        _atomic_write(self._marker(i), json.dumps(report, default=str, indent=1))
        return read_robomimic(self.stage_file(i))

    def finish(self, summary: dict[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        _atomic_write(self.manifest, json.dumps(summary, default=str, indent=1))

    @property
    def complete(self) -> bool:
        return self.manifest.exists()


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
