"""Causal phases: each arm's episode split at its gripper's close/open events (debounced) or at the subtask
signals of datagen_info. Phase k of arm r is comparable across demos; demos whose phase structure differs
from the majority are reported and left out of the donor pool, never silently mixed."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..episodes import Episode, EpisodeSet

SOURCES = ("gripper", "signals")


@dataclass(frozen=True)
class ArmPhases:
    """One arm's phases in one episode: phase k covers steps [bounds[k], bounds[k + 1])."""

    bounds: tuple[int, ...]

    @property
    def count(self) -> int:
        return len(self.bounds) - 1

    def labels(self) -> np.ndarray:
        out = np.empty(self.bounds[-1], dtype=np.int64)
        for k in range(self.count):
            out[self.bounds[k] : self.bounds[k + 1]] = k
        return out

    def span(self, k: int) -> tuple[int, int]:
        return self.bounds[k], self.bounds[k + 1]


@dataclass
class PhaseTable:
    """Phases of every arm in every episode, and the episodes left out because their structure differs."""

    arms: tuple[str, ...]
    phases: dict[str, dict[str, ArmPhases]]  # episode name -> arm -> phases
    counts: dict[str, int]  # arm -> number of phases in the comparable demos
    excluded: dict[str, str] = field(default_factory=dict)  # episode name -> why

    @property
    def comparable(self) -> list[str]:
        return [name for name in self.phases if name not in self.excluded]

    def labels(self, episode: str) -> np.ndarray:
        """(T, n_arms) phase index of each arm at each step."""
        return np.stack([self.phases[episode][arm].labels() for arm in self.arms], axis=1)

    def report(self) -> str:
        lines = [
            f"phases per arm: {self.counts}; comparable demos: {len(self.comparable)}/{len(self.phases)}"
        ]
        lines += [f"  left out {name}: {why}" for name, why in self.excluded.items()]
        return "\n".join(lines)


def debounce(closed: np.ndarray, min_steps: int) -> np.ndarray:
    """A boolean signal with runs shorter than `min_steps` merged into the run before them, so gripper
    jitter does not make phases."""
    closed = np.asarray(closed, dtype=bool).copy()
    if min_steps <= 1 or len(closed) == 0:
        return closed
    t = 1
    while t < len(closed):
        if closed[t] != closed[t - 1]:
            end = t
            while end < len(closed) and closed[end] == closed[t]:
                end += 1
            if end - t < min_steps:
                closed[t:end] = closed[t - 1]
                continue
            t = end
        else:
            t += 1
    return closed


def gripper_phases(closed: np.ndarray, min_steps: int = 3) -> ArmPhases:
    """Phase boundaries at every change of the debounced gripper state."""
    state = debounce(closed, min_steps)
    changes = np.flatnonzero(state[1:] != state[:-1]) + 1
    return ArmPhases((0, *changes.tolist(), len(state)))


def signal_phases(signals: Sequence[np.ndarray], length: int) -> ArmPhases:
    """MimicGen's convention: a subtask ends at the first 0->1 transition of its signal; the last subtask
    ends with the episode."""
    bounds = [0]
    for sig in signals:
        on = np.flatnonzero(np.diff(np.asarray(sig, dtype=np.int64), prepend=0) > 0)
        later = on[on + 1 > bounds[-1]]
        if len(later) == 0:
            raise ValueError("a subtask signal never turns on after the previous subtask ended")
        bounds.append(int(later[0]) + 1)
    bounds.append(length)
    return ArmPhases(tuple(dict.fromkeys(bounds)))


def gripper_closed(episode: Episode, arm_index: int, dims_per_arm: int) -> np.ndarray:
    """Whether the arm's gripper is commanded closed at each step (datagen_info, else the action)."""
    dg = episode.datagen
    if dg is not None and dg.gripper_action is not None:
        g = np.asarray(dg.gripper_action)
        column = g[:, arm_index] if g.ndim == 2 and g.shape[1] > arm_index else g.reshape(len(g), -1)[:, 0]
    else:
        column = np.asarray(episode.actions)[:, (arm_index + 1) * dims_per_arm - 1]
    return column > 0.0


def segment(
    episodes: EpisodeSet,
    *,
    source: str = "gripper",
    min_steps: int = 3,
    signals: dict[str, Sequence[str]] | None = None,
) -> PhaseTable:
    """Phases of every episode. `source` 'gripper' splits at gripper events; 'signals' at the subtask
    signals named per arm in `signals` (in order)."""
    if source not in SOURCES:
        raise ValueError(f"phase source must be one of {SOURCES}, got {source!r}")
    arms = episodes.meta.arms
    dims = episodes.meta.action_space.dims_per_arm
    table: dict[str, dict[str, ArmPhases]] = {}
    for ep in episodes:
        per_arm = {}
        for i, arm in enumerate(arms):
            if source == "gripper":
                per_arm[arm] = gripper_phases(gripper_closed(ep, i, dims), min_steps)
            else:
                per_arm[arm] = _signal_phases_of(ep, arm, (signals or {}).get(arm, ()), episodes)
        table[ep.name] = per_arm
    counts, excluded = _majority_structure(table, arms)
    return PhaseTable(tuple(arms), table, counts, excluded)


def _signal_phases_of(ep: Episode, arm: str, names: Sequence[str], episodes: EpisodeSet) -> ArmPhases:
    if ep.datagen is None:
        raise ValueError(f"{episodes.path or 'episodes'}: demo {ep.name}: no datagen_info for signal phases")
    missing = [n for n in names if n not in ep.datagen.subtask_term_signals]
    if missing:
        raise KeyError(
            f"{episodes.path or 'episodes'}: demo {ep.name}: datagen_info/subtask_term_signals has no "
            f"{missing}; has {sorted(ep.datagen.subtask_term_signals)}"
        )
    try:
        return signal_phases([ep.datagen.subtask_term_signals[n] for n in names], len(ep))
    except ValueError as err:
        raise ValueError(f"demo {ep.name}, arm {arm}: {err}") from None


def _majority_structure(
    table: dict[str, dict[str, ArmPhases]], arms: Sequence[str]
) -> tuple[dict[str, int], dict[str, str]]:
    """The phase count per arm shared by most demos, and why each other demo is left out."""
    structure = {name: tuple(per_arm[a].count for a in arms) for name, per_arm in table.items()}
    if not structure:
        return dict.fromkeys(arms, 0), {}
    common, _ = Counter(structure.values()).most_common(1)[0]
    excluded = {
        name: "phases per arm "
        + ", ".join(f"{a}={n}" for a, n in zip(arms, s, strict=True))
        + " differ from the majority's "
        + ", ".join(f"{a}={n}" for a, n in zip(arms, common, strict=True))
        for name, s in structure.items()
        if s != common
    }
    return dict(zip(arms, common, strict=True)), excluded
