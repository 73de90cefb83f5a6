"""The policy interface the training and rollout harness drives, and the normalisation every policy shares.

A policy reads the Dataset's canonical batch (`layout="canonical"`, collated):

- ``batch["images"][camera]``: (B, T_obs, 3, H, W) float in [0, 1] (absent for low-dim policies);
- ``batch["obs"][key]``: (B, T_obs, D) float;
- ``batch["actions"]``: (B, chunk, A) and ``batch["action_is_pad"]``: (B, chunk) bool.

`compute_loss(batch)` returns the loss to minimise and a dict of floats to log; `predict_chunk(obs)` takes
the same ``images`` / ``obs`` of a batch of current observations and returns (B, chunk, A) actions in the
dataset's own units (the harness executes them, with temporal ensembling or open loop). Any BC model that
implements these two methods and `config()` runs through `rocoda train` / `rocoda eval`; register its
class in `POLICIES` (`eval/registry.py`) to build it from a config.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

# Below this the statistic is treated as a constant: a key that never varies in the data (a parked
# distractor's pose) must not blow up to large values when it varies a little at rollout time.
MIN_STD = 1e-2


def is_quaternion_key(key: str, dim: int) -> bool:
    return dim == 4 and key.endswith("_quat")


class Normalizer(nn.Module):
    """Mean/std normalisation of actions and low-dim observation keys from a Dataset's `stats`; its
    buffers are saved in the policy's checkpoint, so a rollout needs no dataset.

    Quaternion keys (`*_quat`, 4 values) are not scaled but given a consistent sign: q and -q are one
    rotation, and robosuite-style observations flip between them (a gripper pointing down sits where the
    real part is near zero, so its quaternion's x jumps between +1 and -1 from one step to the next). Each
    is turned so that the component largest in the data (by `stats` min/max) is positive."""

    def __init__(self, keys: Sequence[str], dims: Mapping[str, int]) -> None:
        super().__init__()
        self.keys = tuple(keys)
        self.quat_keys = tuple(k for k in self.keys if is_quaternion_key(k, dims[k]))
        for k in (*self.keys, "actions"):
            self.register_buffer(_buf(k, "mean"), torch.zeros(dims[k]))
            self.register_buffer(_buf(k, "std"), torch.ones(dims[k]))
        for k in self.quat_keys:
            self.register_buffer(_buf(k, "sign_ref"), torch.zeros((), dtype=torch.int64))

    def fit(self, stats: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        for k in (*self.keys, "actions"):
            if k not in stats:
                raise KeyError(f"the dataset's stats have no {k!r} (they have {sorted(stats)})")
            mean = torch.as_tensor(stats[k]["mean"], dtype=torch.float32).flatten()
            std = torch.as_tensor(stats[k]["std"], dtype=torch.float32).flatten()
            if mean.numel() != getattr(self, _buf(k, "mean")).numel():
                raise ValueError(
                    f"stats of {k!r} have {mean.numel()} values, the policy was built for "
                    f"{getattr(self, _buf(k, 'mean')).numel()}"
                )
            if k in self.quat_keys:  # unit quaternions are already of unit scale
                reach = torch.maximum(
                    torch.as_tensor(stats[k]["min"]).abs().flatten(),
                    torch.as_tensor(stats[k]["max"]).abs().flatten(),
                )
                getattr(self, _buf(k, "sign_ref")).fill_(int(torch.argmax(reach)))
                continue
            getattr(self, _buf(k, "mean")).copy_(mean)
            getattr(self, _buf(k, "std")).copy_(std.clamp_min(MIN_STD))

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        if key in self.quat_keys:
            ref = x[..., getattr(self, _buf(key, "sign_ref"))]
            return torch.where(ref.unsqueeze(-1) < 0, -x, x)
        return (x - getattr(self, _buf(key, "mean"))) / getattr(self, _buf(key, "std"))

    def denormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, _buf(key, "std")) + getattr(self, _buf(key, "mean"))


def _buf(key: str, what: str) -> str:
    # Buffer names may not contain dots; observation keys do not, but layouts' names might.
    return f"{what}__{key.replace('.', '_')}"


class Policy(nn.Module, ABC):
    """A behaviour-cloning policy over the canonical batch (see the module docstring)."""

    name: str = ""

    def __init__(self, *, obs_keys: Sequence[str], cameras: Sequence[str], chunk: int, obs_horizon: int = 1):
        super().__init__()
        self.obs_keys = tuple(obs_keys)
        self.cameras = tuple(cameras)
        self.chunk = int(chunk)
        self.obs_horizon = int(obs_horizon)

    @abstractmethod
    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of a collated canonical batch and the values to log."""

    @abstractmethod
    def predict_chunk(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """(B, chunk, A) actions in dataset units for the observations ``{"images": ..., "obs": ...}``."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """The constructor arguments, JSON-able: a checkpoint rebuilds the policy from them."""

    def fit_stats(self, stats: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Take normalisation statistics from a Dataset (`dataset.stats`); a no-op for policies without."""
        normalizer = getattr(self, "normalizer", None)
        if isinstance(normalizer, Normalizer):
            normalizer.fit(stats)


__all__ = ["MIN_STD", "Normalizer", "Policy"]
