"""The policy harness's user errors (kept free of heavy imports: the command line catches them)."""

from __future__ import annotations


class ConfigError(ValueError):
    """A training configuration that cannot be run; the message names the file and the key."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or used; the message names the file."""


__all__ = ["CheckpointError", "ConfigError"]
