"""The torch device a run trains or rolls out on, checked before any work starts.

A GPU that is not there would otherwise surface as torch's own error after the dataset has been built,
which on a large pipeline is minutes later."""

from __future__ import annotations

import torch

from .errors import ConfigError


def parse_device(name: object, where: str) -> torch.device:
    """`name` as a torch device (no availability check: a config written for a GPU reads anywhere)."""
    if not isinstance(name, str):
        raise ConfigError(f"{where}: a device is a string such as 'cpu' or 'cuda:0', got {name!r}")
    try:
        return torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"{where}: {name!r} is not a torch device ({exc})") from None


def resolve_device(name: object, where: str) -> torch.device:
    """`name` as a torch device that this process can use, else a ConfigError that says why."""
    device = parse_device(name, where)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            built = torch.version.cuda
            why = (
                f"this torch ({torch.__version__}) was built without CUDA"
                if built is None
                else f"this torch (CUDA {built}) finds no usable GPU"
            )
            raise ConfigError(f"{where}: device {name!r} cannot be used: {why}; use 'cpu'")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ConfigError(
                f"{where}: device {name!r} cannot be used: this machine has {count} CUDA device(s), "
                f"numbered from 0"
            )
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ConfigError(
                f"{where}: device {name!r} cannot be used: MPS is not available here; use 'cpu'"
            )
    elif device.type != "cpu":
        try:
            torch.empty(0, device=device)
        except (RuntimeError, AssertionError) as exc:
            raise ConfigError(f"{where}: device {name!r} cannot be used ({exc})") from None
    return device


__all__ = ["parse_device", "resolve_device"]
