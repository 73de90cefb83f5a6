"""`rocoda demo`: the main job on a built-in task, end to end.

At this stage: record source demonstrations with the task's scripted expert, write them as a robomimic
HDF5 file with MimicGen's datagen_info, and save a preview grid of frames.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from .episodes import EpisodeSet
from .io.robomimic import write_robomimic
from .sim.record import collect_expert_demos
from .sim.tasks import DEFAULT_TASK, make_task


def run_demo(
    task: str = DEFAULT_TASK,
    out: str | os.PathLike = "rocoda_demo_out",
    num_demos: int = 10,
    seed: int = 0,
    quiet: bool = False,
    image_size: int = 84,
) -> dict[str, Path]:
    """Make `num_demos` expert demos of `task` into `out`; returns the paths written."""
    make_task(task)  # an unknown task name fails here, before anything is written
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))

    start = time.perf_counter()
    bar = _progress(num_demos, f"{task}: expert demos", quiet)
    demos, attempts = collect_expert_demos(
        task, num_demos, seed=seed, image_size=image_size, progress=bar.update
    )
    bar.close()
    elapsed = time.perf_counter() - start

    source_path = out_dir / f"{task}_source.hdf5"
    write_robomimic(demos, source_path)
    preview_path = out_dir / f"{task}_preview.png"
    save_preview(demos, preview_path)

    lengths = [len(e) for e in demos]
    say(f"task            {task}")
    say(f"expert success  {num_demos}/{attempts} attempts ({100.0 * num_demos / attempts:.0f}%)")
    say(f"steps per demo  min {min(lengths)}  mean {np.mean(lengths):.0f}  max {max(lengths)}")
    say(f"time            {elapsed:.1f} s")
    say(f"source demos    {source_path}")
    say(f"preview         {preview_path}")
    return {"source": source_path, "preview": preview_path}


def save_preview(demos: EpisodeSet, path: Path, rows: int = 3, frames: int = 6) -> None:
    """A grid of camera frames: one row per demo and camera, `frames` evenly spaced steps per row."""
    from PIL import Image

    tiles = []
    for ep in list(demos)[:rows]:
        for cam in demos.meta.cameras:
            images = ep.obs.get(f"{cam}_image")
            if images is None:
                continue
            idx = np.linspace(0, len(ep) - 1, frames).round().astype(int)
            tiles.append(np.concatenate([np.asarray(images[i]) for i in idx], axis=1))
    if not tiles:
        raise ValueError("no camera observations to preview")
    grid = np.concatenate(tiles, axis=0)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.png")
    Image.fromarray(grid).save(tmp)
    os.replace(tmp, path)


class _progress:
    """A tqdm bar on stderr, or nothing when quiet."""

    def __init__(self, total: int, desc: str, quiet: bool) -> None:
        self._bar = None
        if not quiet:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, file=sys.stderr, leave=False)

    def update(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
