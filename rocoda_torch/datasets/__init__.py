"""The drop-in Dataset: cached validated episodes, windows, worker rendering, layouts for BC frameworks."""

from .dataset import AugmentedDemoDataset, compute_stats
from .layouts import LAYOUTS, make_layout
from .sampling import RankSampler

__all__ = ["LAYOUTS", "AugmentedDemoDataset", "RankSampler", "compute_stats", "make_layout"]
