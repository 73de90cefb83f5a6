"""Read and write robomimic / MimicGen HDF5 files as `EpisodeSet`s, losslessly.

Layout::

    data/                       attrs: total, env_args (JSON), rocoda_meta (JSON), ...
      demo_<i>/                 attrs: num_samples, model_file, rocoda_provenance (JSON), ...
        states actions rewards dones
        obs/<key> next_obs/<key>
        datagen_info/{eef_pose, target_pose, object_poses/<name>, gripper_action, subtask_term_signals/<name>}
        phases/<arm>
        <anything else>         kept in Episode.extras under its path inside the demo
    mask/<filter_key>           demo names (bytes)

Source files are only ever opened read-only; the writer goes through a temporary file and `os.replace`,
and refuses to write over any file the episodes were read from.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
from collections.abc import Mapping
from typing import Any

import h5py
import numpy as np

from ..episodes import (
    ActionSpace,
    ArrayLike,
    DatagenInfo,
    Entity,
    Episode,
    EpisodeMeta,
    EpisodeSet,
    LazyArray,
    Provenance,
    demo_sort_key,
)
from . import h5cache
from .validate import DatasetError, decode_names, is_image, iter_problems, open_hdf5, raise_first

TOP_KEYS = ("states", "actions", "rewards", "dones")
DATAGEN_FIELDS = ("eef_pose", "target_pose", "gripper_action")
DATAGEN_DICTS = ("object_poses", "subtask_term_signals")
DATA_ATTRS = ("total", "env_args", "rocoda_meta")  # written from the EpisodeSet itself, not from .attrs
DEMO_ATTRS = ("num_samples", "rocoda_provenance")
LAZY_BYTES = 64 << 20  # obs / extras datasets above this stay on disk even if they are not images
COPY_ROWS = 256  # rows per block when copying a lazy dataset, so a huge one never sits in memory
IMAGE_GZIP_LEVEL = 4


# --- reading --------------------------------------------------------------------------------------------


def read_robomimic(path: str | os.PathLike[str], *, validate: bool = True) -> EpisodeSet:
    """Read a robomimic / MimicGen file. Images (and any large obs) come back as `LazyArray`s.

    With `validate`, a malformed file raises `DatasetError` before anything is read.
    """
    path = os.fspath(path)
    source = os.path.abspath(path)
    with open_hdf5(path) as f:
        if validate:
            raise_first(iter_problems(f, path))
        data = f.get("data")
        if not isinstance(data, h5py.Group):
            raise DatasetError(path, None, "data", "a 'data' group", "none")
        names = sorted((n for n in data if isinstance(data[n], h5py.Group)), key=demo_sort_key)
        episodes = [_read_demo(data[name], name, source) for name in names]
        env_args = json.loads(_as_str(data.attrs["env_args"])) if "env_args" in data.attrs else {}
        if "rocoda_meta" in data.attrs:
            meta = EpisodeMeta.from_json(_as_str(data.attrs["rocoda_meta"]), env_args)
        else:
            meta = infer_meta(env_args, episodes)
        return EpisodeSet(
            episodes,
            meta,
            filter_keys=_read_masks(f),
            attrs={k: v for k, v in data.attrs.items() if k not in DATA_ATTRS},
            file_attrs=dict(f.attrs.items()),
            path=path,
        )


def _as_str(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _read_demo(group: h5py.Group, name: str, source: str) -> Episode:
    datasets: dict[str, h5py.Dataset] = {}

    def collect(rel: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            datasets[rel] = obj

    group.visititems(collect)
    flat = {rel: _load(ds, rel, source) for rel, ds in datasets.items()}
    if "actions" not in flat:
        raise DatasetError(source, name, "actions", "a dataset named 'actions'", "none")
    if "states" not in flat:
        # A real robot's file has no simulator states: (T, 0), and nothing that needs a simulator works.
        flat["states"] = np.zeros((len(flat["actions"]), 0))
    attrs = {k: v for k, v in group.attrs.items() if k != "rocoda_provenance"}
    if "rocoda_provenance" in group.attrs:
        provenance = Provenance.from_json(_as_str(group.attrs["rocoda_provenance"]))
    else:
        provenance = Provenance(source_file=source, source_demo=name, augmentation="source")
    return episode_from_flat(name, flat, attrs, provenance, has_datagen="datagen_info" in group)


def _load(ds: h5py.Dataset, rel: str, source: str) -> ArrayLike:
    """Low-dim data into memory; images and anything large under obs/extras as a LazyArray."""
    kind, _ = classify(rel)
    if kind in ("obs", "next_obs", "extras") and (ds.ndim >= 3 or ds.size * ds.dtype.itemsize > LAZY_BYTES):
        return LazyArray(source, ds.name, ds.shape, ds.dtype)
    value = ds[()]
    # Scalar datasets read as numpy scalars or bytes; keep their stored dtype.
    return value if isinstance(value, np.ndarray) else np.array(value, dtype=ds.dtype)


def classify(rel: str) -> tuple[str, str]:
    """Where a dataset at `rel` (path inside a demo group) lives in an Episode: (kind, name)."""
    parts = rel.split("/")
    if len(parts) == 1 and rel in TOP_KEYS:
        return "top", rel
    if len(parts) == 2 and parts[0] in ("obs", "next_obs", "phases"):
        return parts[0], parts[1]
    if parts[0] == "datagen_info":
        if len(parts) == 2 and parts[1] in DATAGEN_FIELDS:
            return "datagen", parts[1]
        if len(parts) == 3 and parts[1] in DATAGEN_DICTS:
            return parts[1], parts[2]
    return "extras", rel


def episode_from_flat(
    name: str,
    flat: Mapping[str, ArrayLike],
    attrs: Mapping[str, Any],
    provenance: Provenance,
    *,
    has_datagen: bool = False,
) -> Episode:
    """Build an Episode from arrays keyed by their path inside a demo group (inverse of `flatten_episode`)."""
    parts: dict[str, dict[str, ArrayLike]] = {k: {} for k in ("top", "obs", "next_obs", "phases", "extras")}
    in_datagen = any(classify(rel)[0] in ("datagen", *DATAGEN_DICTS) for rel in flat)
    datagen = DatagenInfo() if has_datagen or in_datagen else None
    for rel, value in flat.items():
        kind, key = classify(rel)
        if kind == "datagen":
            setattr(datagen, key, value)
        elif kind in DATAGEN_DICTS:
            getattr(datagen, kind)[key] = value
        else:
            parts[kind][key] = value
    top = parts["top"]
    return Episode(
        name=name,
        states=top["states"],
        actions=top["actions"],
        rewards=top.get("rewards"),
        dones=top.get("dones"),
        obs=parts["obs"],
        next_obs=parts["next_obs"],
        datagen=datagen,
        phases=parts["phases"],
        attrs=dict(attrs),
        extras=parts["extras"],
        provenance=provenance,
    )


def flatten_episode(episode: Episode) -> dict[str, ArrayLike]:
    """Every array of an episode keyed by its path inside the demo group."""
    flat: dict[str, ArrayLike] = {"states": episode.states, "actions": episode.actions}
    for key in ("rewards", "dones"):
        if getattr(episode, key) is not None:
            flat[key] = getattr(episode, key)
    for prefix, group in (("obs", episode.obs), ("next_obs", episode.next_obs), ("phases", episode.phases)):
        flat.update({f"{prefix}/{k}": v for k, v in group.items()})
    if episode.datagen is not None:
        for key in DATAGEN_FIELDS:
            if getattr(episode.datagen, key) is not None:
                flat[f"datagen_info/{key}"] = getattr(episode.datagen, key)
        for key in DATAGEN_DICTS:
            flat.update({f"datagen_info/{key}/{k}": v for k, v in getattr(episode.datagen, key).items()})
    for rel, value in episode.extras.items():
        if classify(rel)[0] != "extras" or rel in flat:
            raise ValueError(f"demo {episode.name!r}: extra {rel!r} collides with a known key")
        flat[rel] = value
    return flat


def _read_masks(f: h5py.File) -> dict[str, list[str]]:
    mask = f.get("mask")
    if not isinstance(mask, h5py.Group):
        return {}
    return {k: decode_names(mask[k][()]) for k in mask if isinstance(mask[k], h5py.Dataset)}


def infer_meta(env_args: dict[str, Any], episodes: list[Episode]) -> EpisodeMeta:
    """Metadata for a plain robomimic file (no rocoda_meta): what its keys and env_args tell us."""
    first = episodes[0] if episodes else None
    obs = first.obs if first else {}
    cameras = tuple(k.removesuffix("_image") for k, v in obs.items() if is_image(k, v.shape))
    objects = sorted(first.datagen.object_poses) if first and first.datagen else []
    arms = sorted({m.group(1) for k in obs if (m := re.match(r"robot(\d+)_", k))}, key=int)
    arms = [f"robot{i}" for i in arms]
    arms = arms or ["robot0"]
    action_dim = int(first.actions.shape[1]) if first is not None and first.actions.ndim == 2 else 7
    if action_dim % len(arms):
        arms = arms[:1]
    delta = find_key(env_args, "control_delta")
    space = ActionSpace(
        kind="abs_eef" if delta is False else "delta_eef",
        arms=tuple(arms),
        dims_per_arm=action_dim // len(arms),
    )
    return EpisodeMeta(
        env_name=str(env_args.get("env_name", "")),
        env_args=env_args,
        entities=tuple(Entity(name, "object") for name in objects),
        cameras=cameras,
        action_space=space,
    )


def find_key(tree: Any, key: str) -> Any:
    """The first value stored under `key` anywhere in nested dicts / lists (controller configs nest)."""
    if isinstance(tree, dict):
        if key in tree:
            return tree[key]
        tree = list(tree.values())
    if isinstance(tree, list):
        for item in tree:
            found = find_key(item, key)
            if found is not None:
                return found
    return None


# --- writing --------------------------------------------------------------------------------------------


def write_robomimic(
    episodes: EpisodeSet, path: str | os.PathLike[str], *, compress_images: bool = True
) -> None:
    """Write `episodes` to `path` atomically: a killed run leaves either the old file or none, never half.

    Refuses (ValueError) to write over the file the set was read from or any file its arrays come from.
    """
    target = os.path.abspath(os.fspath(path))
    if not len(episodes):
        raise ValueError(
            f"refusing to write {target}: no episodes (a robomimic file needs at least one demo)"
        )
    _refuse_sources(episodes, target)
    for episode in episodes:
        _check_lengths(episode)
    directory, base = os.path.split(target)
    _check_free_space(episodes, directory, target)
    partial = os.path.join(directory, f".{base}.partial-{os.getpid()}-{secrets.token_hex(6)}")
    try:
        with h5py.File(partial, "w-") as f:
            _write_file(f, episodes, compress_images)
        _fsync(partial)
        h5cache.forget(target)  # a cached handle would keep serving the file being replaced
        os.replace(partial, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(partial)
        raise


# Per-file overhead of HDF5 metadata and the JSON attributes, beyond the arrays' bytes.
FILE_OVERHEAD_BYTES = 1 << 20


def _check_free_space(episodes: EpisodeSet, directory: str, target: str) -> None:
    """Refuse a write the disk cannot hold. HDF5 crashes the process (a segfault while closing the file)
    when the disk fills in the middle of a write, so the only clean failure is one before it starts. The
    arrays' uncompressed size bounds what the file takes."""
    need = FILE_OVERHEAD_BYTES
    for episode in episodes:
        for value in flatten_episode(episode).values():
            shape, dtype = getattr(value, "shape", ()), getattr(value, "dtype", np.dtype(np.float64))
            need += int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    try:
        st = os.statvfs(directory or ".")
    except OSError:
        return
    free = st.f_bavail * st.f_frsize
    if free < need:
        raise OSError(
            errno.ENOSPC,
            f"not enough free space to write {target}: about {need / 1e6:.1f} MB needed, {free / 1e6:.1f} MB "
            "free (No space left on device)",
        )


def source_paths(episodes: EpisodeSet) -> set[str]:
    """Every file the set's data was read from or still reads from."""
    paths = {episodes.path} if episodes.path else set()
    for episode in episodes:
        if episode.provenance.source_file:
            paths.add(episode.provenance.source_file)
        paths.update(v.path for v in flatten_episode(episode).values() if isinstance(v, LazyArray))
    return paths


def _refuse_sources(episodes: EpisodeSet, target: str) -> None:
    for source in source_paths(episodes):
        if _same_file(source, target):
            raise ValueError(f"refusing to write {target}: it is a source of these episodes ({source})")


def _same_file(a: str, b: str) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    with contextlib.suppress(OSError):
        return os.path.samefile(a, b)  # hard links
    return False


def _check_lengths(episode: Episode) -> None:
    """Every per-step array must have T rows, or the file would fail validation on read."""
    steps = len(episode)
    for rel, value in flatten_episode(episode).items():
        if classify(rel)[0] == "extras":
            continue  # extras need not be time-major
        rows = value.shape[0] if len(value.shape) else None
        if rows != steps:
            raise ValueError(
                f"demo {episode.name!r}: {rel} has {rows} rows, expected {steps} (len of actions)"
            )


def _write_file(f: h5py.File, episodes: EpisodeSet, compress_images: bool) -> None:
    _set_attrs(f.attrs, episodes.file_attrs)
    data = f.create_group("data")
    for episode in episodes:
        _write_demo(data, episode, compress_images)
    _set_attrs(data.attrs, {k: v for k, v in episodes.attrs.items() if k not in DATA_ATTRS})
    data.attrs["total"] = int(episodes.total_samples)
    data.attrs["env_args"] = json.dumps(episodes.meta.env_args, indent=4, default=_json_default)
    data.attrs["rocoda_meta"] = episodes.meta.to_json()
    for key, names in episodes.filter_keys.items():
        f.create_dataset(f"mask/{key}", data=np.array(names, dtype="S"))


def _write_demo(data: h5py.Group, episode: Episode, compress_images: bool) -> None:
    if not episode.name or "/" in episode.name or episode.name == ".":
        raise ValueError(f"demo name {episode.name!r} is not a valid HDF5 group name")
    group = data.create_group(episode.name)
    for rel, value in flatten_episode(episode).items():
        write_array(group, rel, value, compress_images=compress_images)
    if episode.datagen is not None:
        group.require_group("datagen_info")  # an empty datagen_info still says "annotated"
    _set_attrs(group.attrs, {k: v for k, v in episode.attrs.items() if k not in DEMO_ATTRS})
    old = episode.attrs.get("num_samples")
    group.attrs["num_samples"] = type(old)(len(episode)) if isinstance(old, np.integer) else len(episode)
    group.attrs["rocoda_provenance"] = episode.provenance.to_json()


def write_array(group: h5py.Group, rel: str, value: ArrayLike, *, compress_images: bool = True) -> None:
    """Create dataset `rel` under `group` with `value`'s exact shape and dtype.

    Camera frames (uint8, rank 4) are chunked one frame per chunk, so reading one frame reads one chunk.
    A LazyArray is copied COPY_ROWS rows at a time.
    """
    if not isinstance(value, LazyArray):
        value = np.asarray(value)
    shape, dtype = tuple(value.shape), np.dtype(value.dtype)
    options: dict[str, Any] = {}
    if dtype == np.uint8 and len(shape) == 4 and all(shape[1:]):
        options["chunks"] = (1, *shape[1:])
        if compress_images:
            options.update(compression="gzip", compression_opts=IMAGE_GZIP_LEVEL)
    h5_dtype = _h5_dtype(dtype)
    if isinstance(value, np.ndarray):
        group.create_dataset(rel, data=value, dtype=h5_dtype, **options)
        return
    ds = group.create_dataset(rel, shape=shape, dtype=h5_dtype, **options)
    if not shape:
        ds[()] = value[()]
        return
    for start in range(0, shape[0], COPY_ROWS):
        stop = min(start + COPY_ROWS, shape[0])
        ds[start:stop] = value[start:stop]


def _h5_dtype(dtype: np.dtype) -> Any:
    """Object arrays hold variable-length strings (that is all h5py reads them as)."""
    if dtype.kind == "O" and not h5py.check_string_dtype(dtype):
        return h5py.string_dtype()
    return dtype


def _set_attrs(attrs: h5py.AttributeManager, values: Mapping[str, Any]) -> None:
    for name, value in values.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "O":
            attrs.create(name, value, dtype=_h5_dtype(value.dtype))
        else:
            attrs[name] = value


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _fsync(path: str) -> None:
    """Flush the finished file to disk before it takes the final name."""
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())
