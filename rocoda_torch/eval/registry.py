"""Policies `rocoda train` can build from a config, by name."""

from __future__ import annotations

from .act import ACTPolicy

POLICIES = {"act": ACTPolicy}

__all__ = ["POLICIES"]
