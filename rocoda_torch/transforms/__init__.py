"""Augmentations as transforms: episode-stage (simulator-validated, cached), online and sample-stage."""

from .batched import (
    BatchedAugment,
    BatchedChannelPermutation,
    BatchedColorJitter,
    BatchedGaussianBlur,
    BatchedProprioNoise,
    BatchedResizeCrop,
    to_batched,
)
from .causal_resample import CausalResample
from .compose import Compose
from .sample import ChannelPermutation, ColorJitter, GaussianBlur, ProprioNoise, ResizeCrop
from .se3_retarget import SE3Retarget

__all__ = [
    "BatchedAugment",
    "BatchedChannelPermutation",
    "BatchedColorJitter",
    "BatchedGaussianBlur",
    "BatchedProprioNoise",
    "BatchedResizeCrop",
    "CausalResample",
    "ChannelPermutation",
    "ColorJitter",
    "Compose",
    "GaussianBlur",
    "ProprioNoise",
    "ResizeCrop",
    "SE3Retarget",
    "to_batched",
]
