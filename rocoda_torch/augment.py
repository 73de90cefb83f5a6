"""`rocoda augment`: the episode stages as a command, for users who want files rather than a Dataset
(MimicGen's generate step).

SRC (a robomimic / MimicGen / robosuite / LIBERO file, or one `rocoda` wrote) -> SE3Retarget to N new
demos (they replace the sources, as MimicGen's do) -> CausalResample, K counterfactuals of each demo
(kept beside them; a draw that resampled nothing is dropped) -> DST, a robomimic file that robomimic,
robosuite and MimicGen read back: per-demo `model_file`, `states` in the source's flat layout, actions
in the source's convention, `datagen_info`, the source's env_args and each demo's provenance. With
`--render`, every demo's frames are rendered for those cameras (upright, robomimic's convention) by the
stages' workers; without it the file holds no frames (a Dataset renders them). Low-dimensional
observation keys are the ones every demo has: the source's keys that the simulator can recompute at new
states.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .backends import Backend, run_key
from .episodes import Episode, EpisodeSet, fingerprint
from .errors import UsageError
from .io.robomimic import read_robomimic, write_robomimic
from .progress import Progress
from .sim.boundary import SimOptions, make_env, render_key
from .sim.frames import render_frames


def augment(
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    se3: int = 0,
    causal: int = 0,
    render: Sequence[str] = (),
    size: int = 84,
    workers: int = 0,
    backend: Backend | None = None,
    seed: int = 0,
    sim: SimOptions | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run the stages asked for and write DST; returns a summary (demos per stage, success rates)."""
    from .transforms import CausalResample, SE3Retarget

    out = Path(out)
    if out.exists() and (out.is_dir() or not overwrite):
        raise FileExistsError(
            f"{out} exists; choose another --out" + ("" if out.is_dir() else " or pass --overwrite")
        )
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: its folder {out.parent} does not exist")
    if se3 < 0 or causal < 0 or size < 1:
        raise UsageError(f"--se3 and --causal must be >= 0 and --size >= 1, got {se3}, {causal}, {size}")
    episodes = read_robomimic(source)
    summary: dict[str, Any] = {"source": os.fspath(source), "source_demos": len(episodes)}
    current = episodes.without_frames()
    if render:  # before any stage runs: a typo in a camera name should not cost the whole generation
        _check_cameras(make_env(current, options=sim), list(render))
    if se3:
        bar = Progress("SE3Retarget", progress)
        current, report = SE3Retarget(se3, sim=sim).generate(
            current, seed=seed, num_workers=workers, progress=bar.update, backend=backend
        )
        bar.close()
        summary["se3"] = {
            "attempts": report.attempts,
            "successes": report.successes,
            "success_rate": round(report.success_rate, 4),
            "causes": report.causes,
            "by_source": report.by_source,
            "weak_sources": report.weak_sources(),
        }
    if causal:
        bar = Progress("CausalResample", progress)
        transform = CausalResample(num_per_episode=causal, sim=sim)
        cfs, stats = transform.generate(
            current, seed=seed, num_workers=workers, progress=bar.update, backend=backend
        )
        bar.close()
        # A draw that resampled nothing is its source again: not a new demo.
        new = [e for e in cfs if e.provenance.params.get("assignments")]
        current = EpisodeSet([*current, *new], current.meta, path=current.path)
        summary["causal"] = {
            "counterfactuals": len(new),
            "unchanged_dropped": len(cfs) - len(new),
            **_stats(stats),
        }
    current = _common_obs(current)
    if render:
        current = _render(current, list(render), size, sim, progress, workers, backend)
        summary["rendered"] = {
            "cameras": list(render),
            "size": size,
            "reflections": (sim or SimOptions()).reflections,
        }
    current = _renamed(current, episodes)
    write_robomimic(current, out)
    summary.update(out=os.fspath(out), demos=len(current), samples=current.total_samples)
    return summary


def _stats(stats) -> dict[str, int]:
    return {
        "draws": int(sum(stats.draws.values())),
        "accepted": int(sum(stats.accepted.values())),
        "kept_from_source": int(sum(stats.kept.values())),
    }


def _common_obs(episodes: EpisodeSet) -> EpisodeSet:
    """Every demo with the low-dimensional keys that all demos have (new demos lack the recorded keys
    that cannot be recomputed at their states)."""
    keys = None
    for e in episodes:
        mine = {k for k, v in e.obs.items() if np.ndim(v) < 3}
        keys = mine if keys is None else keys & mine
    out = [
        dataclasses.replace(e, obs={k: v for k, v in e.obs.items() if k in keys}, next_obs={})
        for e in episodes
    ]
    return EpisodeSet(out, episodes.meta, path=episodes.path)


def _check_cameras(env, cameras: list[str]) -> None:
    unknown = [c for c in cameras if c not in env.scene.cameras]
    if unknown:
        raise UsageError(
            f"--render: cameras {unknown} are not in the scene; it has {list(env.scene.cameras)}"
        )


def _render(
    episodes: EpisodeSet,
    cameras: list[str],
    size: int,
    sim: SimOptions | None,
    progress: bool,
    workers: int,
    backend: Backend | None,
) -> EpisodeSet:
    """Every demo with its frames for `cameras`, rendered by the stages' workers (`sim/frames.py`)."""
    _check_cameras(make_env(episodes, options=sim), cameras)
    bar = Progress("rendering", progress)
    frames: dict[int, dict[str, np.ndarray]] = {}

    def keep(chunk) -> None:
        start = 0
        for i in range(chunk.first, chunk.end):  # a chunk holds consecutive demos: cut it back into them
            n = len(episodes[i])
            frames[i] = {c: f[start : start + n] for c, f in chunk.frames.items()}
            start += n
            bar.update(1)

    try:
        stats = render_frames(
            episodes,
            cameras,
            (size, size),
            keep,
            key=run_key("augment_render", fingerprint(episodes), cameras, size, render_key(sim)),
            sim=sim,
            num_workers=workers,
            backend=backend,
        )
    finally:
        bar.close()
    if stats.get("shard_dir"):  # Ray's copy of every frame, kept for resuming: the frames are here now
        shutil.rmtree(stats["shard_dir"], ignore_errors=True)
    out = [
        dataclasses.replace(e, obs={**e.obs, **{f"{c}_image": f for c, f in frames[i].items()}})
        for i, e in enumerate(episodes)
    ]
    meta = dataclasses.replace(episodes.meta, cameras=tuple(cameras))
    return EpisodeSet(out, meta, path=episodes.path)


def _renamed(episodes: EpisodeSet, source: EpisodeSet) -> EpisodeSet:
    """Demos named demo_0, demo_1, ... (robomimic's convention), each keeping its source's provenance
    file name; the source's env_args are kept so robosuite rebuilds the same environment."""
    out: list[Episode] = []
    for i, e in enumerate(episodes):
        prov = dataclasses.replace(
            e.provenance, source_file=e.provenance.source_file or os.fspath(source.path)
        )
        out.append(dataclasses.replace(e, name=f"demo_{i}", provenance=prov))
    meta = dataclasses.replace(episodes.meta, env_args=source.meta.env_args)
    return EpisodeSet(out, meta, attrs=source.attrs, file_attrs=source.file_attrs)
