"""Subtasks from causal phases, for datasets without subtask signals: each arm's gripper phases become its
subtasks, and each subtask's target object is inferred from the source demos' contacts in MuJoCo.

A phase that ends with the gripper closing is a reach: its target is what the fingers touch as they close.
A phase that ends with the gripper opening is a carry: its target is what the held object touches as it is
let go (its support), or nothing when that is a fixture (a basket, a bin: they never move, so the path is
not moved either). The last phase (the retreat) has no target. Votes are taken over the source demos.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from ..causal.graphs import EVENT_LOOKAHEAD, _contact_graphs, stateful_entities
from ..causal.phases import PhaseTable, gripper_closed
from ..episodes import EpisodeSet
from ..sim.scene import Scene
from ..sim.tasks.base import Subtask
from .sources import SourceDemo


def phase_signal(arm: str, k: int) -> str:
    """Name of the synthetic signal that turns on when phase k of `arm` ends."""
    return f"{arm}_phase{k}_end"


def infer_phase_subtasks(episodes: EpisodeSet, phases: PhaseTable, scene: Scene) -> tuple[Subtask, ...]:
    entities = stateful_entities(episodes.meta)
    index = {e: i for i, e in enumerate(entities)}
    scene_to_graph = np.array([index.get(e.name, -1) for e in scene.entities])
    arms = phases.arms
    dims = episodes.meta.action_space.dims_per_arm
    votes: dict[tuple[str, int], Counter] = {(a, k): Counter() for a in arms for k in range(phases.counts[a])}
    for name in phases.comparable:
        ep = episodes[name]
        touching = _contact_graphs(ep.states, scene, scene_to_graph, len(entities), 0.0)
        T = len(ep)
        for i, arm in enumerate(arms):
            closed = gripper_closed(ep, i, dims)
            a = index[arm]
            for k in range(phases.counts[arm] - 1):
                s, e = phases.phases[name][arm].span(k)
                window = touching[max(e - 1, 0) : min(e + EVENT_LOOKAHEAD, T)].any(axis=0)
                if not closed[e - 1] and closed[min(e, T - 1)]:  # a reach: what the fingers close on
                    touched = [entities[j] for j in np.flatnonzero(window[a]) if entities[j] not in arms]
                    votes[arm, k][touched[0] if touched else None] += 1
                else:  # a carry: what the held object rests on when let go
                    during = touching[s:e].any(axis=0)
                    held = [j for j in np.flatnonzero(during[a]) if entities[j] not in arms]
                    support = [
                        entities[j]
                        for h in held
                        for j in np.flatnonzero(window[h])
                        if entities[j] not in arms and j not in held
                    ]
                    votes[arm, k][support[0] if support else None] += 1
    subtasks = []
    for arm in arms:
        n = phases.counts[arm]
        for k in range(n - 1):
            target = votes[arm, k].most_common(1)[0][0] if votes[arm, k] else None
            subtasks.append(Subtask(arm, phase_signal(arm, k), target))
        subtasks.append(Subtask(arm, None, None))
    return tuple(subtasks)


def add_phase_signals(sources: list[SourceDemo], phases: PhaseTable) -> None:
    """Give each source demo the synthetic signals of its phase ends (0 before, 1 from the boundary on)."""
    for src in sources:
        if src.name not in phases.phases:
            continue
        for arm in phases.arms:
            bounds = phases.phases[src.name][arm].bounds
            for k in range(len(bounds) - 2):
                sig = np.zeros(src.length, dtype=np.int64)
                sig[bounds[k + 1] :] = 1
                src.signals[phase_signal(arm, k)] = sig
