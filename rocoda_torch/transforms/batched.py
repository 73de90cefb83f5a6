"""Batched sample-stage augmentation with kornia, after collation (on the CPU or the GPU).

A collated batch holds ``"images"``: camera -> ``(B, T_obs, 3, H, W)`` float in [0, 1] and ``"obs"``:
key -> ``(B, T_obs, D)``. Each transform draws PER-SAMPLE parameters (``B`` sets, unlike a torchvision v2
transform, which draws one set for a whole batch tensor), shares each sample's set across its ``T_obs``
frames, and applies them with kornia's functional ops on the flattened ``(B * T_obs, 3, H, W)`` images
with every parameter repeated ``T_obs`` times.

Randomness comes from a ``torch.Generator`` (``generator=`` or ``batch["generator"]``), never from the
global RNG: the parameters are drawn here with the same ``draw_*`` helpers as the per-sample transforms
and handed to kornia's functional ops, so kornia's own (global-RNG) samplers are never used.

Like the per-sample transforms, each exposes ``sample_params(batch, generator)``, ``apply(batch,
params)`` and ``last_params``; ``forward(..., return_params=True)`` returns ``(batch, params)``.
These run in the training loop, not in the Dataset: their ``stage`` is ``"batch"``, which ``Compose``
rejects, so a batched transform cannot end up applied to single items by mistake.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from kornia.enhance import (
    adjust_brightness_accumulative,
    adjust_contrast_with_mean_subtraction,
    adjust_hue,
    adjust_saturation_with_gray_subtraction,
)
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import crop_and_resize
from torch import nn

from . import sample as S

__all__ = [
    "BatchedAugment",
    "BatchedChannelPermutation",
    "BatchedColorJitter",
    "BatchedGaussianBlur",
    "BatchedProprioNoise",
    "BatchedResizeCrop",
    "BatchedTransform",
    "to_batched",
]


def batch_generator(batch: Mapping[str, Any], generator: torch.Generator | None) -> torch.Generator:
    generator = batch.get(S.GENERATOR_KEY) if generator is None else generator
    if generator is None:
        raise ValueError(
            "batched transforms need a 'generator' (a torch.Generator): pass generator=... or put one in "
            "batch['generator']"
        )
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    return generator


class BatchedTransform(nn.Module):
    """Base: ``forward(batch, generator=None, return_params=False)`` = ``apply(batch, sample_params(..))``."""

    stage = "batch"

    def __init__(self) -> None:
        super().__init__()
        self.last_params: dict[str, Any] | None = None

    def extra_repr(self) -> str:
        simple = (bool, int, float, str, tuple, dict, type(None))
        return ", ".join(
            f"{k}={v!r}"
            for k, v in vars(self).items()
            if not k.startswith("_") and isinstance(v, simple) and k not in ("training", "last_params")
        )

    def forward(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None, return_params: bool = False
    ) -> Any:
        params = self.sample_params(batch, batch_generator(batch, generator))
        out = self.apply(batch, params)
        self.last_params = params
        return (out, params) if return_params else out

    def sample_params(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, Any]:
        raise NotImplementedError

    def apply(self, batch: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        raise NotImplementedError


class BatchedCameraTransform(BatchedTransform):
    """Per-camera, per-sample parameters (``(B, ...)`` tensors), shared across each sample's frames.

    ``share_across_cameras`` reuses one draw for every camera; ``same_on_batch`` draws one set for the
    whole batch (kornia's flag of that name).
    """

    def __init__(
        self,
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        same_on_batch: bool = False,
    ) -> None:
        super().__init__()
        self.cameras = (cameras,) if isinstance(cameras, str) else None if cameras is None else tuple(cameras)
        self.share_across_cameras = bool(share_across_cameras)
        self.same_on_batch = bool(same_on_batch)

    def draw(self, n: int, images: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        """``n`` parameter sets for a ``(B, T, C, H, W)`` camera batch, as ``(n, ...)`` tensors."""
        raise NotImplementedError

    def apply_flat(self, frames: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        """Apply to ``(B * T, C, H, W)`` frames; ``params`` already repeated per frame and on their device."""
        raise NotImplementedError

    def sample_params(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, Any]:
        images = _batch_images(batch)
        names = _selected(self.cameras, images)
        shared = None
        cameras = {}
        for name in names:
            if shared is None or not self.share_across_cameras:
                batch_size = images[name].shape[0]
                drawn = self.draw(1 if self.same_on_batch else batch_size, images[name], generator)
                shared = _expand_batch(drawn, batch_size) if self.same_on_batch else drawn
            cameras[name] = shared
        return {"cameras": cameras}

    def apply(self, batch: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        images = dict(_batch_images(batch))
        for name, camera_params in params["cameras"].items():
            x = images[name]
            b, t = x.shape[:2]
            per_frame = _repeat_frames(camera_params, t, x.device)
            out = self.apply_flat(x.reshape(b * t, *x.shape[2:]), per_frame)
            images[name] = S._new_tensor(out.reshape(b, t, *out.shape[1:]), x)
        return {**batch, "images": images}


def _batch_images(batch: Mapping[str, Any]) -> Mapping[str, torch.Tensor]:
    images = batch.get("images")
    if not isinstance(images, Mapping):
        raise KeyError("batched image transforms need batch['images'], a dict camera -> (B, T, C, H, W)")
    for name, x in images.items():
        if x.dim() != 5:
            raise ValueError(f"batch['images'][{name!r}] must be (B, T_obs, C, H, W), got {tuple(x.shape)}")
    return images


def _selected(cameras: tuple[str, ...] | None, images: Mapping[str, Any]) -> list[str]:
    if cameras is None:
        return sorted(images)
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(f"cameras {missing} not in batch['images'] {sorted(images)}")
    return list(cameras)


def _expand_batch(params: dict[str, Any], batch_size: int) -> dict[str, Any]:
    return {k: v.expand(batch_size, *v.shape[1:]) if torch.is_tensor(v) else v for k, v in params.items()}


def _repeat_frames(params: Mapping[str, Any], frames: int, device: torch.device) -> dict[str, Any]:
    # Sample b's parameters serve its frames b*T .. b*T + T - 1 of the flattened batch.
    return {
        k: v.to(device).repeat_interleave(frames, dim=0) if torch.is_tensor(v) else v
        for k, v in params.items()
    }


class BatchedResizeCrop(BatchedCameraTransform):
    """Per-sample random resized crop (``kornia.geometry.transform.crop_and_resize``); see ResizeCrop.

    Params per camera: int64 ``top, left, height, width`` ``(B,)`` and the output ``size``.
    """

    def __init__(
        self,
        size: int | Sequence[int] | None = None,
        scale: Sequence[float] = (0.85, 1.0),
        ratio: Sequence[float] = (1.0, 1.0),
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        same_on_batch: bool = False,
    ) -> None:
        super().__init__(cameras, share_across_cameras, same_on_batch)
        spec = S.ResizeCrop(size, scale, ratio)  # reuses its argument checks
        self.size, self.scale, self.ratio = spec.size, spec.scale, spec.ratio

    def draw(self, n: int, images: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        in_hw = (int(images.shape[-2]), int(images.shape[-1]))
        out_hw = self.size or in_hw
        return {**S.draw_crop_boxes(n, in_hw, out_hw, self.scale, self.ratio, generator), "size": out_hw}

    def apply_flat(self, frames: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        x1 = params["left"].to(frames.device, frames.dtype)
        y1 = params["top"].to(frames.device, frames.dtype)
        # kornia's box corners are inclusive pixel positions.
        x2 = x1 + params["width"].to(frames.device, frames.dtype) - 1
        y2 = y1 + params["height"].to(frames.device, frames.dtype) - 1
        boxes = torch.stack(
            [
                torch.stack([x1, y1], -1),
                torch.stack([x2, y1], -1),
                torch.stack([x2, y2], -1),
                torch.stack([x1, y2], -1),
            ],
            dim=1,
        )
        return crop_and_resize(frames, boxes, tuple(params["size"]))


def _brightness(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    return adjust_brightness_accumulative(x, f)


def _hue(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    # Our hue is a fraction of a turn (torchvision's); kornia takes radians.
    return adjust_hue(x, f * (2 * math.pi))


_JITTER_OPS = (
    _brightness,
    adjust_contrast_with_mean_subtraction,
    adjust_saturation_with_gray_subtraction,
    _hue,
)


class BatchedColorJitter(BatchedCameraTransform):
    """Per-sample colour jitter with torchvision's formulas (kornia.enhance), each sample in its own
    random order; see ColorJitter. ``enabled=False`` (or ``for_task``) leaves images bit-identical.

    Params per camera: float ``(B,)`` factors (None for a neutral component) and ``order`` ``(B, 4)``.
    """

    def __init__(
        self,
        brightness: float | Sequence[float] = 0.3,
        contrast: float | Sequence[float] = 0.3,
        saturation: float | Sequence[float] = 0.3,
        hue: float | Sequence[float] = 0.05,
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        same_on_batch: bool = False,
        enabled: bool = True,
    ) -> None:
        super().__init__(cameras, share_across_cameras, same_on_batch)
        spec = S.ColorJitter(brightness, contrast, saturation, hue, enabled=enabled)
        self.brightness, self.contrast, self.saturation, self.hue = (
            spec.brightness,
            spec.contrast,
            spec.saturation,
            spec.hue,
        )
        self.enabled = spec.enabled

    @classmethod
    def for_task(cls, task_or_colour_is_causal: Any, **kwargs: Any) -> BatchedColorJitter:
        """Disabled when colour is causal; accepts what ``ColorJitter.for_task`` accepts."""
        enabled = kwargs.pop("enabled", True) and S.ColorJitter.for_task(task_or_colour_is_causal).enabled
        return cls(enabled=enabled, **kwargs)

    def sample_params(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, Any]:
        return super().sample_params(batch, generator) if self.enabled else {"cameras": {}}

    def draw(self, n: int, images: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        ranges = {name: getattr(self, name) for name in S.JITTER_COMPONENTS}
        return S.draw_jitter(n, ranges, generator)

    def apply_flat(self, frames: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        out = frames.clone()
        order = params["order"]
        for step in range(order.shape[1]):
            # At each step, every frame gets the op its sample's order names here: one op call per subset.
            for index, name in enumerate(S.JITTER_COMPONENTS):
                if params[name] is None:
                    continue
                rows = (order[:, step] == index).nonzero().squeeze(1)
                if rows.numel():
                    factor = params[name][rows].to(frames.dtype)
                    out.index_copy_(0, rows, _JITTER_OPS[index](out[rows], factor))
        return out


class BatchedGaussianBlur(BatchedCameraTransform):
    """Per-sample Gaussian blur (``kornia.filters.gaussian_blur2d``); see GaussianBlur.

    Params per camera: ``sigma`` ``(B,)``.
    """

    def __init__(
        self,
        kernel_size: int | Sequence[int] = 5,
        sigma: float | Sequence[float] = (0.1, 2.0),
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        same_on_batch: bool = False,
    ) -> None:
        super().__init__(cameras, share_across_cameras, same_on_batch)
        spec = S.GaussianBlur(kernel_size, sigma)
        self.kernel_size, self.sigma = spec.kernel_size, spec.sigma

    def draw(self, n: int, images: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        return {"sigma": S.draw_sigmas(n, self.sigma, generator)}

    def apply_flat(self, frames: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        sigma = params["sigma"].to(frames.dtype)[:, None].expand(-1, 2)  # isotropic (sigma_y, sigma_x)
        return gaussian_blur2d(frames, self.kernel_size, sigma, border_type="reflect")


class BatchedChannelPermutation(BatchedCameraTransform):
    """Per-sample channel permutation with probability ``p``; see ChannelPermutation.

    Params: ``permute`` bool ``(B,)`` and ``permutation`` ``(B, C)``.
    """

    def __init__(
        self,
        p: float = 1.0,
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        same_on_batch: bool = False,
    ) -> None:
        super().__init__(cameras, share_across_cameras, same_on_batch)
        self.p = S.ChannelPermutation(p).p

    def draw(self, n: int, images: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        return S.draw_channel_permutations(n, int(images.shape[2]), self.p, generator)

    def apply_flat(self, frames: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        identity = torch.arange(frames.shape[1], device=frames.device).expand_as(params["permutation"])
        index = torch.where(params["permute"][:, None], params["permutation"], identity)
        return torch.take_along_dim(frames, index[:, :, None, None], dim=1)


class BatchedProprioNoise(BatchedTransform):
    """Gaussian noise on ``(B, T, D)`` observation keys; see ProprioNoise. Params: ``noise`` per key."""

    def __init__(self, std: float | Mapping[str, float] = 0.01, keys: Sequence[str] | None = None) -> None:
        super().__init__()
        self._spec = S.ProprioNoise(std, keys)
        self.std, self.keys = self._spec.std, self._spec.keys

    def sample_params(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, Any]:
        # The per-item draw already handles any shape; only the generator's source differs.
        return self._spec.sample_params({"obs": batch.get("obs"), S.GENERATOR_KEY: generator})

    def apply(self, batch: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        return self._spec.apply(batch, params)


class BatchedAugment(BatchedTransform):
    """Run batched transforms in order on one generator; its params are a list, one entry per transform."""

    def __init__(self, transforms: Sequence[BatchedTransform]) -> None:
        super().__init__()
        self.transforms = nn.ModuleList(transforms)

    @classmethod
    def from_sample(cls, transforms: Any) -> BatchedAugment:
        """Batched equivalents of sample-stage transforms (a list or a ``Compose``; other stages skipped)."""
        return cls([to_batched(t) for t in transforms if getattr(t, "stage", "sample") == "sample"])

    def sample_params(self, batch: Mapping[str, Any], generator: torch.Generator) -> dict[str, Any]:
        raise NotImplementedError("BatchedAugment draws each step on the output of the previous one: call it")

    def forward(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None, return_params: bool = False
    ) -> Any:
        generator = batch_generator(batch, generator)
        params = []
        for t in self.transforms:
            batch, p = t(batch, generator, return_params=True)
            params.append(p)
        self.last_params = params
        return (batch, params) if return_params else batch

    def apply(self, batch: Mapping[str, Any], params: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        for t, p in zip(self.transforms, params, strict=True):
            batch = t.apply(batch, p)
        return batch


def to_batched(transform: Any) -> BatchedTransform:
    """The batched equivalent of one per-sample transform, with the same settings."""
    t = transform
    if isinstance(t, BatchedTransform):
        return t
    if isinstance(t, S.ResizeCrop):
        return BatchedResizeCrop(t.size, t.scale, t.ratio, t.cameras, t.share_across_cameras)
    if isinstance(t, S.ColorJitter):
        neutral = {
            "brightness": (1.0, 1.0),
            "contrast": (1.0, 1.0),
            "saturation": (1.0, 1.0),
            "hue": (0.0, 0.0),
        }
        ranges = {k: getattr(t, k) or neutral[k] for k in S.JITTER_COMPONENTS}
        return BatchedColorJitter(
            **ranges, cameras=t.cameras, share_across_cameras=t.share_across_cameras, enabled=t.enabled
        )
    if isinstance(t, S.GaussianBlur):
        return BatchedGaussianBlur(t.kernel_size, t.sigma, t.cameras, t.share_across_cameras)
    if isinstance(t, S.ChannelPermutation):
        return BatchedChannelPermutation(t.p, t.cameras, t.share_across_cameras)
    if isinstance(t, S.ProprioNoise):
        return BatchedProprioNoise(t.std, t.keys)
    raise TypeError(f"no batched equivalent for {type(t).__name__}")
