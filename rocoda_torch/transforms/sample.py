"""Sample-stage transforms: the paper's visual and proprioceptive invariances, applied per training sample.

Each transform takes the Dataset's item dict (``"images"``: camera -> ``(T_obs, 3, H, W)`` float image in
[0, 1], ``"obs"``: key -> ``(T_obs, D)``, ``"actions"``, pads, metadata) and returns a new dict; only the
entries it is about are replaced, with new tensors, and the input is never written to.

Randomness. No global RNG: parameters are drawn from the ``torch.Generator`` in ``item["generator"]``,
which ``AugmentedDemoDataset`` seeds from ``(seed, epoch, index)``; the same generator state gives the
same output. torchvision's ``make_params(flat_inputs)`` hook sees neither that generator nor the camera
names, so these transforms split the v2 shape at the item level instead:

- ``sample_params(item) -> params``: draws every random choice once (advancing the generator);
- ``apply(item, params) -> item``: deterministic, so a draw can be replayed or inspected;
- ``transform(image, camera_params)``: the v2 per-input kernel, for one camera's frame stack;
- ``forward(item)`` = ``apply(item, sample_params(item))`` and stores the draw in ``last_params``.

Image transforms draw one parameter set per camera, shared by all ``T_obs`` frames of that camera
(a frame stack must stay temporally consistent) and independent across cameras unless
``share_across_cameras=True``. Their params look like ``{"cameras": {name: {...}}}``.

The ``draw_*`` helpers draw ``n`` parameter sets at once; the batched kornia path
(:mod:`rocoda_torch.transforms.batched`) uses them with ``n = batch size``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torchvision import tv_tensors
from torchvision.transforms.v2 import Transform
from torchvision.transforms.v2 import functional as F

__all__ = [
    "ChannelPermutation",
    "ColorJitter",
    "GaussianBlur",
    "ProprioNoise",
    "ResizeCrop",
    "SampleTransform",
    "item_generator",
]

GENERATOR_KEY = "generator"
# Not proprioception: the object-state vector is left alone unless asked for by name.
NON_PROPRIO_KEYS = frozenset({"object"})


def item_generator(item: Any) -> torch.Generator:
    """The ``torch.Generator`` an item carries, or a ValueError saying how to provide one."""
    if not isinstance(item, Mapping):
        raise TypeError(f"sample-stage transforms take the item dict, got {type(item).__name__}")
    generator = item.get(GENERATOR_KEY)
    if generator is None:
        raise ValueError(
            "the item needs a 'generator' (a torch.Generator): run sample-stage transforms inside "
            "AugmentedDemoDataset, which seeds one from (seed, epoch, index), or pass one as "
            "item['generator']"
        )
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"item['generator'] must be a torch.Generator, got {type(generator).__name__}")
    return generator


# ---- parameter draws (n sets at once; shared with the batched path) ------------------------------------


def _uniform(lo: float, hi: float, n: int, generator: torch.Generator) -> torch.Tensor:
    u = torch.rand(n, generator=generator, device=generator.device, dtype=torch.float64)
    return lo + (hi - lo) * u


def _random_permutations(n: int, k: int, generator: torch.Generator) -> torch.Tensor:
    # argsort of i.i.d. uniforms is a uniform random permutation, one per row.
    keys = torch.rand(n, k, generator=generator, device=generator.device)
    return keys.argsort(dim=1)


def draw_crop_boxes(
    n: int,
    in_hw: tuple[int, int],
    out_hw: tuple[int, int],
    scale: tuple[float, float],
    ratio: tuple[float, float],
    generator: torch.Generator,
) -> dict[str, torch.Tensor]:
    """``n`` crop boxes (int64 ``top, left, height, width``, each ``(n,)``) inside an image of ``in_hw``.

    ``scale`` is the crop's area as a fraction of the image; ``ratio`` stretches the crop's aspect
    relative to the output's, so ``ratio=(1, 1)`` resizes without distortion. A box that would not fit is
    shrunk with its aspect kept, so every draw succeeds and uses the same number of random numbers.
    """
    # One draw of the four uniforms, then float64 arithmetic in numpy: the same formulas as tensor ops,
    # at a fraction of their per-call cost for the n = 1 of a single item.
    u = torch.rand(4, n, generator=generator, device=generator.device, dtype=torch.float64).cpu().numpy()
    height, width = in_hw
    out_aspect = out_hw[1] / out_hw[0]
    area = height * width * (scale[0] + (scale[1] - scale[0]) * u[0])
    log_lo, log_hi = math.log(ratio[0]), math.log(ratio[1])
    aspect = out_aspect * np.exp(log_lo + (log_hi - log_lo) * u[1])
    w = np.sqrt(area * aspect)
    h = np.sqrt(area / aspect)
    shrink = np.maximum(np.maximum(w / width, h / height), 1.0)
    w = np.clip(np.round(w / shrink), 1, width)
    h = np.clip(np.round(h / shrink), 1, height)
    top = np.minimum(np.floor(u[2] * (height - h + 1)), height - h)
    left = np.minimum(np.floor(u[3] * (width - w + 1)), width - w)
    box = {"top": top, "left": left, "height": h, "width": w}
    return {k: torch.from_numpy(v.astype(np.int64)).to(generator.device) for k, v in box.items()}


JITTER_COMPONENTS = ("brightness", "contrast", "saturation", "hue")


def draw_jitter(
    n: int, ranges: Mapping[str, tuple[float, float] | None], generator: torch.Generator
) -> dict[str, torch.Tensor | None]:
    """``n`` colour-jitter draws: a factor ``(n,)`` per component (None where its range is neutral) and
    an application ``order`` ``(n, 4)`` of indices into ``JITTER_COMPONENTS``, as torchvision randomises."""
    params: dict[str, torch.Tensor | None] = {"order": _random_permutations(n, 4, generator)}
    for name in JITTER_COMPONENTS:
        bounds = ranges[name]
        params[name] = None if bounds is None else _uniform(bounds[0], bounds[1], n, generator)
    return params


def draw_sigmas(n: int, sigma: tuple[float, float], generator: torch.Generator) -> torch.Tensor:
    return _uniform(sigma[0], sigma[1], n, generator)


def draw_channel_permutations(
    n: int, channels: int, p: float, generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """Whether to permute ``(n,)`` (probability ``p``) and a uniform permutation ``(n, channels)`` each
    (the identity among them, as in torchvision's RandomChannelPermutation)."""
    permute = torch.rand(n, generator=generator, device=generator.device) < p
    return {"permute": permute, "permutation": _random_permutations(n, channels, generator)}


# ---- argument checks ------------------------------------------------------------------------------------


def _pair(value: int | Sequence[int], name: str) -> tuple[int, int]:
    pair = (int(value), int(value)) if isinstance(value, (int, float)) else tuple(int(v) for v in value)
    if len(pair) != 2 or min(pair) < 1:
        raise ValueError(f"{name} must be a positive int or (h, w), got {value!r}")
    return pair  # type: ignore[return-value]


def _range(value: Sequence[float], name: str, low: float = 0.0) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not low <= lo <= hi:
        raise ValueError(f"{name} must be a range (lo, hi) with {low} <= lo <= hi, got {value!r}")
    return lo, hi


def _factor_range(value: float | Sequence[float], name: str) -> tuple[float, float] | None:
    """torchvision's convention: ``b`` means ``[max(0, 1 - b), 1 + b]``; None when it is the identity."""
    if isinstance(value, (int, float)):
        if value < 0:
            raise ValueError(f"{name} must be non-negative, got {value}")
        bounds = (max(0.0, 1.0 - value), 1.0 + value)
    else:
        bounds = _range(value, name)
    return None if bounds == (1.0, 1.0) else bounds


def _hue_range(value: float | Sequence[float]) -> tuple[float, float] | None:
    bounds = (-float(value), float(value)) if isinstance(value, (int, float)) else _range(value, "hue", -0.5)
    if not -0.5 <= bounds[0] <= bounds[1] <= 0.5:
        raise ValueError(f"hue must be in [0, 0.5] or a range inside [-0.5, 0.5], got {value!r}")
    return None if bounds == (0.0, 0.0) else bounds


def _new_tensor(out: torch.Tensor, inpt: torch.Tensor) -> torch.Tensor:
    # Some kernels return their input or a view of it (a full-image crop); a touched camera always gets
    # its own storage so later in-place edits cannot reach the caller's tensor.
    if out.untyped_storage().data_ptr() == inpt.untyped_storage().data_ptr():
        return out.clone()
    return out


# ---- base classes ---------------------------------------------------------------------------------------


class SampleTransform(Transform):
    """A v2 transform over the whole item dict, drawing its randomness from ``item["generator"]``.

    Subclasses implement ``sample_params(item)`` and ``apply(item, params)``. After each call,
    ``last_params`` holds the parameters that were used.
    """

    stage = "sample"

    def __init__(self) -> None:
        super().__init__()
        self.last_params: dict[str, Any] | None = None

    def forward(self, *inputs: Any) -> Any:
        if len(inputs) != 1:
            raise TypeError(f"{type(self).__name__} takes one item dict, got {len(inputs)} arguments")
        item = inputs[0]
        params = self.sample_params(item)
        out = self.apply(item, params)
        self.last_params = params
        return out

    def make_params(self, flat_inputs: list[Any]) -> dict[str, Any]:
        raise NotImplementedError(
            f"{type(self).__name__} draws from item['generator']: "
            "use sample_params(item) and apply(item, params)"
        )

    def sample_params(self, item: Mapping[str, Any]) -> dict[str, Any]:
        """Draw this transform's parameters for ``item`` from ``item["generator"]``."""
        raise NotImplementedError

    def apply(self, item: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        """Apply drawn ``params`` to ``item``; returns a new dict and leaves ``item`` untouched."""
        raise NotImplementedError


class CameraTransform(SampleTransform):
    """An image transform with one parameter set per camera, shared by the camera's frames.

    ``cameras`` restricts the cameras touched (default: all, drawn in sorted name order so the draw does
    not depend on dict order); ``share_across_cameras`` draws one set for all of them.
    """

    def __init__(self, cameras: Sequence[str] | None = None, share_across_cameras: bool = False) -> None:
        super().__init__()
        if isinstance(cameras, str):
            cameras = (cameras,)
        self.cameras = None if cameras is None else tuple(cameras)
        self.share_across_cameras = bool(share_across_cameras)

    def selected_cameras(self, images: Mapping[str, Any]) -> list[str]:
        if self.cameras is None:
            return sorted(images)
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise KeyError(f"{type(self).__name__}: cameras {missing} not in item['images'] {sorted(images)}")
        return list(self.cameras)

    def draw_camera_params(self, image: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        """One camera's parameters, drawn for its ``(T, C, H, W)`` frame stack."""
        raise NotImplementedError

    def check_shared(self, images: Mapping[str, torch.Tensor], names: list[str]) -> None:
        """Hook: raise if one parameter set cannot serve all ``names`` (e.g. different image sizes)."""

    def eval_image(self, camera: str, images: torch.Tensor) -> torch.Tensor:
        """What a policy trained through this transform sees at evaluation time, for `camera`'s
        (..., 3, H, W) frames: unchanged by default (the unperturbed image is the centre of a jitter,
        blur or permutation draw); transforms that change the geometry override it."""
        return images

    def touches(self, camera: str) -> bool:
        return self.cameras is None or camera in self.cameras

    def sample_params(self, item: Mapping[str, Any]) -> dict[str, Any]:
        generator = item_generator(item)
        images = _images_of(item, self)
        names = self.selected_cameras(images)
        if self.share_across_cameras and names:
            self.check_shared(images, names)
            shared = self.draw_camera_params(images[names[0]], generator)
            return {"cameras": dict.fromkeys(names, shared)}
        return {"cameras": {name: self.draw_camera_params(images[name], generator) for name in names}}

    def apply(self, item: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        images = dict(_images_of(item, self))
        for name, camera_params in params["cameras"].items():
            images[name] = _new_tensor(self.transform(images[name], camera_params), images[name])
        return {**item, "images": images}


def _images_of(item: Mapping[str, Any], transform: Any) -> Mapping[str, torch.Tensor]:
    images = item.get("images")
    if not isinstance(images, Mapping):
        raise KeyError(f"{type(transform).__name__} needs item['images'], a dict camera name -> image")
    return images


# ---- the transforms -------------------------------------------------------------------------------------


class ResizeCrop(CameraTransform):
    """Random resized crop (the paper's "random resize and crop"): crop a box covering ``scale`` of the
    image's area and resize it to ``size`` (default: the input size, so the sample's shape is unchanged).

    ``ratio`` is the crop's aspect relative to the output's (1 = no stretching). Per-camera params:
    ``{"top", "left", "height", "width"}`` in input pixels and the output ``"size"`` (h, w).
    """

    def __init__(
        self,
        size: int | Sequence[int] | None = None,
        scale: Sequence[float] = (0.85, 1.0),
        ratio: Sequence[float] = (1.0, 1.0),
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        antialias: bool = True,
    ) -> None:
        super().__init__(cameras, share_across_cameras)
        self.size = None if size is None else _pair(size, "size")
        self.scale = _range(scale, "scale")
        if not (0.0 < self.scale[0] and self.scale[1] <= 1.0):
            raise ValueError(f"scale must lie in (0, 1], got {scale!r}")
        self.ratio = _range(ratio, "ratio")
        if self.ratio[0] <= 0.0:
            raise ValueError(f"ratio must be positive, got {ratio!r}")
        self.antialias = antialias

    def output_size(self, image: torch.Tensor) -> tuple[int, int]:
        return self.size or (int(image.shape[-2]), int(image.shape[-1]))

    def eval_image(self, camera: str, images: torch.Tensor) -> torch.Tensor:
        """The centred crop of the mean training area (robomimic's CropRandomizer also centres its crop
        at evaluation), resized as in training."""
        if not self.touches(camera):
            return images
        h, w = int(images.shape[-2]), int(images.shape[-1])
        side = math.sqrt(sum(self.scale) / 2)
        ch, cw = max(1, round(h * side)), max(1, round(w * side))
        out_h, out_w = self.output_size(images)
        shrinks = ch > out_h or cw > out_w
        return F.resized_crop(
            images, (h - ch) // 2, (w - cw) // 2, ch, cw, [out_h, out_w], antialias=self.antialias and shrinks
        )

    def check_shared(self, images: Mapping[str, torch.Tensor], names: list[str]) -> None:
        sizes = {tuple(images[n].shape[-2:]) for n in names}
        if len(sizes) > 1:
            raise ValueError(f"share_across_cameras needs equal image sizes for a shared crop, got {sizes}")

    def draw_camera_params(self, image: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        in_hw = (int(image.shape[-2]), int(image.shape[-1]))
        out_hw = self.output_size(image)
        box = draw_crop_boxes(1, in_hw, out_hw, self.scale, self.ratio, generator)
        return {**{k: int(v[0]) for k, v in box.items()}, "size": out_hw}

    def transform(self, inpt: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
        out_h, out_w = params["size"]
        # Antialiasing only acts when shrinking; enlarging a crop (the default, same-size output) is
        # the same to ~1e-6 without it, at half the cost.
        shrinks = params["height"] > out_h or params["width"] > out_w
        return F.resized_crop(
            inpt,
            params["top"],
            params["left"],
            params["height"],
            params["width"],
            [out_h, out_w],
            antialias=self.antialias and shrinks,
        )


def shift_hue(image: torch.Tensor, factor: float) -> torch.Tensor:
    """torchvision's ``adjust_hue`` (hue turned by ``factor`` of a turn in HSV, saturation and value
    kept), for float RGB in [0, 1] in a third of the tensor operations; other dtypes go to torchvision.

    With value = max, chroma = max - min and hue h as torchvision computes it, the shifted pixel's channel
    c is ``max - chroma * clamp(min(k, 4 - k), 0, 1)``, ``k = (n_c + 6 (h + factor)) mod 6`` with
    ``n = 5, 3, 1`` for r, g, b: the HSV -> RGB sectors in closed form, equal up to float rounding.
    """
    if not image.is_floating_point() or image.shape[-3] != 3:
        return F.adjust_hue(image, factor)
    if not -0.5 <= factor <= 0.5:
        raise ValueError(f"hue factor must be in [-0.5, 0.5], got {factor}")
    plain = image.as_subclass(torch.Tensor)  # no tv_tensor dispatch on every op below
    maxc = plain.amax(dim=-3, keepdim=True)
    chroma = maxc - plain.amin(dim=-3, keepdim=True)
    scaled = (maxc - plain) / torch.where(chroma > 0, chroma, torch.ones_like(chroma))
    rc, gc, bc = scaled.unbind(-3)
    r, g = plain[..., 0, :, :], plain[..., 1, :, :]
    m = maxc.squeeze(-3)
    sector = torch.where(m == r, bc - gc, torch.where(m == g, 2.0 + rc - bc, 4.0 + gc - rc))
    turns = torch.remainder(torch.fmod(sector / 6.0 + 1.0, 1.0) + factor, 1.0)
    offsets = torch.tensor([5.0, 3.0, 1.0], dtype=plain.dtype, device=plain.device).view(3, 1, 1)
    k = torch.remainder(offsets + 6.0 * turns.unsqueeze(-3), 6.0)
    out = maxc - chroma * torch.minimum(k, 4.0 - k).clamp_(0.0, 1.0)
    return out if type(image) is torch.Tensor else tv_tensors.wrap(out, like=image)


class ColorJitter(CameraTransform):
    """Random brightness, contrast, saturation and hue, applied in a random order (torchvision's formulas).

    Each strength is a float ``s`` (factor in ``[max(0, 1 - s), 1 + s]``; hue shift in ``[-s, s]`` of a
    turn) or an explicit ``(lo, hi)``. ``enabled=False`` returns images unchanged, bit for bit: use
    ``ColorJitter.for_task(...)`` to switch it off where colour is causal (Three Block Stack). Per-camera
    params: a factor per component (None when its strength is 0) and the ``"order"`` of components.
    """

    def __init__(
        self,
        brightness: float | Sequence[float] = 0.3,
        contrast: float | Sequence[float] = 0.3,
        saturation: float | Sequence[float] = 0.3,
        hue: float | Sequence[float] = 0.05,
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
        enabled: bool = True,
    ) -> None:
        super().__init__(cameras, share_across_cameras)
        self.brightness = _factor_range(brightness, "brightness")
        self.contrast = _factor_range(contrast, "contrast")
        self.saturation = _factor_range(saturation, "saturation")
        self.hue = _hue_range(hue)
        self.enabled = bool(enabled)

    @classmethod
    def for_task(cls, task_or_colour_is_causal: Any, **kwargs: Any) -> ColorJitter:
        """A ColorJitter that is disabled when colour is causal for the task.

        Accepts a bool (``colour_is_causal``), a task (instance or class) with a ``colour_is_causal``
        attribute, or a built-in task's name.
        """
        spec = task_or_colour_is_causal
        if isinstance(spec, str):
            from rocoda_torch.sim.tasks import TASKS  # lazy: only names need the task registry

            if spec not in TASKS:
                raise KeyError(f"unknown task {spec!r}; built-in tasks are {sorted(TASKS)}")
            spec = TASKS[spec]
        if isinstance(spec, bool):
            causal = spec
        elif hasattr(spec, "colour_is_causal"):
            causal = bool(spec.colour_is_causal)
        else:
            raise TypeError(f"for_task takes a bool or a task with 'colour_is_causal', got {spec!r}")
        enabled = kwargs.pop("enabled", True) and not causal
        return cls(enabled=enabled, **kwargs)

    def ranges(self) -> dict[str, tuple[float, float] | None]:
        return {name: getattr(self, name) for name in JITTER_COMPONENTS}

    def sample_params(self, item: Mapping[str, Any]) -> dict[str, Any]:
        if not self.enabled:
            item_generator(item)  # same contract whether or not it is enabled
            return {"cameras": {}}
        return super().sample_params(item)

    def draw_camera_params(self, image: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        draw = draw_jitter(1, self.ranges(), generator)
        params: dict[str, Any] = {"order": draw["order"][0].tolist()}
        for name in JITTER_COMPONENTS:
            params[name] = None if draw[name] is None else float(draw[name][0])
        return params

    def transform(self, inpt: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
        adjust = (F.adjust_brightness, F.adjust_contrast, F.adjust_saturation, shift_hue)
        out = inpt
        for index in params["order"]:
            factor = params[JITTER_COMPONENTS[index]]
            if factor is not None:
                out = adjust[index](out, factor)
        return out


class GaussianBlur(CameraTransform):
    """Gaussian blur with ``sigma`` drawn per camera from ``sigma`` (a float fixes it); a paper baseline.

    ``kernel_size`` is an odd int or ``(kh, kw)``. Per-camera params: ``{"sigma": float}``.
    """

    def __init__(
        self,
        kernel_size: int | Sequence[int] = 5,
        sigma: float | Sequence[float] = (0.1, 2.0),
        cameras: Sequence[str] | None = None,
        share_across_cameras: bool = False,
    ) -> None:
        super().__init__(cameras, share_across_cameras)
        self.kernel_size = _pair(kernel_size, "kernel_size")
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"kernel_size must be odd, got {kernel_size!r}")
        sigma_range = (float(sigma), float(sigma)) if isinstance(sigma, (int, float)) else sigma
        self.sigma = _range(sigma_range, "sigma")
        if self.sigma[0] <= 0.0:
            raise ValueError(f"sigma must be positive, got {sigma!r}")

    def draw_camera_params(self, image: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        return {"sigma": float(draw_sigmas(1, self.sigma, generator)[0])}

    def transform(self, inpt: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
        kh, kw = self.kernel_size
        # torchvision orders kernel_size (kx, ky): width first.
        return F.gaussian_blur(inpt, [kw, kh], [params["sigma"], params["sigma"]])


class ChannelPermutation(CameraTransform):
    """With probability ``p``, permute the colour channels (a uniform permutation); a paper baseline.

    Per-camera params: ``{"permute": bool, "permutation": list[int]}``.
    """

    def __init__(
        self, p: float = 1.0, cameras: Sequence[str] | None = None, share_across_cameras: bool = False
    ) -> None:
        super().__init__(cameras, share_across_cameras)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p}")
        self.p = float(p)

    def draw_camera_params(self, image: torch.Tensor, generator: torch.Generator) -> dict[str, Any]:
        draw = draw_channel_permutations(1, int(image.shape[-3]), self.p, generator)
        return {"permute": bool(draw["permute"][0]), "permutation": draw["permutation"][0].tolist()}

    def transform(self, inpt: torch.Tensor, params: dict[str, Any]) -> torch.Tensor:
        if not params["permute"]:
            return inpt
        return F.permute_channels(inpt, params["permutation"])


class ProprioNoise(SampleTransform):
    """Additive Gaussian noise on low-dimensional observations (proprioceptive invariance).

    ``keys`` selects the ``item["obs"]`` keys (default: every key except ``"object"``, or the keys of
    ``std`` when it is a dict); ``std`` is one float or a dict key -> float. Images and actions are
    untouched. Params: ``{"noise": {key: tensor shaped like obs[key]}}``.
    """

    def __init__(self, std: float | Mapping[str, float] = 0.01, keys: Sequence[str] | None = None) -> None:
        super().__init__()
        if isinstance(keys, str):
            keys = (keys,)
        if isinstance(std, Mapping):
            self.std: float | dict[str, float] = {k: float(v) for k, v in std.items()}
            keys = tuple(self.std) if keys is None else keys
            missing = [k for k in keys if k not in self.std]
            if missing:
                raise ValueError(f"std is a dict but has no entry for keys {missing}")
            stds = list(self.std.values())
        else:
            self.std = float(std)
            stds = [self.std]
        if any(s < 0 for s in stds):
            raise ValueError(f"std must be non-negative, got {std!r}")
        self.keys = None if keys is None else tuple(keys)

    def selected_keys(self, obs: Mapping[str, torch.Tensor]) -> list[str]:
        if self.keys is None:
            return sorted(k for k in obs if k not in NON_PROPRIO_KEYS)
        missing = [k for k in self.keys if k not in obs]
        if missing:
            raise KeyError(f"ProprioNoise: keys {missing} not in item['obs'] {sorted(obs)}")
        return list(self.keys)

    def std_of(self, key: str) -> float:
        return self.std[key] if isinstance(self.std, dict) else self.std

    def sample_params(self, item: Mapping[str, Any]) -> dict[str, Any]:
        generator = item_generator(item)
        obs = _obs_of(item)
        keys = self.selected_keys(obs)
        if not keys:
            return {"noise": {}}
        # One draw for every key (a few small tensor ops instead of a few per key), split into views.
        floats = [obs[k].dtype for k in keys if obs[k].is_floating_point()]
        dtype = functools.reduce(torch.promote_types, floats, torch.float32)
        sizes = [obs[k].numel() for k in keys]
        flat = torch.randn(sum(sizes), generator=generator, device=generator.device, dtype=dtype)
        if isinstance(self.std, float):
            flat.mul_(self.std)
        parts = flat.split(sizes)
        noise = {}
        for key, part in zip(keys, parts, strict=True):
            part = part.view(obs[key].shape)
            noise[key] = part if isinstance(self.std, float) else part * self.std_of(key)
        return {"noise": noise}

    def apply(self, item: Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
        obs = dict(_obs_of(item))
        for key, noise in params["noise"].items():
            obs[key] = obs[key] + noise.to(obs[key].device)
        return {**item, "obs": obs}


def _obs_of(item: Mapping[str, Any]) -> Mapping[str, torch.Tensor]:
    obs = item.get("obs")
    if not isinstance(obs, Mapping):
        raise KeyError("ProprioNoise needs item['obs'], a dict key -> (T_obs, D) tensor")
    return obs
