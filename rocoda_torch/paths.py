"""Where rocoda keeps what it makes for itself (caches, shards, run folders)."""

from __future__ import annotations

import os
from pathlib import Path


def default_cache_root() -> Path:
    """`$ROCODA_CACHE`, else `~/.cache/rocoda_torch`."""
    return Path(os.environ.get("ROCODA_CACHE", Path.home() / ".cache" / "rocoda_torch"))
