"""Shared by the benchmark scripts that read `paper_tables.py` run folders: names and paths for reports."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def run_label(checkpoint: str) -> str:
    """`<row>/seed<S>-<digest>`: the run folder a checkpoint (`<run>/checkpoints/step_*.pt`) is in."""
    run = Path(checkpoint).resolve().parent.parent
    return f"{run.parent.name}/{run.name}"


def shown(path: str) -> str:
    """`path` with the home folder as `~`, so that a report names no user."""
    home = str(Path.home())
    full = str(Path(path).resolve())
    return "~" + full[len(home) :] if full.startswith(home + os.sep) else full


def median(values: list[float], scale: float, digits: int = 1) -> str:
    """The median of `values` times `scale`, as text; '-' for none."""
    return f"{np.median(values) * scale:.{digits}f}" if values else "-"
