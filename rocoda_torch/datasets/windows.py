"""Training windows over episodes: a frame stack of `obs_horizon` steps ending at t and an action chunk of
`action_horizon` steps starting at t, padded at the episode's edges by repeating the edge step, with masks
that say which entries are padding (as LeRobot's `*_is_pad` and ACT's `is_pad`).

An episode may be cut into coherent segments (a counterfactual's objects follow one recorded motion within
each): a window is then cut and padded at its segment's edges exactly as at the episode's, so no frame
stack or action chunk spans a cut."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Window:
    episode: int
    t: int
    obs_frames: np.ndarray  # (obs_horizon,) step indices, clamped into the episode
    obs_is_pad: np.ndarray  # (obs_horizon,) bool
    action_steps: np.ndarray  # (action_horizon,) step indices, clamped
    action_is_pad: np.ndarray  # (action_horizon,) bool


class WindowIndex:
    """Sample i -> (episode, t) for every step of every episode, in order."""

    def __init__(
        self,
        lengths: list[int],
        obs_horizon: int = 1,
        action_horizon: int = 1,
        segments: list[np.ndarray | None] | None = None,
        reach: list[np.ndarray | None] | None = None,
    ) -> None:
        """`segments[e]`: (T_e,) segment ids of episode e (a window never spans a change), or None.
        `reach[e]`: (T_e,) the last step each step's action chunk may hold, where it differs from the
        segment's end (a counterfactual drawn with a lead: its actions stay valid past a cut that only
        its frames must respect), or None."""
        if obs_horizon < 1 or action_horizon < 1:
            raise ValueError(
                f"obs_horizon and action_horizon must be >= 1, got {obs_horizon}, {action_horizon}"
            )
        if not lengths or min(lengths) < 1:
            raise ValueError("every episode needs at least one step")
        self.lengths = list(lengths)
        self.obs_horizon, self.action_horizon = obs_horizon, action_horizon
        self.starts = np.concatenate(([0], np.cumsum(self.lengths)))
        # Offsets of a window's steps from t; windows are these plus t, clamped (ufuncs, not np.clip,
        # whose wrapper costs more than the arithmetic on a handful of steps).
        self._obs_offsets = np.arange(1 - obs_horizon, 1)
        self._action_offsets = np.arange(action_horizon)
        # First and last step of the segment of every step, over all episodes (the episode's own when it
        # has no segments).
        first, last = [], []
        for e, n in enumerate(self.lengths):
            ids = None if segments is None else segments[e]
            if ids is None:
                first.append(np.zeros(n, dtype=np.int64))
                last.append(np.full(n, n - 1, dtype=np.int64))
                continue
            ids = np.asarray(ids).reshape(-1)
            if len(ids) != n:
                raise ValueError(f"episode {e}: {len(ids)} segment ids for {n} steps")
            cuts = np.flatnonzero(ids[1:] != ids[:-1]) + 1
            starts = np.concatenate(([0], cuts))
            ends = np.concatenate((cuts, [n])) - 1
            which = np.searchsorted(starts, np.arange(n), side="right") - 1
            first.append(starts[which])
            last.append(ends[which])
        for e, n in enumerate(self.lengths):
            r = None if reach is None else reach[e]
            if r is None:
                continue
            r = np.asarray(r, dtype=np.int64).reshape(-1)
            if len(r) != n or np.any(r < np.arange(n)) or np.any(r > n - 1):
                raise ValueError(f"episode {e}: action reach must hold {n} steps in [t, {n - 1}]")
            last[e] = r
        self._first = np.concatenate(first)
        self._last = np.concatenate(last)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"sample index {i} out of range for {len(self)} samples")
        e = int(np.searchsorted(self.starts, i, side="right") - 1)
        return e, int(i - self.starts[e])

    def window(self, i: int) -> Window:
        e, t = self.locate(i)
        first, last = int(self._first[i]), int(self._last[i])
        raw_obs = self._obs_offsets + t
        raw_act = self._action_offsets + t
        return Window(
            episode=e,
            t=t,
            obs_frames=np.maximum(raw_obs, first),
            obs_is_pad=raw_obs < first,
            action_steps=np.minimum(raw_act, last),
            action_is_pad=raw_act > last,
        )
