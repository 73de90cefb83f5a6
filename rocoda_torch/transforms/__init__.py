"""Augmentations as transforms: episode-stage (simulator-validated, cached) and sample-stage."""

from .causal_resample import CausalResample
from .compose import Compose

__all__ = ["CausalResample", "Compose"]
