"""Causal graphs per phase per arm, as adjacency matrices over the stateful entities (arms and objects;
fixtures have no state to resample), declared by the user or inferred from the source demos in MuJoCo.

For several arms the joint graph at a step is `A = (A1 or A2) or (A1 or A2)^T` over the phases each arm
is in; its connected components are the partitions, and a partition that holds an arm is never resampled.

Inferred graphs are kept per demo as well as unioned: what one demo's arm touched (a tower bumped while
reaching past it) makes that demo's partition dependent, not every demo's. Unioned alone, the graphs grew
denser with every demo added (of 1,000 stack_three demos, one that brushed the finished pair took the pair's
resampling from all 1,000), so more data gave fewer counterfactuals.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..episodes import EpisodeMeta, EpisodeSet
from ..sim.scene import Scene
from .phases import PhaseTable

Partition = frozenset  # of entity names

# After a gripper event, the contacts it causes (a grasp closing, a release) show up within this many steps.
EVENT_LOOKAHEAD = 10


@dataclass
class CausalGraphs:
    entities: tuple[str, ...]  # stateful entities, arms first
    arms: tuple[str, ...]
    adjacency: dict[str, np.ndarray]  # arm -> (n_phases, E, E) bool; [k, i, j]: j depends on i in phase k
    origin: str = "declared"
    # Inferred graphs: each demo's own (arm -> adjacency, as above); `adjacency` is then their union. A demo
    # not listed (or declared graphs) uses `adjacency`.
    per_episode: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        E = len(self.entities)
        for arm in self.arms:
            a = self.adjacency[arm]
            if a.ndim != 3 or a.shape[1:] != (E, E):
                raise ValueError(f"adjacency of {arm!r} must have shape (phases, {E}, {E}), got {a.shape}")

    @property
    def phase_counts(self) -> dict[str, int]:
        return {arm: int(self.adjacency[arm].shape[0]) for arm in self.arms}

    def _of(self, episode: str | None) -> dict[str, np.ndarray]:
        return self.per_episode.get(episode, self.adjacency) if episode is not None else self.adjacency

    def joint(self, phases: Sequence[int], episode: str | None = None) -> np.ndarray:
        """The symmetric joint graph when arm i is in phase `phases[i]` (in one demo, if named)."""
        adjacency = self._of(episode)
        A = np.zeros((len(self.entities),) * 2, dtype=bool)
        for arm, k in zip(self.arms, phases, strict=True):
            A |= adjacency[arm][k]
        return A | A.T

    def partitions(self, phases: Sequence[int], episode: str | None = None) -> list[Partition]:
        return components(self.joint(phases, episode), self.entities)

    def resampleable(
        self, phase_tuples: Iterable[Sequence[int]], episode: str | None = None
    ) -> list[Partition]:
        """Partitions without an arm that are independent in every one of the given phase combinations
        (the components of the union of their joint graphs), e.g. for a window crossing a boundary; in one
        demo if named (its own graphs where inferred), else in the union over the demos."""
        A = np.zeros((len(self.entities),) * 2, dtype=bool)
        for phases in phase_tuples:
            A |= self.joint(phases, episode)
        arms = set(self.arms)
        return [p for p in components(A, self.entities) if not (p & arms)]

    def free_in(self, partition: Partition, phase_tuples: Iterable[Sequence[int]], episode: str) -> bool:
        """Whether `partition` is independent of every arm in `episode` over the phase combinations: made
        of whole resampleable partitions of that demo (a donor's objects that its own arm moved, or that
        rest on something outside the partition, are not taken from it)."""
        parts = [p for p in self.resampleable(phase_tuples, episode) if p & partition]
        return bool(parts) and all(p <= partition for p in parts) and frozenset().union(*parts) == partition

    def describe(self) -> str:
        """One line per arm and phase with its dependent groups, for a user to inspect and override."""
        lines = [f"causal graphs ({self.origin}) over {', '.join(self.entities)}"]
        n = len(self.per_episode)
        for arm in self.arms:
            for k in range(self.phase_counts[arm]):
                groups = []
                for p in self.arm_groups(arm, k):
                    names = []
                    for e in sorted(p):
                        # Where a member joins the arm's group in only some demos, say in how many.
                        share = self._share_in_arm_group(arm, k, e) if n and arm in p and e != arm else n
                        names.append(e if share == n else f"{e} ({share} of {n} demos)")
                    groups.append("{" + ", ".join(names) + "}")
                lines.append(f"  {arm} phase {k}: " + "  ".join(groups))
        return "\n".join(lines)

    def _share_in_arm_group(self, arm: str, k: int, entity: str) -> int:
        """In how many demos `entity` is in the arm's group in phase k."""
        i, j = self.entities.index(arm), self.entities.index(entity)
        count = 0
        for adjacency in self.per_episode.values():
            A = adjacency[arm][k]
            count += any(j in c and i in c for c in _index_components(A | A.T))
        return count

    def arm_groups(self, arm: str, k: int) -> list[Partition]:
        """Groups of dependent entities of one arm in one phase (the arm's own group always listed)."""
        A = self.adjacency[arm][k]
        return [p for p in components(A | A.T, self.entities) if len(p) > 1 or arm in p]

    def to_spec(self) -> dict[str, list[list[list[str]]]]:
        """The declared form (see `declared`) of these graphs, ready to edit and pass back."""
        return {
            arm: [[sorted(p) for p in self.arm_groups(arm, k)] for k in range(self.phase_counts[arm])]
            for arm in self.arms
        }

    @classmethod
    def declared(
        cls,
        spec: Mapping[str, Sequence[Sequence[Sequence[str]]] | Mapping[int, Sequence[Sequence[str]]]],
        entities: Sequence[str],
        arms: Sequence[str],
        phase_counts: Mapping[str, int],
    ) -> CausalGraphs:
        """Graphs from `{arm: [groups of phase 0, groups of phase 1, ...]}` (or `{arm: {phase: groups}}`),
        each group a list of entity names that depend on each other in that phase. Every phase of every arm
        must be given and must put the arm in a group; entities not named are independent."""
        entities, arms = tuple(entities), tuple(arms)
        index = {e: i for i, e in enumerate(entities)}
        if not isinstance(spec, Mapping):
            raise TypeError(f"causal spec must be a mapping arm -> phases, got {type(spec).__name__}")
        unknown_arms = sorted(set(spec) - set(arms), key=repr)
        if unknown_arms:
            raise ValueError(f"causal spec names unknown arms {unknown_arms}; arms are {list(arms)}")
        adjacency = {}
        for arm in arms:
            if arm not in spec:
                raise ValueError(f"causal spec has no phases for arm {arm!r}")
            per_phase = [
                _groups(groups, arm, k)
                for k, groups in enumerate(_phase_groups(spec[arm], arm, phase_counts[arm]))
            ]
            A = np.zeros((phase_counts[arm], len(entities), len(entities)), dtype=bool)
            for k, groups in enumerate(per_phase):
                named = {e for g in groups for e in g}
                bad = sorted(named - set(index))
                if bad:
                    raise ValueError(
                        f"causal spec, {arm} phase {k}: unknown entities {bad}; known: {list(entities)}"
                    )
                if not any(arm in g for g in groups):
                    raise ValueError(f"causal spec, {arm} phase {k}: no group holds the arm {arm!r}")
                for g in groups:
                    ids = [index[e] for e in g]
                    for i in ids:
                        A[k, i, ids] = True
            adjacency[arm] = A
        return cls(entities, arms, adjacency, origin="declared")


def _is_list(value) -> bool:
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes))


def _groups(value, arm: str, k: int) -> list[list[str]]:
    """One phase's groups, each a list of entity names (checked here, not deep inside later)."""
    if not _is_list(value) or not all(_is_list(g) and all(isinstance(e, str) for e in g) for g in value):
        raise TypeError(
            f"causal spec, {arm} phase {k}: expected a list of groups, each a list of entity names, "
            f"got {value!r}"
        )
    return [list(g) for g in value]


def _phase_groups(value, arm: str, count: int) -> list[Sequence[Sequence[str]]]:
    if not (isinstance(value, Mapping) or _is_list(value)):
        raise TypeError(
            f"causal spec, {arm}: expected a list of phases (or a mapping phase -> groups), got {value!r}"
        )
    if isinstance(value, Mapping):
        bad = sorted(
            (k for k in value if not (isinstance(k, int) and not isinstance(k, bool) and 0 <= k < count)),
            key=repr,
        )
        if bad:
            raise ValueError(f"causal spec, {arm}: unknown phases {bad}; the data has phases 0..{count - 1}")
        missing = [k for k in range(count) if k not in value]
        if missing:
            raise ValueError(f"causal spec, {arm}: phases {missing} are not given")
        return [value[k] for k in range(count)]
    value = list(value)
    if len(value) != count:
        raise ValueError(f"causal spec, {arm}: {len(value)} phases given, the data has {count}")
    return value


def components(A: np.ndarray, names: Sequence[str]) -> list[Partition]:
    """Connected components of a symmetric adjacency matrix, in order of their first member."""
    seen = np.zeros(len(names), dtype=bool)
    out = []
    for start in range(len(names)):
        if seen[start]:
            continue
        stack, members = [start], []
        seen[start] = True
        while stack:
            i = stack.pop()
            members.append(i)
            for j in np.flatnonzero(A[i] & ~seen):
                seen[j] = True
                stack.append(int(j))
        out.append(Partition(names[i] for i in members))
    return out


def _index_components(A: np.ndarray) -> list[set[int]]:
    return [set(c) for c in components(A, list(range(len(A))))]


def stateful_entities(meta: EpisodeMeta) -> tuple[str, ...]:
    arms = [e.name for e in meta.entities if e.kind == "arm"]
    objects = [e.name for e in meta.entities if e.kind == "object"]
    return tuple(arms + objects)


def infer_graphs(
    episodes: EpisodeSet,
    phases: PhaseTable,
    scene: Scene,
    *,
    contact_tol: float = 0.0,
) -> CausalGraphs:
    """Graphs from the source demos' contacts in MuJoCo: each comparable demo's own, and their union.

    In phase k of arm r, the arm depends on everything connected to it by contacts during the phase and
    at its closing event (what the gripper or the held object touches within `EVENT_LOOKAHEAD` steps after
    the gripper closes or opens: the phase's target), and objects resting on each other depend on each
    other. Objects moved by nothing
    the arm touches stay independent of it.
    """
    entities = stateful_entities(episodes.meta)
    arms = phases.arms
    index = {e: i for i, e in enumerate(entities)}
    scene_to_graph = np.array([index.get(e.name, -1) for e in scene.entities])
    E = len(entities)
    adjacency = {arm: np.zeros((phases.counts[arm], E, E), dtype=bool) for arm in arms}
    per_episode: dict[str, dict[str, np.ndarray]] = {}
    is_object = np.array([e not in arms for e in entities])
    for name in phases.comparable:
        ep = episodes[name]
        own = per_episode[name] = {arm: np.zeros_like(adjacency[arm]) for arm in arms}
        touching = _contact_graphs(ep.states, scene, scene_to_graph, E, contact_tol)  # (T, E, E)
        T = len(ep)
        for arm in arms:
            for k in range(phases.counts[arm]):
                s, e = phases.phases[name][arm].span(k)
                # Contacts of the previous event (fingers letting go) linger into a phase's first steps;
                # they belong to the previous phase, whose window reaches this far.
                if k > 0:
                    s = min(s + EVENT_LOOKAHEAD, e - 1)
                window = touching[s : min(e + EVENT_LOOKAHEAD, T)].any(axis=0)
                during = touching[s:e].any(axis=0)
                group = _arm_group(window, index[arm], [index[o] for o in arms if o != arm])
                A = own[arm][k]
                A[np.ix_(group, group)] = True
                # Objects in contact with each other during the phase move together if resampled.
                A |= during & is_object[:, None] & is_object[None, :]
            adjacency[arm] |= own[arm]
    return CausalGraphs(entities, arms, adjacency, origin="inferred", per_episode=per_episode)


def _arm_group(window: np.ndarray, arm: int, others: list[int]) -> list[int]:
    """The arm's contact component over a phase, not routed through other arms (an arm touching two
    things at different times does not make them depend on each other), plus any other arm that touches
    a member directly (a handover)."""
    W = window.copy()
    W[others, :] = False
    W[:, others] = False
    W[arm, arm] = True
    members = {arm}
    frontier = [arm]
    while frontier:
        i = frontier.pop()
        for j in np.flatnonzero(W[i]):
            if int(j) not in members:
                members.add(int(j))
                frontier.append(int(j))
    group = sorted(members)
    members |= {o for o in others if window[o, group].any()}
    return sorted(members)


def _contact_graphs(
    states: np.ndarray, scene: Scene, scene_to_graph: np.ndarray, E: int, tol: float
) -> np.ndarray:
    """(T, E, E) symmetric contact adjacency between stateful entities at each recorded state."""
    out = np.zeros((len(states), E, E), dtype=bool)
    for t, state in enumerate(states):
        scene.set_state(state)
        pairs = scene.contact_pairs()
        if len(pairs) == 0:
            continue
        e1 = scene_to_graph[np.where(pairs[:, 0] >= 0, pairs[:, 0], 0).astype(int)]
        e2 = scene_to_graph[np.where(pairs[:, 1] >= 0, pairs[:, 1], 0).astype(int)]
        valid = (
            (pairs[:, 0] >= 0)
            & (pairs[:, 1] >= 0)
            & (e1 >= 0)
            & (e2 >= 0)
            & (e1 != e2)
            & (pairs[:, 2] >= tol)
        )
        out[t, e1[valid], e2[valid]] = True
        out[t, e2[valid], e1[valid]] = True
    return out
