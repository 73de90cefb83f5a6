"""`"object_offsets": true` in a policy's config: which (end effector, object) position pairs the policy's
offset token holds, and that token's normalisation statistics, both read from the training Dataset."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .act import OBJECT_KEY, OFFSETS_KEY, object_offsets
from .errors import ConfigError


def resolve_object_offsets(dataset, where: str) -> list[list[Any]]:
    """[[`<arm>_eef_pos`, column of an object's position in `object`], ...] for every arm and object.

    The columns follow the simulator's layout of the `object` key (`object_obs_of`); that the dataset's
    recorded key has this layout is checked on its first step, since files recorded by another framework
    (robosuite's `object` concatenates its own observables) hold other values there."""
    keys = set(dataset.obs_keys)
    arms = list(dataset.meta.action_space.arms)
    needed = [OBJECT_KEY] + [f"{arm}_eef_pos" for arm in arms]
    if missing := [k for k in needed if k not in keys]:
        raise ConfigError(
            f"{where}: policy option object_offsets needs the obs keys {missing} "
            f"(the dataset serves {sorted(keys)})"
        )
    env = dataset._scene_env()
    first = dataset.episodes[0]
    recorded = np.asarray(first.obs[OBJECT_KEY][:1], dtype=np.float64)
    ours = env.object_obs_of(np.asarray(first.states[:1]))
    if recorded.shape != ours.shape or not np.allclose(recorded, ours, atol=1e-5):
        raise ConfigError(
            f"{where}: policy option object_offsets: demo {first.name!r} of {dataset.where}: its "
            f"{OBJECT_KEY!r} observation is not the simulator's layout of object poses (position, "
            f"quaternion, inner joints per object; {ours.shape[-1]} values, the file has "
            f"{recorded.shape[-1]}), so the objects' positions in it are unknown"
        )
    columns = env.object_position_columns()
    return [[f"{arm}_eef_pos", columns[name]] for arm in arms for name in env.objects]


def offset_stats(episodes, pairs: list[list[Any]]) -> dict[str, dict[str, torch.Tensor]]:
    """Mean, std, min and max of the offsets over every step of `episodes` (as `compute_stats`)."""
    keys = {OBJECT_KEY} | {k for k, _ in pairs}
    x = np.concatenate(
        [object_offsets({k: np.asarray(e.obs[k], np.float64) for k in keys}, pairs) for e in episodes]
    )
    stats = {s: getattr(x, s)(axis=0) for s in ("mean", "std", "min", "max")}
    return {OFFSETS_KEY: {s: torch.as_tensor(v, dtype=torch.float32) for s, v in stats.items()}}
