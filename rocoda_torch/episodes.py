"""The data model every stage reads and writes: `Episode` and `EpisodeSet`.

Arrays are time-major `(T, ...)`. Simulator states follow robosuite's flat layout `[time, qpos, qvel]`.
Poses are 4x4 float64 homogeneous matrices (MimicGen's datagen_info convention); quaternions, where they
appear in observations of a source file, are converted at the I/O boundary only.

Observations may be lazy (`LazyArray`): camera frames of a file larger than RAM are read on indexing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ENTITY_KINDS = ("arm", "object", "fixture")
ACTION_KINDS = ("delta_eef", "abs_eef", "joint")


@dataclass(frozen=True)
class Entity:
    """A named thing in the scene whose state can be read, set and resampled."""

    name: str
    kind: str  # one of ENTITY_KINDS
    body: str | None = None  # MuJoCo body that carries its pose (objects and arms' end effectors)

    def __post_init__(self) -> None:
        if self.kind not in ENTITY_KINDS:
            raise ValueError(f"entity {self.name!r}: kind must be one of {ENTITY_KINDS}, got {self.kind!r}")


@dataclass(frozen=True)
class ActionSpace:
    """What one action row means.

    `kind`: 'delta_eef' (robosuite OSC_POSE convention: per arm dx dy dz ax ay az gripper in [-1, 1],
    scaled to `pos_scale` metres and `rot_scale` radians), 'abs_eef' (per arm x y z, axis-angle, gripper)
    or 'joint' (per arm joint positions, gripper).
    """

    kind: str = "delta_eef"
    arms: tuple[str, ...] = ("robot0",)
    dims_per_arm: int = 7
    pos_scale: float = 0.05
    rot_scale: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in ACTION_KINDS:
            raise ValueError(f"action space kind must be one of {ACTION_KINDS}, got {self.kind!r}")

    @property
    def dim(self) -> int:
        return self.dims_per_arm * len(self.arms)

    def arm_slice(self, arm: str) -> slice:
        i = self.arms.index(arm)
        return slice(i * self.dims_per_arm, (i + 1) * self.dims_per_arm)


@dataclass
class EpisodeMeta:
    """What is shared by every episode of a set: the task, its entities, arms, cameras and action space."""

    task: str = ""
    env_name: str = ""
    env_args: dict[str, Any] = field(default_factory=dict)
    entities: tuple[Entity, ...] = ()
    cameras: tuple[str, ...] = ()
    action_space: ActionSpace = field(default_factory=ActionSpace)
    control_hz: float = 20.0

    @property
    def arms(self) -> tuple[str, ...]:
        return self.action_space.arms

    def entity(self, name: str) -> Entity:
        for e in self.entities:
            if e.name == name:
                return e
        raise KeyError(f"unknown entity {name!r}; known: {[e.name for e in self.entities]}")

    def to_json(self) -> str:
        return json.dumps(
            {
                "task": self.task,
                "env_name": self.env_name,
                "entities": [dataclasses.asdict(e) for e in self.entities],
                "cameras": list(self.cameras),
                "action_space": {**dataclasses.asdict(self.action_space), "arms": list(self.arms)},
                "control_hz": self.control_hz,
            }
        )

    @classmethod
    def from_json(cls, text: str, env_args: dict[str, Any] | None = None) -> EpisodeMeta:
        d = json.loads(text)
        space = d.get("action_space", {})
        return cls(
            task=d.get("task", ""),
            env_name=d.get("env_name", ""),
            env_args=env_args or {},
            entities=tuple(Entity(**e) for e in d.get("entities", [])),
            cameras=tuple(d.get("cameras", [])),
            action_space=ActionSpace(**{**space, "arms": tuple(space.get("arms", ("robot0",)))}),
            control_hz=float(d.get("control_hz", 20.0)),
        )


@dataclass
class Provenance:
    """Where an episode came from: enough to trace any generated demo back to its sources."""

    source_file: str = ""
    source_demo: str = ""
    augmentation: str = "source"  # "source" for a recorded demo, else the transform's name
    params: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), default=_json_default)

    @classmethod
    def from_json(cls, text: str) -> Provenance:
        return cls(**json.loads(text))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class LazyArray:
    """A dataset in an HDF5 file, read only when indexed; safe to pickle into DataLoader workers.

    Each process opens the file itself (read-only) on first use, so forked and spawned workers never share
    an h5py handle.
    """

    def __init__(self, path: str, key: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
        self.path, self.key, self.shape, self.dtype = path, key, tuple(shape), np.dtype(dtype)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, index: Any) -> np.ndarray:
        from .io.h5cache import open_readonly

        return np.asarray(open_readonly(self.path)[self.key][index])

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        arr = self[()]
        return arr if dtype is None else arr.astype(dtype)

    def __repr__(self) -> str:
        return f"LazyArray({self.path!r}, {self.key!r}, shape={self.shape}, dtype={self.dtype})"


ArrayLike = np.ndarray | LazyArray


@dataclass
class DatagenInfo:
    """MimicGen's per-step annotations. Poses are (T, 4, 4) for one arm, (T, n_arms, 4, 4) for several."""

    eef_pose: np.ndarray | None = None
    target_pose: np.ndarray | None = None
    object_poses: dict[str, np.ndarray] = field(default_factory=dict)
    gripper_action: np.ndarray | None = None
    subtask_term_signals: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class Episode:
    """One demonstration, recorded or generated."""

    name: str
    states: np.ndarray  # (T, S) float64, [time, qpos, qvel]
    actions: np.ndarray  # (T, A)
    rewards: np.ndarray | None = None  # (T,)
    dones: np.ndarray | None = None  # (T,)
    obs: dict[str, ArrayLike] = field(default_factory=dict)
    next_obs: dict[str, ArrayLike] = field(default_factory=dict)
    datagen: DatagenInfo | None = None
    phases: dict[str, np.ndarray] = field(default_factory=dict)  # arm -> (T,) int phase index
    attrs: dict[str, Any] = field(default_factory=dict)  # per-demo HDF5 attributes (model_file, ...)
    extras: dict[str, ArrayLike] = field(default_factory=dict)  # other datasets, by path inside the demo
    provenance: Provenance = field(default_factory=Provenance)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def eef_pose(self, arm_index: int = 0) -> np.ndarray:
        """(T, 4, 4) end-effector poses of one arm, from datagen_info."""
        return _arm_view(self._datagen_field("eef_pose"), arm_index)

    def target_pose(self, arm_index: int = 0) -> np.ndarray:
        return _arm_view(self._datagen_field("target_pose"), arm_index)

    def object_pose(self, name: str) -> np.ndarray:
        if self.datagen is None or name not in self.datagen.object_poses:
            raise KeyError(f"demo {self.name!r} has no datagen_info/object_poses/{name}")
        return self.datagen.object_poses[name]

    def _datagen_field(self, key: str) -> np.ndarray:
        value = None if self.datagen is None else getattr(self.datagen, key)
        if value is None:
            raise KeyError(f"demo {self.name!r} has no datagen_info/{key}")
        return value


def _arm_view(poses: np.ndarray, arm_index: int) -> np.ndarray:
    if poses.ndim == 3:
        if arm_index != 0:
            raise IndexError(f"poses are for one arm; asked for arm {arm_index}")
        return poses
    return poses[:, arm_index]


class EpisodeSet(Sequence[Episode]):
    """An ordered collection of episodes with shared metadata, filter keys and file-level attributes."""

    def __init__(
        self,
        episodes: Sequence[Episode],
        meta: EpisodeMeta | None = None,
        *,
        filter_keys: Mapping[str, Sequence[str]] | None = None,
        attrs: Mapping[str, Any] | None = None,
        file_attrs: Mapping[str, Any] | None = None,
        path: str | None = None,
    ) -> None:
        self._episodes = list(episodes)
        names = [e.name for e in self._episodes]
        if len(set(names)) != len(names):
            raise ValueError(f"episode names must be unique, got duplicates in {names}")
        self.meta = meta or EpisodeMeta()
        self.filter_keys = {k: list(v) for k, v in (filter_keys or {}).items()}
        for key, members in self.filter_keys.items():
            unknown = sorted(set(members) - set(names))
            if unknown:
                raise ValueError(f"filter key {key!r} names unknown demos {unknown}")
        self.attrs = dict(attrs or {})  # attributes of the `data` group, besides total and env_args
        self.file_attrs = dict(file_attrs or {})
        self.path = path  # the file it was read from, if any (never written to)

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, index: Any) -> Any:
        if isinstance(index, str):
            for e in self._episodes:
                if e.name == index:
                    return e
            raise KeyError(f"no demo named {index!r}")
        if isinstance(index, slice):
            return self._episodes[index]
        return self._episodes[index]

    def __iter__(self) -> Iterator[Episode]:
        return iter(self._episodes)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self._episodes]

    @property
    def total_samples(self) -> int:
        return sum(len(e) for e in self._episodes)

    def without_frames(self) -> EpisodeSet:
        """The same episodes without camera frames (observations of rank 3 and more) or next_obs: what
        the simulator stages need, cheap to send to worker processes and to cache."""
        light = [
            dataclasses.replace(e, obs={k: v for k, v in e.obs.items() if v.ndim < 3}, next_obs={})
            for e in self
        ]
        return EpisodeSet(light, self.meta, path=self.path)

    def subset(self, filter_key: str) -> EpisodeSet:
        if filter_key not in self.filter_keys:
            raise KeyError(f"no filter key {filter_key!r}; have {sorted(self.filter_keys)}")
        keep = set(self.filter_keys[filter_key])
        # Other filter keys survive, restricted to the demos kept, so writing a subset keeps its masks.
        masks = {k: [n for n in v if n in keep] for k, v in self.filter_keys.items()}
        return EpisodeSet(
            [e for e in self if e.name in keep],
            self.meta,
            filter_keys=masks,
            attrs=self.attrs,
            file_attrs=self.file_attrs,
            path=self.path,
        )


def demo_sort_key(name: str) -> tuple[str, int, str]:
    """Order demo keys numerically: demo_2 before demo_10 (string order puts demo_10 first)."""
    prefix, _, number = name.rpartition("_")
    return (prefix, int(number), "") if number.isdigit() else (name, -1, name)


def fingerprint(episodes: EpisodeSet) -> str:
    """A digest of what the episode stages read: names, states, actions, datagen_info and metadata (not
    the camera frames, which they never read)."""
    h = hashlib.sha256()
    h.update(episodes.meta.to_json().encode())
    h.update(json.dumps(episodes.meta.env_args, sort_keys=True, default=str).encode())
    for ep in episodes:
        h.update(ep.name.encode())
        for arr in (ep.states, ep.actions):
            a = np.ascontiguousarray(arr)
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.tobytes())
        dg = ep.datagen
        if dg is not None:
            for name in ("eef_pose", "target_pose", "gripper_action"):
                value = getattr(dg, name)
                if value is not None:
                    h.update(name.encode() + np.ascontiguousarray(value).tobytes())
            for group in (dg.object_poses, dg.subtask_term_signals):
                for k in sorted(group):
                    h.update(k.encode() + np.ascontiguousarray(group[k]).tobytes())
    return h.hexdigest()
