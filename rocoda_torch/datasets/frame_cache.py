"""The Dataset's frame cache: every frame of every episode rendered once, one HDF5 file per camera and
image size beside the episode cache (`frames_<camera>_<H>x<W>.hdf5`, dataset `frames/<camera>`, one row per
state in episode order).

Rendering is most of the cost of an image Dataset on the CPU, and it parallelises: the build's backend
(the Dataset's `num_build_workers` processes, or its `build_backend`) renders the episodes in chunks
(`sim/frames.py`), written in order as they arrive (on Ray, the shards it keeps to resume an interrupted
build are deleted once the files are whole). Each file is written under a temporary name and renamed when
whole: a killed build leaves no file that looks complete.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..backends import Backend, run_key
from ..episodes import EpisodeSet
from ..sim.boundary import SimOptions, render_key
from ..sim.frames import FrameChunk, render_frames


def frame_cache_paths(
    folder: Path, cameras: Sequence[str], size: tuple[int, int], variant: str = ""
) -> dict[str, Path]:
    """camera -> its frame cache file; `variant` is the render's `SimOptions.render_key` (frames made
    another way are another file)."""
    h, w = size
    return {cam: folder / f"frames_{cam}_{h}x{w}{variant}.hdf5" for cam in cameras}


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

    variant = render_key(sim)
    paths = frame_cache_paths(folder, cameras, size, variant)
    missing = tuple(cam for cam, path in paths.items() if not path.exists())
    if not missing:
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in episodes])]).astype(int)
    tmps = {cam: paths[cam].with_name(f".{paths[cam].name}.partial-{os.getpid()}") for cam in missing}
    files = []
    try:
        sets = {}
        for cam in missing:
            files.append(h5py.File(tmps[cam], "w"))
            shape = (int(offsets[-1]), h, w, 3)
            sets[cam] = files[-1].create_dataset(f"frames/{cam}", shape, np.uint8, chunks=(1, h, w, 3))

        def write(chunk: FrameChunk) -> None:
            assert chunk.frames is not None
            a, b = int(offsets[chunk.first]), int(offsets[chunk.end])
            for cam, frames in chunk.frames.items():
                sets[cam][a:b] = frames
            if progress:
                progress(b - a)

        stats = render_frames(
            episodes,
            missing,
            size,
            write,
            key=run_key(
                "frame_cache", str(folder), missing, h, w, variant
            ),  # the folder is the episodes' cache
            sim=sim,
            num_workers=num_workers,
            backend=backend,
        )
        for f in files:
            f.close()
        for cam in missing:  # each file whole, or not there
            os.replace(tmps[cam], paths[cam])
        # Ray keeps each finished shard on disk so that an interrupted run resumes; once the files are
        # whole those shards are a second copy of every frame.
        if stats.get("shard_dir"):
            shutil.rmtree(stats["shard_dir"], ignore_errors=True)
    finally:
        for f in files:
            f.close()
        for tmp in tmps.values():
            if tmp.exists():
                tmp.unlink()
    return paths
