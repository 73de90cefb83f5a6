"""The Dataset's frame cache: every frame of every episode rendered once, one HDF5 file per camera and
image size beside the episode cache (`frames_<camera>_<H>x<W>.hdf5`, dataset `frames/<camera>`, one row per
state in episode order).

Rendering is most of the cost of an image Dataset on the CPU, and it parallelises: the episodes are cut
into chunks that the build's backend (the Dataset's `num_build_workers` processes, or its
`build_backend`) renders, each worker with its own scene; the chunks' frames are written as they arrive, in
order, and dropped, so memory holds a few chunks whatever the size of the cache (on Ray, the shards
it keeps to resume an interrupted build are deleted once the files are whole). The frames are the same
whichever process rendered them (a state's render depends on the state alone). Each file is written under
a temporary name and renamed when whole: a killed build leaves no file that looks complete.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..backends import Backend, Serial, backend_for, run_key
from ..episodes import EpisodeSet
from ..sim.boundary import SimOptions, make_env
from ..sim.env import ControlledEnv

# States per chunk at most: a chunk's frames (3 cameras at 84x84: 21 KB a state each) travel in one
# message from the worker and sit in memory until written.
CHUNK_STATES = 1024


def frame_cache_paths(folder: Path, cameras: Sequence[str], size: tuple[int, int]) -> dict[str, Path]:
    h, w = size
    return {cam: folder / f"frames_{cam}_{h}x{w}.hdf5" for cam in cameras}


def chunk_episodes(lengths: Sequence[int], workers: int, cap: int = CHUNK_STATES) -> list[tuple[int, int]]:
    """Consecutive episode ranges [a, b): about four per worker so that none waits long on the last one,
    each at most `cap` states unless a single episode is longer."""
    total = int(sum(lengths))
    target = max(1, min(cap, -(-total // max(1, 4 * workers))))
    chunks, start, states = [], 0, 0
    for i, n in enumerate(lengths):
        if states and states + n > target:
            chunks.append((start, i))
            start, states = i, 0
        states += int(n)
    if start < len(lengths):
        chunks.append((start, len(lengths)))
    return chunks


@dataclass
class _Chunk:
    first_episode: int
    frames: dict[str, np.ndarray] | None  # camera -> (states, H, W, 3) uint8; None once written


# Per worker process: the scene that renders its chunks and the episodes whose states it renders.
_worker: tuple[ControlledEnv, EpisodeSet] | None = None


def _init_worker(episodes: EpisodeSet, sim: SimOptions | None) -> None:
    global _worker
    os.environ.setdefault("MUJOCO_GL", "egl")
    _worker = (make_env(episodes, options=sim), episodes)


def _release_worker() -> None:
    global _worker
    if _worker is not None:
        _worker[0].scene.close()
    _worker = None


def _render_chunk(job: tuple[int, int, tuple[str, ...], int, int]) -> _Chunk:
    a, b, cameras, h, w = job
    assert _worker is not None
    env, episodes = _worker
    states = np.concatenate([np.asarray(episodes[i].states) for i in range(a, b)])
    frames = {cam: np.empty((len(states), h, w, 3), np.uint8) for cam in cameras}
    for row, state in enumerate(states):
        env.set_render_state(state)
        for cam in cameras:
            env.scene.render(cam, h, w, out=frames[cam][row])
    return _Chunk(a, frames)


def build_frame_cache(
    episodes: EpisodeSet,
    folder: Path,
    cameras: Sequence[str],
    size: tuple[int, int],
    *,
    sim: SimOptions | None = None,
    num_workers: int = 0,
    backend: Backend | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Path]:
    """camera -> its frame cache file, rendering the cameras whose file is missing (another Dataset over
    the same episodes may have made the others). `progress(n)` is told of every n states written."""
    import h5py

    paths = frame_cache_paths(folder, cameras, size)
    missing = tuple(cam for cam, path in paths.items() if not path.exists())
    if not missing:
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    lengths = [len(e) for e in episodes]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    runner = backend_for(num_workers, backend)
    workers = 1 if isinstance(runner, Serial) else getattr(runner, "workers", None) or 4
    jobs = [(a, b, missing, h, w) for a, b in chunk_episodes(lengths, int(workers))]
    tmps = {cam: paths[cam].with_name(f".{paths[cam].name}.partial-{os.getpid()}") for cam in missing}
    files = []
    try:
        sets = {}
        for cam in missing:
            files.append(h5py.File(tmps[cam], "w"))
            shape = (int(offsets[-1]), h, w, 3)
            sets[cam] = files[-1].create_dataset(f"frames/{cam}", shape, np.uint8, chunks=(1, h, w, 3))

        def write(chunk: _Chunk) -> None:
            assert chunk.frames is not None
            row = int(offsets[chunk.first_episode])
            for cam, frames in chunk.frames.items():
                sets[cam][row : row + len(frames)] = frames
            n = len(next(iter(chunk.frames.values())))
            chunk.frames = None  # written: the backend's list of results keeps only the empty chunk
            if progress:
                progress(n)

        runner.run_jobs(
            (_init_worker, (episodes.without_frames(), sim)),
            _render_chunk,
            jobs,
            key=run_key("frame_cache", str(folder), missing, h, w),  # the folder is the episodes' cache
            progress=write,
            release=_release_worker,
        )
        for f in files:
            f.close()
        for cam in missing:  # each file whole, or not there
            os.replace(tmps[cam], paths[cam])
        # Ray keeps each finished shard on disk so that an interrupted run resumes; once the files are
        # whole those shards are a second copy of every frame.
        shards = getattr(runner, "stats", {}).get("shard_dir")
        if shards:
            shutil.rmtree(shards, ignore_errors=True)
    finally:
        for f in files:
            f.close()
        for tmp in tmps.values():
            if tmp.exists():
                tmp.unlink()
    return paths
