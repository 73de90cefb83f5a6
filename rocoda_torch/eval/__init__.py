"""Policies on augmented data: the policy interface, a compact ACT, training, closed-loop rollouts.

Names are imported on first use, so that `rocoda_torch.eval.errors` (which the command line catches)
costs nothing to import."""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "ACTPolicy": "act",
    "TrainConfig": "config",
    "load_config": "config",
    "TemporalEnsembler": "ensemble",
    "Normalizer": "policy",
    "Policy": "policy",
    "POLICIES": "registry",
    "VARIANTS": "rollout",
    "RolloutResults": "rollout",
    "run_rollouts": "rollout",
    "train": "train",
    "evaluate": "evaluate",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
