"""A JSON-serialisable overview of a robomimic / MimicGen file, for `rocoda inspect`."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from ..episodes import EpisodeSet
from .robomimic import flatten_episode, read_robomimic
from .validate import open_hdf5

MAX_KEY_NOTES = 5  # demos listed when key sets differ; the rest are only counted


def summarize(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Validate the file at `path` (raising DatasetError) and describe it; images are never read."""
    path = os.fspath(path)
    episodes = read_robomimic(path, validate=True)
    with open_hdf5(path) as f:
        meta_source = "rocoda_meta" if "rocoda_meta" in f["data"].attrs else "inferred"
    lengths = [len(e) for e in episodes]
    meta = episodes.meta
    with_datagen = sum(e.datagen is not None for e in episodes)
    return {
        "file": os.path.abspath(path),
        "n_demos": len(episodes),
        "total_samples": episodes.total_samples,
        "lengths": {"min": min(lengths), "mean": float(np.mean(lengths)), "max": max(lengths)},
        "keys": _key_table(episodes),
        "key_differences": _key_differences(episodes),
        "env_name": meta.env_name or str(meta.env_args.get("env_name", "")),
        "task": meta.task,
        "meta_source": meta_source,
        "arms": list(meta.arms),
        "action_space": {
            **dataclasses.asdict(meta.action_space),
            "arms": list(meta.arms),
            "dim": meta.action_space.dim,
        },
        "cameras": list(meta.cameras),
        "entities": [{"name": e.name, "kind": e.kind} for e in meta.entities],
        "filter_keys": {k: len(v) for k, v in sorted(episodes.filter_keys.items())},
        "datagen_info": {"present": with_datagen == len(episodes), "demos": with_datagen},
    }


def _key_table(episodes: EpisodeSet) -> dict[str, dict[str, Any]]:
    """Per-step shape (without T) and dtype of every dataset of the first demo."""
    flat = flatten_episode(episodes[0])
    return {
        rel: {"shape": list(value.shape[1:]), "dtype": str(value.dtype)}
        for rel, value in sorted(flat.items())
    }


def _key_differences(episodes: EpisodeSet) -> dict[str, Any]:
    """Demos whose dataset keys differ from the first demo's (empty 'demos' when all agree)."""
    reference = set(flatten_episode(episodes[0]))
    notes = []
    for episode in episodes[1:]:
        keys = set(flatten_episode(episode))
        if keys != reference:
            notes.append(
                {"demo": episode.name, "missing": sorted(reference - keys), "extra": sorted(keys - reference)}
            )
    return {"count": len(notes), "demos": notes[:MAX_KEY_NOTES]}
