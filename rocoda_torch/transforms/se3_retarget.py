"""`SE3Retarget`: SE(3)-equivariant generation of new demonstrations (MimicGen's method) as an
episode-stage transform, validated by execution in MuJoCo.

Trial t of a run with seed s draws its scene, source segments, boundary offsets and action noise from
`(s, t)`, so the generated demos do not depend on the number of worker processes.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..backends import Backend, backend_for, run_key
from ..causal.phases import PhaseTable, segment
from ..episodes import EpisodeSet, fingerprint
from ..retarget.generate import RetargetConfig, Retargeter, Trial
from ..retarget.phase_subtasks import add_phase_signals, infer_phase_subtasks
from ..retarget.sources import load_sources
from ..sim.boundary import SimOptions, make_env
from ..sim.scene import Scene
from ..sim.tasks.base import Subtask


@dataclass
class GenerationReport:
    attempts: int
    successes: int
    causes: dict[str, int]  # failure cause -> count ("success" counts the successes)
    action_kind: str
    # Source demo -> {"attempts", "successes"} of the trials that followed it (a trial counts once for each
    # source it took a segment from; "(none)" for trials that failed before taking any): a source whose
    # trials fail far more often than the others' is a demo worth looking at.
    by_source: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0

    def weak_sources(self, factor: float = 2.0, min_attempts: int = 5) -> list[str]:
        """Sources, worst first, whose trials failed at least `factor` times as often as all the trials
        did (over at least `min_attempts` trials)."""
        overall = 1.0 - self.success_rate
        weak = []
        for name, n in self.by_source.items():
            failed = 1.0 - n["successes"] / n["attempts"]
            enough = name != "(none)" and n["attempts"] >= min_attempts
            if enough and failed > 0 and failed >= factor * overall:
                weak.append((failed, name))
        return [name for _, name in sorted(weak, key=lambda x: (-x[0], x[1]))]


def by_source(trials: list[Trial]) -> dict[str, dict[str, int]]:
    counts: dict[str, dict[str, int]] = {}
    for t in trials:
        for name in dict.fromkeys(seg["source"] for seg in t.segments) or ["(none)"]:
            n = counts.setdefault(name, {"attempts": 0, "successes": 0})
            n["attempts"] += 1
            n["successes"] += int(t.success)
    return dict(sorted(counts.items()))


class SE3Retarget:
    stage = "episode"

    def __init__(
        self,
        num_demos: int = 100,
        *,
        mode: str = "successes",
        action_kind: str | None = None,
        subtasks: tuple[Subtask, ...] | str | None = None,
        pose_sampler: Callable[[Scene, np.random.Generator], None] | None = None,
        max_attempts: int | None = None,
        sim: SimOptions | None = None,
        **config: Any,
    ) -> None:
        """`num_demos` successful demos (mode 'successes', MimicGen's guarantee mode) or `num_demos`
        attempts keeping the successes (mode 'attempts'). `action_kind` of the generated demos defaults to
        the source's. `subtasks`: the task's declared subtasks by default, a tuple of `Subtask`s, or
        "phases" for subtasks made from the gripper phases with inferred targets (for data without
        subtask signals). `pose_sampler(scene, rng)` places the objects of each new scene (a module-level
        function, so worker processes can use it); the task's placement ranges otherwise. Other keywords go
        to `RetargetConfig`."""
        if isinstance(subtasks, str) and subtasks != "phases":
            raise ValueError(f"subtasks must be a tuple of Subtask, 'phases' or None, got {subtasks!r}")
        if mode not in ("successes", "attempts"):
            raise ValueError(f"mode must be 'successes' or 'attempts', got {mode!r}")
        if num_demos < 1:
            raise ValueError(f"num_demos must be >= 1, got {num_demos}")
        self.num_demos = num_demos
        self.mode = mode
        self.action_kind = action_kind
        self.subtasks = subtasks
        self.pose_sampler = pose_sampler
        self.keeps_sources = False  # like MimicGen, the generated demos replace their sources
        self.max_attempts = max_attempts or 20 * num_demos
        self.sim = sim  # how to build the simulator of a recorded dataset (asset roots, overrides)
        self.retarget = RetargetConfig(**config)

    def config(self) -> dict[str, Any]:
        return {
            "transform": "SE3Retarget",
            "num_demos": self.num_demos,
            "mode": self.mode,
            "action_kind": self.action_kind,
            "subtasks": [asdict(s) for s in self.subtasks]
            if isinstance(self.subtasks, tuple)
            else self.subtasks,
            "pose_sampler": _qualname(self.pose_sampler),
            "max_attempts": self.max_attempts,
            "sim": None if self.sim is None else self.sim.config(),
            **asdict(self.retarget),
        }

    def __repr__(self) -> str:
        selection = self.retarget.selection
        return f"SE3Retarget(num_demos={self.num_demos}, mode={self.mode!r}, selection={selection!r})"

    def retargeter(self, episodes: EpisodeSet) -> Retargeter:
        """A Retargeter over the episodes in this process (its own MuJoCo scene)."""
        kind = self.action_kind or episodes.meta.action_space.kind
        env = make_env(episodes, action_kind=kind, options=self.sim)
        source_env = env if kind == episodes.meta.action_space.kind else make_env(episodes, options=self.sim)
        sources = load_sources(episodes, source_env)
        if self.subtasks == "phases" or (self.subtasks is None and not env.subtasks):
            phases = segment(episodes)
            subtasks = infer_phase_subtasks(_comparable(episodes, phases), phases, source_env.scene)
            add_phase_signals(sources, phases)
            sources = [s for s in sources if s.name in phases.comparable]
        else:
            subtasks = self.subtasks or env.subtasks
        return Retargeter(env, sources, subtasks, self.retarget, pose_sampler=self.pose_sampler)

    def generate(
        self,
        episodes: EpisodeSet,
        *,
        seed: int = 0,
        num_workers: int = 0,
        progress: Callable[[int], None] | None = None,
        backend: Backend | None = None,
    ) -> tuple[EpisodeSet, GenerationReport]:
        """Run trials 0, 1, 2, ... until `num_demos` successes (or attempts); returns the successful demos,
        in trial order, and the report of every trial run. `backend` (`rocoda_torch.backends`: a local
        pool, Ray) runs the trials; by default a pool of `num_workers` processes, or this process."""
        plain = episodes.without_frames()
        trials: list[Trial] = backend_for(num_workers, backend).run_jobs(
            (_init_worker, (self, plain)),
            _work,
            [(seed, i) for i in range(self.max_attempts)],
            key=run_key("SE3Retarget", self.config(), seed, fingerprint(plain)),
            stop=self._done,
            progress=(lambda t: progress(1) if t.success else None) if progress else None,
            release=_release_worker,
        )
        trials = self._trim(trials)
        demos = [t.episode for t in trials if t.success]
        for j, ep in enumerate(demos):
            ep.name = f"demo_{j}"
        causes = Counter(("success" if t.success else t.cause) for t in trials)
        meta = make_env(episodes, action_kind=self._kind(episodes), options=self.sim).meta()
        meta.cameras = episodes.meta.cameras
        report = GenerationReport(
            len(trials), len(demos), dict(causes), self._kind(episodes), by_source(trials)
        )
        return EpisodeSet(demos, meta), report

    def __call__(self, episodes: EpisodeSet) -> EpisodeSet:
        return self.generate(episodes)[0]

    def _kind(self, episodes: EpisodeSet) -> str:
        return self.action_kind or episodes.meta.action_space.kind

    def _done(self, trials: list[Trial]) -> bool:
        if self.mode == "attempts":
            return len(trials) >= self.num_demos
        return sum(t.success for t in trials) >= self.num_demos

    def _trim(self, trials: list[Trial]) -> list[Trial]:
        """Keep trials in index order up to the one that completes the count, so that the result is the
        same whether trials ran one by one or in parallel batches."""
        trials = sorted(trials, key=lambda t: t.index)
        if self.mode == "attempts":
            return trials[: self.num_demos]
        wins = 0
        for n, t in enumerate(trials):
            wins += t.success
            if wins >= self.num_demos:
                return trials[: n + 1]
        return trials


def _qualname(fn: Callable | None) -> str | None:
    return None if fn is None else f"{fn.__module__}.{fn.__qualname__}"


def _comparable(episodes: EpisodeSet, phases: PhaseTable) -> EpisodeSet:
    return EpisodeSet([e for e in episodes if e.name in phases.comparable], episodes.meta, path=episodes.path)


_worker: Retargeter | None = None


def _init_worker(transform: SE3Retarget, episodes: EpisodeSet) -> None:
    global _worker
    os.environ.setdefault("MUJOCO_GL", "egl")
    _worker = transform.retargeter(episodes)


def _release_worker() -> None:
    global _worker
    _worker = None


def _work(args: tuple[int, int]) -> Trial:
    assert _worker is not None
    return _worker.attempt(*args)
