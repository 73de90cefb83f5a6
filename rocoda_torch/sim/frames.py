"""Frames of every state of a set of episodes, rendered in parallel: the episodes are cut into chunks of
consecutive episodes that a backend (`rocoda_torch.backends`: this process, a local pool, Ray) renders,
each worker with its own scene, and handed to the caller in episode order as they arrive, so that the
caller writes them out and memory holds a few chunks whatever the number of frames. A state's render
depends on the state alone, so the frames are the same whichever process rendered them.

Used by the Dataset's frame cache and by `rocoda augment --render`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..backends import Backend, Serial, backend_for
from ..episodes import EpisodeSet
from .boundary import SimOptions, make_env
from .env import ControlledEnv

# States per chunk at most: a chunk's frames (3 cameras at 84x84: 21 KB a state each) travel in one
# message from the worker and sit in memory until written.
CHUNK_STATES = 1024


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
class FrameChunk:
    """The frames of episodes [first, end): camera -> (states, H, W, 3) uint8, None once consumed."""

    first: int
    end: int
    frames: dict[str, np.ndarray] | None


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


def _render_chunk(job: tuple[int, int, tuple[str, ...], int, int]) -> FrameChunk:
    a, b, cameras, h, w = job
    assert _worker is not None
    env, episodes = _worker
    states = np.concatenate([np.asarray(episodes[i].states) for i in range(a, b)])
    frames = {cam: np.empty((len(states), h, w, 3), np.uint8) for cam in cameras}
    for row, state in enumerate(states):
        env.set_render_state(state)  # positions are all a render needs
        for cam in cameras:
            env.scene.render(cam, h, w, out=frames[cam][row])
    return FrameChunk(a, b, frames)


def render_frames(
    episodes: EpisodeSet,
    cameras: Sequence[str],
    size: tuple[int, int],
    consume: Callable[[FrameChunk], None],
    *,
    key: str,
    sim: SimOptions | None = None,
    num_workers: int = 0,
    backend: Backend | None = None,
) -> dict:
    """Render `cameras` at `size` (H, W) for every state of `episodes`, calling `consume(chunk)` for each
    chunk in episode order (the chunk's frames are dropped after it returns). `key` names the run for
    backends that keep shards to resume (Ray). Returns the backend's stats (empty for most)."""
    h, w = size
    runner = backend_for(num_workers, backend)
    workers = 1 if isinstance(runner, Serial) else getattr(runner, "workers", None) or 4
    lengths = [len(e) for e in episodes]
    jobs = [(a, b, tuple(cameras), h, w) for a, b in chunk_episodes(lengths, int(workers))]

    def take(chunk: FrameChunk) -> None:
        consume(chunk)
        chunk.frames = None  # consumed: the backend's list of results keeps only the empty chunk

    runner.run_jobs(
        (_init_worker, (episodes.without_frames(), sim)),
        _render_chunk,
        jobs,
        key=key,
        progress=take,
        release=_release_worker,
    )
    return dict(getattr(runner, "stats", {}) or {})
