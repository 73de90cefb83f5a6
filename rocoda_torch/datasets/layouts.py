"""Item layouts: turn the Dataset's canonical item into the item an existing BC codebase's dataset returns.

The canonical item (what every layout reads):

- ``"images"``: camera -> (T_obs, 3, H, W) float32 in [0, 1];
- ``"obs"``: key -> (T_obs, D) float32;
- ``"actions"``: (T_act, A) float32, edge-padded past the episode's end;
- ``"obs_is_pad"``: (T_obs,) bool; ``"action_is_pad"``: (T_act,) bool;
- metadata ``"index"`` (int), ``"episode"`` (str), possibly ``"episode_index"`` (int), ``"t"`` (int, step
  of the window's current = last obs frame), and ``"generator"`` (a torch.Generator, dropped by every layout).

``make_layout(name, cameras=..., state_keys=..., **options)`` returns a `Layout`: call it on an item, and
ask ``layout.output_spec(canonical_spec)`` for the shapes and dtypes of what it returns. The layouts match
the items of robomimic's ``SequenceDataset``, LeRobot's ``LeRobotDataset`` (with delta_timestamps),
ACT's ``EpisodicDataset`` and Diffusion Policy's robomimic image dataset; none of them is imported.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import torch

__all__ = [
    "LAYOUTS",
    "ACTLayout",
    "CanonicalLayout",
    "DiffusionPolicyLayout",
    "Layout",
    "LeRobotLayout",
    "RobomimicLayout",
    "Spec",
    "make_layout",
    "to_uint8_hwc",
]

# robomimic's HDF5 names camera observations "<camera>_image"; Diffusion Policy's robomimic configs do too.
IMAGE_SUFFIX = "_image"


class Spec(NamedTuple):
    """Shape (per item, no batch dimension) and dtype of a value; dtype is a Python type for plain values."""

    shape: tuple[int, ...]
    dtype: torch.dtype | type


def to_uint8_hwc(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) float in [0, 1] -> (..., H, W, 3) uint8.

    Rounds to the nearest level: truncating would darken every pixel by half a level on average.
    """
    return images.mul(255.0).round_().clamp_(0, 255).to(torch.uint8).movedim(-3, -1).contiguous()


def _lookup(item: Mapping[str, Any], group: str, name: str, what: str) -> torch.Tensor:
    values = item[group]
    if name not in values:
        raise KeyError(f"{what} {name!r} is not in the item's {group} (it has {sorted(values)})")
    return values[name]


def _image(item: Mapping[str, Any], camera: str) -> torch.Tensor:
    # The Dataset's images are torchvision tv_tensors.Image (for sample-stage transforms); the codebases
    # these layouts feed expect plain tensors.
    return _lookup(item, "images", camera, "camera").as_subclass(torch.Tensor)


def _state(item: Mapping[str, Any], key: str) -> torch.Tensor:
    return _lookup(item, "obs", key, "state key")


def _names(value: Sequence[str] | None, what: str, layout: str) -> tuple[str, ...] | None:
    if value is None:
        return None
    if isinstance(value, str):  # a bare string would silently become a list of characters
        raise TypeError(f"layout {layout!r}: {what} must be a sequence of names, not the string {value!r}")
    return tuple(value)


def _check_unique(names: Sequence[str], layout: str) -> None:
    seen = set()
    for n in names:
        if n in seen:
            raise ValueError(f"layout {layout!r}: two inputs map to the output key {n!r}")
        seen.add(n)


class _TraceEpisode(str):
    """The episode name of the placeholder item `output_spec` runs a layout on."""


def _placeholder(entry: Any) -> Any:
    shape, dtype = entry
    if isinstance(dtype, torch.dtype):
        # Meta tensors carry shape and dtype without memory, so tracing costs nothing.
        return torch.empty(tuple(shape), dtype=dtype, device="meta")
    return dtype()


def _spec_tree(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return Spec(tuple(value.shape), value.dtype)
    if isinstance(value, Mapping):
        return {k: _spec_tree(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(_spec_tree(v) for v in value)
    return Spec((), str if isinstance(value, str) else type(value))


class Layout:
    """A callable from the canonical item to one codebase's item layout."""

    name: ClassVar[str]

    def __init__(self, *, cameras: Sequence[str] | None, state_keys: Sequence[str] | None) -> None:
        self.cameras = _names(cameras, "cameras", self.name)
        self.state_keys = _names(state_keys, "state_keys", self.name)

    def __call__(self, item: Mapping[str, Any]) -> Any:
        raise NotImplementedError

    def output_spec(self, canonical_spec: Mapping[str, Any]) -> Any:
        """Shapes and dtypes of the output, in the output's structure (dicts, or a tuple), as `Spec`s.

        `canonical_spec` mirrors the canonical item: ``"images"`` and ``"obs"`` map names to
        ``(shape, dtype)``; ``"actions"``, ``"obs_is_pad"`` and ``"action_is_pad"`` are ``(shape, dtype)``.
        Metadata entries are optional. The layout itself runs on a placeholder item (meta tensors), so the
        spec cannot drift from what `__call__` returns.
        """
        item: dict[str, Any] = {}
        for key, entry in canonical_spec.items():
            if key == "generator":
                continue
            if isinstance(entry, Mapping):
                item[key] = {k: _placeholder(v) for k, v in entry.items()}
            else:
                item[key] = _placeholder(entry)
        # Metadata are plain values (their spec entries, if any, only name a type).
        item.update(index=0, episode=_TraceEpisode(), t=0)
        if "episode_index" in item:
            item["episode_index"] = 0
        return _spec_tree(self(item))

    def _require_keys(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        if self.cameras is None or self.state_keys is None:
            raise ValueError(f"layout {self.name!r} needs cameras=[...] and state_keys=[...] (may be empty)")
        return self.cameras, self.state_keys

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cameras={self.cameras}, state_keys={self.state_keys})"


class CanonicalLayout(Layout):
    """The canonical item minus the generator; `cameras` / `state_keys`, if given, select (and order) keys."""

    name = "canonical"

    def __init__(self, *, cameras: Sequence[str] | None = None, state_keys: Sequence[str] | None = None):
        super().__init__(cameras=cameras, state_keys=state_keys)

    def __call__(self, item: Mapping[str, Any]) -> dict[str, Any]:
        out = {k: v for k, v in item.items() if k != "generator"}
        if self.cameras is not None:
            out["images"] = {c: _lookup(item, "images", c, "camera") for c in self.cameras}
        if self.state_keys is not None:
            out["obs"] = {k: _state(item, k) for k in self.state_keys}
        return out


class RobomimicLayout(Layout):
    """robomimic ``SequenceDataset`` item: ``{"obs": {...}, "actions": (T_act, A)}``.

    State keys keep their names, (T_obs, D) float32; camera ``c`` becomes ``obs[c + "_image"]``,
    (T_obs, H, W, 3) uint8, as robomimic reads images from its HDF5 (its ObsUtils makes float CHW later,
    in the algorithm's batch processing). No ``"goal_obs"``. ``pad_mask=True`` adds robomimic's
    ``get_pad_mask`` entries, ``obs["pad_mask"]`` (T_obs, 1) and ``"pad_mask"`` (T_act, 1), bool, True on
    real (unpadded) frames.
    """

    name = "robomimic"

    def __init__(self, *, cameras: Sequence[str], state_keys: Sequence[str], pad_mask: bool = False) -> None:
        super().__init__(cameras=cameras, state_keys=state_keys)
        cams, keys = self._require_keys()
        self.pad_mask = pad_mask
        _check_unique(
            [*keys, *(c + IMAGE_SUFFIX for c in cams), *(["pad_mask"] if pad_mask else [])], self.name
        )

    def __call__(self, item: Mapping[str, Any]) -> dict[str, Any]:
        obs = {k: _state(item, k) for k in self.state_keys}
        for cam in self.cameras:
            obs[cam + IMAGE_SUFFIX] = to_uint8_hwc(_image(item, cam))
        out = {"obs": obs, "actions": item["actions"]}
        if self.pad_mask:
            obs["pad_mask"] = ~item["obs_is_pad"][:, None]
            out["pad_mask"] = ~item["action_is_pad"][:, None]
        return out


class LeRobotLayout(Layout):
    """LeRobot ``LeRobotDataset`` item, as with ``delta_timestamps`` on the observations and the action.

    - ``"observation.state"``: the `state_keys` concatenated in order, float32 (T_obs, D), or (D,) when
      T_obs == 1 and `squeeze_single_step` (omitted when `state_keys` is empty);
    - ``"observation.images.<cam>"``: float32 CHW in [0, 1], (T_obs, 3, H, W) or (3, H, W) likewise;
    - ``"action"``: float32 (T_act, A), or (A,) when T_act == 1 and `squeeze_single_step`;
    - ``"<key>_is_pad"`` for each of the above: bool (T_obs,) / (T_act,), as LeRobot's delta_timestamps adds;
    - ``"timestamp"`` float32 (t / fps), ``"frame_index"`` (t), ``"episode_index"``, ``"index"``,
      ``"task_index"`` (0): int64 scalars; ``"task"`` (str) only when `task` is given.

    ``episode_index`` comes from `episode_indices` (episode name -> int) if given, else from the item's
    ``"episode_index"`` (the Dataset's episode number), else from a ``demo_<N>`` name.
    """

    name = "lerobot"
    _DEMO = re.compile(r"demo_(\d+)")

    def __init__(
        self,
        *,
        cameras: Sequence[str],
        state_keys: Sequence[str],
        fps: float = 20.0,
        episode_indices: Mapping[str, int] | None = None,
        task: str | None = None,
        squeeze_single_step: bool = True,
    ) -> None:
        super().__init__(cameras=cameras, state_keys=state_keys)
        self._require_keys()
        if fps <= 0:
            raise ValueError(f"layout 'lerobot': fps must be positive, got {fps}")
        self.fps = float(fps)
        self.episode_indices = None if episode_indices is None else dict(episode_indices)
        self.task = task
        self.squeeze_single_step = squeeze_single_step

    def _episode_index(self, item: Mapping[str, Any]) -> int:
        episode = item["episode"]
        if isinstance(episode, _TraceEpisode):
            return 0
        if self.episode_indices is not None:
            if episode not in self.episode_indices:
                raise KeyError(f"episode {episode!r} is not in episode_indices")
            return int(self.episode_indices[episode])
        if "episode_index" in item:
            return int(item["episode_index"])
        m = self._DEMO.fullmatch(episode)
        if m is None:
            raise ValueError(f"episode {episode!r} is not named demo_<N>; pass episode_indices to the layout")
        return int(m.group(1))

    def __call__(self, item: Mapping[str, Any]) -> dict[str, Any]:
        obs_pad, act_pad = item["obs_is_pad"], item["action_is_pad"]
        # LeRobot returns (D,) for a feature without delta_timestamps, i.e. a single current frame.
        one_obs = self.squeeze_single_step and obs_pad.shape[0] == 1
        one_act = self.squeeze_single_step and act_pad.shape[0] == 1
        out: dict[str, Any] = {}
        if self.state_keys:
            state = torch.cat([_state(item, k) for k in self.state_keys], dim=-1)
            out["observation.state"] = state[0] if one_obs else state
            out["observation.state_is_pad"] = obs_pad
        for cam in self.cameras:
            key = f"observation.images.{cam}"
            image = _image(item, cam)
            out[key] = image[0] if one_obs else image
            out[f"{key}_is_pad"] = obs_pad
        actions = item["actions"]
        out["action"] = actions[0] if one_act else actions
        out["action_is_pad"] = act_pad
        t = int(item["t"])
        out["timestamp"] = torch.tensor(t / self.fps, dtype=torch.float32)
        out["frame_index"] = torch.tensor(t, dtype=torch.int64)
        out["episode_index"] = torch.tensor(self._episode_index(item), dtype=torch.int64)
        out["index"] = torch.tensor(int(item["index"]), dtype=torch.int64)
        out["task_index"] = torch.tensor(0, dtype=torch.int64)
        if self.task is not None:
            out["task"] = self.task
        return out


class ACTLayout(Layout):
    """ACT ``EpisodicDataset`` item: the current frame's images and qpos, and the action chunk.

    ``{"image": (num_cams, 3, H, W) float32, "qpos": (D,), "actions": (T_act, A), "is_pad": (T_act,) bool}``,
    or with ``as_tuple=True`` the tuple ``(image, qpos, actions, is_pad)`` in ACT's order. The current frame
    is the window's last obs frame; cameras are stacked in the given order and must share one size. Unlike
    ACT's loader, actions past the episode's end are edge-padded, not zeroed (``is_pad`` masks them either
    way), and nothing is normalised here.
    """

    name = "act"

    def __init__(self, *, cameras: Sequence[str], state_keys: Sequence[str], as_tuple: bool = False) -> None:
        super().__init__(cameras=cameras, state_keys=state_keys)
        cams, keys = self._require_keys()
        if not cams or not keys:
            raise ValueError("layout 'act' needs at least one camera and one state key")
        self.as_tuple = as_tuple

    def __call__(self, item: Mapping[str, Any]) -> Any:
        frames = [_image(item, c)[-1] for c in self.cameras]
        if len({f.shape for f in frames}) > 1:
            sizes = {c: tuple(f.shape) for c, f in zip(self.cameras, frames, strict=True)}
            raise ValueError(f"layout 'act' stacks the cameras, which need one image size; got {sizes}")
        image = torch.stack(frames)
        qpos = torch.cat([_state(item, k)[-1] for k in self.state_keys])
        actions, is_pad = item["actions"], item["action_is_pad"]
        if self.as_tuple:
            return image, qpos, actions, is_pad
        return {"image": image, "qpos": qpos, "actions": actions, "is_pad": is_pad}


class DiffusionPolicyLayout(Layout):
    """Diffusion Policy's robomimic image dataset item: ``{"obs": {...}, "action": (T_act, A)}``.

    Camera ``c`` becomes ``obs[c + "_image"]`` (the shape_meta keys of DP's robomimic task configs),
    (T_obs, 3, H, W) float32 in [0, 1]; state keys keep their names, (T_obs, D) float32.
    """

    name = "diffusion_policy"

    def __init__(self, *, cameras: Sequence[str], state_keys: Sequence[str]) -> None:
        super().__init__(cameras=cameras, state_keys=state_keys)
        cams, keys = self._require_keys()
        _check_unique([*(c + IMAGE_SUFFIX for c in cams), *keys], self.name)

    def __call__(self, item: Mapping[str, Any]) -> dict[str, Any]:
        obs = {cam + IMAGE_SUFFIX: _image(item, cam) for cam in self.cameras}
        obs.update((k, _state(item, k)) for k in self.state_keys)
        return {"obs": obs, "action": item["actions"]}


LAYOUTS: dict[str, type[Layout]] = {
    cls.name: cls
    for cls in (CanonicalLayout, RobomimicLayout, LeRobotLayout, ACTLayout, DiffusionPolicyLayout)
}


def make_layout(
    name: str,
    *,
    cameras: Sequence[str] | None = None,
    state_keys: Sequence[str] | None = None,
    **options: Any,
) -> Layout:
    """The layout called `name` (one of `LAYOUTS`); `options` go to its class (fps, as_tuple, ...)."""
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r}; known layouts: {', '.join(LAYOUTS)}")
    return LAYOUTS[name](cameras=cameras, state_keys=state_keys, **options)
