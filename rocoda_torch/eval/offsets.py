"""`"object_offsets": true` and `"object_frames": true` in a policy's config: which (point, object) pairs
the policy's derived tokens hold, and those tokens' normalisation statistics, both read from the training
Dataset."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .act import DERIVED, FRAMES_KEY, OBJECT_KEY, OFFSETS_KEY
from .errors import ConfigError


def _object_columns(dataset, where: str, option: str) -> tuple[list[str], dict[str, int]]:
    """(arms, object -> where its pose starts in the `object` key), after checking that the dataset has
    the keys and that its `object` key has the simulator's layout (`object_obs_of`) on its first step:
    files recorded by another framework (robosuite's `object` concatenates its own observables) hold
    other values there."""
    keys = set(dataset.obs_keys)
    arms = list(dataset.meta.action_space.arms)
    needed = [OBJECT_KEY] + [f"{arm}_eef_pos" for arm in arms]
    if missing := [k for k in needed if k not in keys]:
        raise ConfigError(
            f"{where}: policy option {option} needs the obs keys {missing} "
            f"(the dataset serves {sorted(keys)})"
        )
    env = dataset._scene_env()
    first = dataset.episodes[0]
    recorded = np.asarray(first.obs[OBJECT_KEY][:1], dtype=np.float64)
    ours = env.object_obs_of(np.asarray(first.states[:1]))
    if recorded.shape != ours.shape or not np.allclose(recorded, ours, atol=1e-5):
        raise ConfigError(
            f"{where}: policy option {option}: demo {first.name!r} of {dataset.where}: its "
            f"{OBJECT_KEY!r} observation is not the simulator's layout of object poses (position, "
            f"quaternion, inner joints per object; {ours.shape[-1]} values, the file has "
            f"{recorded.shape[-1]}), so the objects' positions in it are unknown"
        )
    columns = env.object_position_columns()
    return arms, {name: columns[name] for name in env.objects}


def resolve_object_offsets(dataset, where: str) -> list[list[Any]]:
    """[[`<arm>_eef_pos`, column of an object's position in `object`], ...] for every arm and object."""
    arms, columns = _object_columns(dataset, where, OFFSETS_KEY)
    return [[f"{arm}_eef_pos", c] for arm in arms for c in columns.values()]


def resolve_object_frames(dataset, where: str) -> list[list[Any]]:
    """[[point, column of the frame object's pose in `object`], ...]: for every object's frame, every arm's
    end effector (its position key) and every other object (its position's column)."""
    arms, columns = _object_columns(dataset, where, FRAMES_KEY)
    out = []
    for name, frame in columns.items():
        out += [[f"{arm}_eef_pos", frame] for arm in arms]
        out += [[c, frame] for other, c in columns.items() if other != name]
    return out


RESOLVE = {OFFSETS_KEY: resolve_object_offsets, FRAMES_KEY: resolve_object_frames}


def derived_stats(episodes, name: str, pairs: list[list[Any]]) -> dict[str, dict[str, torch.Tensor]]:
    """Mean, std, min and max of the derived token `name` over every step of `episodes` (as
    `compute_stats`)."""
    keys = {OBJECT_KEY} | {p for p, _ in pairs if isinstance(p, str)}
    fn = DERIVED[name]
    x = np.concatenate(
        [fn({k: np.asarray(e.obs[k], np.float64) for k in keys}, [tuple(p) for p in pairs]) for e in episodes]
    )
    stats = {s: getattr(x, s)(axis=0) for s in ("mean", "std", "min", "max")}
    return {name: {s: torch.as_tensor(v, dtype=torch.float32) for s, v in stats.items()}}
