"""Checks that a robomimic / MimicGen HDF5 file is well formed, with one-line errors a user can act on.

Every problem is reported as a `DatasetError` naming the file, the key inside it, what was expected and
what was found. Low-dimensional arrays are read in full; image datasets are never read (only their shape
and dtype are looked at), so validating a file of camera frames larger than RAM stays cheap.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Any

import h5py
import numpy as np

from ..episodes import EpisodeMeta, Provenance, demo_sort_key

TOL = 1e-3  # tolerance on quaternion norms and on rotation orthonormality
DATAGEN_POSES = ("eef_pose", "target_pose")


class DatasetError(ValueError):
    """A malformed dataset file: `file`, then where (`demo`, `key`), what was `expected`, what was `got`."""

    def __init__(self, file: str, demo: str | None, key: str | None, expected: str, got: str) -> None:
        self.file, self.demo, self.key, self.expected, self.got = str(file), demo, key, expected, got
        super().__init__(str(self))

    @property
    def location(self) -> str:
        """The HDF5 path of the offending object, e.g. 'data/demo_3/actions' (empty for the whole file)."""
        if self.demo is not None:
            return f"data/{self.demo}/{self.key}" if self.key else f"data/{self.demo}"
        return self.key or ""

    def __str__(self) -> str:
        parts = [self.file, self.location, f"expected {self.expected}, got {self.got}"]
        return ": ".join(p for p in parts if p)

    def __reduce__(self) -> tuple[Any, ...]:
        # Exceptions pickle their args by default; ours has five fields.
        return (DatasetError, (self.file, self.demo, self.key, self.expected, self.got))


def open_hdf5(path: str | os.PathLike[str]) -> h5py.File:
    """Open `path` read-only, turning 'missing', 'not HDF5' and 'truncated' into a DatasetError."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(path, None, None, "an existing HDF5 file", "no such file")
    if os.path.isdir(path):
        raise DatasetError(path, None, None, "an HDF5 file", "a directory")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(path, None, None, "an HDF5 file", _first_line(exc)) from None


def validate_robomimic(path: str | os.PathLike[str]) -> None:
    """Raise the first problem found in the file at `path`, or return if there is none."""
    with open_hdf5(path) as f:
        raise_first(iter_problems(f, os.fspath(path)))


def raise_first(problems: Iterator[DatasetError]) -> None:
    for problem in problems:
        raise problem


def iter_problems(f: h5py.File, path: str) -> Iterator[DatasetError]:
    """Every problem in an open file, in a stable order (file structure, then demos in numeric order)."""
    try:
        yield from _file_problems(f, path)
    except OSError as exc:  # a damaged dataset inside an intact superblock
        yield DatasetError(path, None, None, "a readable HDF5 file", _first_line(exc))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _file_problems(f: h5py.File, path: str) -> Iterator[DatasetError]:
    data = f.get("data")
    if not isinstance(data, h5py.Group):
        got = "a dataset" if data is not None else f"top-level keys {sorted(f.keys())}"
        yield DatasetError(path, None, "data", "a 'data' group", got)
        return
    demos = sorted(data.keys(), key=demo_sort_key)
    for name in demos:
        if not isinstance(data[name], h5py.Group):
            yield DatasetError(path, name, None, "a demo group", "a dataset")
    demos = [n for n in demos if isinstance(data[n], h5py.Group)]
    if not demos:
        yield DatasetError(path, None, "data", "at least one demo group", "none")
        return
    for name in demos:
        yield from _demo_problems(path, name, data[name])
    yield from _total_problems(path, data, demos)
    yield from _mask_problems(path, f, set(demos))
    yield from _json_attr_problems(path, data)


def _total_problems(path: str, data: h5py.Group, demos: list[str]) -> Iterator[DatasetError]:
    if "total" not in data.attrs:
        return
    counted = sum(
        int(data[n].attrs.get("num_samples", _rows(data[n].get("states", data[n].get("actions")))))
        for n in demos
    )
    total = data.attrs["total"]
    if np.ndim(total) != 0 or int(total) != counted:
        yield DatasetError(path, None, "data.attrs[total]", f"{counted} (the sum of num_samples)", str(total))


def _mask_problems(path: str, f: h5py.File, demos: set[str]) -> Iterator[DatasetError]:
    mask = f.get("mask")
    if mask is None:
        return
    if not isinstance(mask, h5py.Group):
        yield DatasetError(path, None, "mask", "a group of filter keys", "a dataset")
        return
    for key in sorted(mask.keys()):
        entry = mask[key]
        if not isinstance(entry, h5py.Dataset) or entry.ndim != 1:
            yield DatasetError(path, None, f"mask/{key}", "a 1-D dataset of demo names", _describe(entry))
            continue
        names = decode_names(entry[()])
        unknown = [n for n in names if n not in demos]
        if unknown:
            yield DatasetError(path, None, f"mask/{key}", "names of demos in data/", f"{', '.join(unknown)}")


def _json_attr_problems(path: str, data: h5py.Group) -> Iterator[DatasetError]:
    parsers = {"env_args": json.loads, "rocoda_meta": EpisodeMeta.from_json}
    for attr, parse in parsers.items():
        if attr in data.attrs:
            problem = _parse_problem(parse, data.attrs[attr])
            if problem:
                yield DatasetError(path, None, f"data.attrs[{attr}]", problem[0], problem[1])


def _parse_problem(parse: Any, value: Any) -> tuple[str, str] | None:
    """(expected, got) if `value` is not a JSON string that `parse` accepts, else None."""
    try:
        parse(_as_str(value))
    except (ValueError, TypeError, KeyError) as exc:
        return "a JSON string of the right fields", f"{type(exc).__name__}: {_first_line(exc)}"
    return None


def decode_names(values: Any) -> list[str]:
    """Demo names stored in a mask dataset (fixed-length bytes in robomimic, sometimes str)."""
    return [_as_str(v) for v in np.asarray(values).tolist()]


def _as_str(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, (bytes, np.bytes_)) else str(value)


def _rows(ds: Any) -> int:
    return int(ds.shape[0]) if isinstance(ds, h5py.Dataset) and ds.ndim >= 1 else 0


def _describe(obj: Any) -> str:
    if isinstance(obj, h5py.Dataset):
        return f"a dataset of shape {obj.shape} and dtype {obj.dtype}"
    return "a group" if isinstance(obj, h5py.Group) else "nothing"


# --- one demo -------------------------------------------------------------------------------------------


class _Demo:
    """The file, demo name and group being checked, so each check only states what it tests."""

    def __init__(self, path: str, name: str, group: h5py.Group) -> None:
        self.path, self.name, self.group = path, name, group
        # Files of real robots have no simulator states: their actions set the number of steps.
        self.ref = "states" if "states" in group else "actions"

    def error(self, key: str, expected: str, got: str) -> DatasetError:
        return DatasetError(self.path, self.name, key, expected, got)


def _demo_problems(path: str, name: str, group: h5py.Group) -> Iterator[DatasetError]:
    demo = _Demo(path, name, group)
    present = ("states", "actions") if "states" in group else ("actions",)
    for key in present:
        ds = group.get(key)
        if not isinstance(ds, h5py.Dataset):
            yield demo.error(key, f"a dataset named '{key}'", "none" if ds is None else "a group")
            return
    actions = group["actions"]
    states = group["states"] if "states" in group else actions
    for key in present:
        ds = group[key]
        if ds.ndim != 2:
            yield demo.error(key, "rank 2 (T, D)", f"rank {ds.ndim} with shape {ds.shape}")
            return
        if not np.issubdtype(ds.dtype, np.floating):
            yield demo.error(key, "a floating-point dtype", str(ds.dtype))
            return
    steps = states.shape[0]
    if actions.shape[0] != steps:
        yield demo.error("actions", f"{steps} rows to match {demo.ref}", str(actions.shape[0]))
    if "num_samples" in group.attrs and int(group.attrs["num_samples"]) != steps:
        yield demo.error(
            "attrs[num_samples]", f"{steps} to match {demo.ref} rows", str(group.attrs["num_samples"])
        )
    for key in ("rewards", "dones"):
        if key in group:
            yield from _check_vector(demo, key, group[key], steps)
    for key in present:
        yield from _check_finite(demo, key, group[key][()])
    for obs_group in ("obs", "next_obs"):
        if obs_group in group:
            yield from _check_obs_group(demo, obs_group, group[obs_group], steps)
    if "datagen_info" in group:
        yield from _check_datagen(demo, group["datagen_info"], steps)
    if "phases" in group:
        yield from _check_phases(demo, group["phases"], steps)
    if "rocoda_provenance" in group.attrs:
        problem = _parse_problem(Provenance.from_json, group.attrs["rocoda_provenance"])
        if problem:
            yield demo.error("attrs[rocoda_provenance]", *problem)


def _check_vector(demo: _Demo, key: str, ds: Any, steps: int) -> Iterator[DatasetError]:
    """A (T,) per-step signal: rewards, dones, subtask signals, phases."""
    if not isinstance(ds, h5py.Dataset):
        yield demo.error(key, "a dataset", "a group")
    elif ds.ndim != 1:
        yield demo.error(key, "rank 1 (T,)", f"rank {ds.ndim} with shape {ds.shape}")
    elif ds.shape[0] != steps:
        yield demo.error(key, f"{steps} rows to match {demo.ref}", str(ds.shape[0]))
    elif not (np.issubdtype(ds.dtype, np.number) or ds.dtype == np.bool_):
        yield demo.error(key, "a numeric dtype", str(ds.dtype))
    else:
        yield from _check_finite(demo, key, ds[()])


def _check_finite(demo: _Demo, key: str, values: np.ndarray) -> Iterator[DatasetError]:
    if not np.issubdtype(values.dtype, np.floating):
        return
    bad = ~np.isfinite(values)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        yield demo.error(key, "finite values", f"{values[index]} at index {index}")


def is_image(key: str, shape: tuple[int, ...]) -> bool:
    """Rank-4 observations are camera frames (T, H, W, C); '_depth' maps among them are float, not uint8."""
    return len(shape) == 4 and not key.endswith("_depth")


def _check_obs_group(demo: _Demo, prefix: str, group: Any, steps: int) -> Iterator[DatasetError]:
    if not isinstance(group, h5py.Group):
        yield demo.error(prefix, "a group of observations", "a dataset")
        return
    for name in sorted(group.keys()):
        ds, key = group[name], f"{prefix}/{name}"
        if not isinstance(ds, h5py.Dataset):
            continue  # nested groups are kept as extras; robomimic never writes them
        yield from _check_obs(demo, key, name, ds, steps)


def _check_obs(demo: _Demo, key: str, name: str, ds: h5py.Dataset, steps: int) -> Iterator[DatasetError]:
    if ds.ndim == 0 or ds.shape[0] != steps:
        got = str(ds.shape[0]) if ds.ndim else "a scalar"
        yield demo.error(key, f"{steps} rows to match {demo.ref}", got)
        return
    if name.endswith("_image") and ds.ndim != 4:
        yield demo.error(key, "rank 4 (T, H, W, C) for an image", f"rank {ds.ndim} with shape {ds.shape}")
        return
    if is_image(name, ds.shape):
        if ds.dtype != np.uint8:
            yield demo.error(key, "dtype uint8 for an image (T, H, W, C)", str(ds.dtype))
        return  # never read frames
    if ds.ndim > 2:
        return  # e.g. point clouds: possibly large, not low-dim
    values = ds[()]
    yield from _check_finite(demo, key, values)
    if name.endswith("quat"):
        yield from _check_quaternions(demo, key, values)


def _check_quaternions(demo: _Demo, key: str, quats: np.ndarray) -> Iterator[DatasetError]:
    if quats.ndim != 2 or quats.shape[-1] != 4:
        yield demo.error(key, "quaternions of shape (T, 4)", f"shape {quats.shape}")
        return
    norms = np.linalg.norm(quats.astype(np.float64), axis=-1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > TOL)
    if bad.size:
        row = int(bad[0])
        yield demo.error(
            key, f"unit quaternions (norm within {TOL} of 1)", f"norm {norms[row]:.6g} at row {row}"
        )


def _check_datagen(demo: _Demo, group: Any, steps: int) -> Iterator[DatasetError]:
    if not isinstance(group, h5py.Group):
        yield demo.error("datagen_info", "a group", "a dataset")
        return
    for name in DATAGEN_POSES:
        if name in group:
            yield from _check_poses(demo, f"datagen_info/{name}", group[name], steps, ranks=(3, 4))
    for name, ds in _members(group, "object_poses"):
        yield from _check_poses(demo, f"datagen_info/object_poses/{name}", ds, steps, ranks=(3,))
    if "gripper_action" in group:
        yield from _check_rows(demo, "datagen_info/gripper_action", group["gripper_action"], steps)
    for name, ds in _members(group, "subtask_term_signals"):
        yield from _check_vector(demo, f"datagen_info/subtask_term_signals/{name}", ds, steps)


def _members(group: h5py.Group, name: str) -> Iterator[tuple[str, Any]]:
    sub = group.get(name)
    if isinstance(sub, h5py.Group):
        for key in sorted(sub.keys()):
            yield key, sub[key]


def _check_rows(demo: _Demo, key: str, ds: Any, steps: int) -> Iterator[DatasetError]:
    if not isinstance(ds, h5py.Dataset) or ds.ndim == 0:
        yield demo.error(key, "a (T, ...) dataset", _describe(ds))
    elif ds.shape[0] != steps:
        yield demo.error(key, f"{steps} rows to match {demo.ref}", str(ds.shape[0]))
    else:
        yield from _check_finite(demo, key, ds[()])


def _check_poses(
    demo: _Demo, key: str, ds: Any, steps: int, ranks: tuple[int, ...]
) -> Iterator[DatasetError]:
    if not isinstance(ds, h5py.Dataset):
        yield demo.error(key, "a dataset of 4x4 poses", "a group")
        return
    wanted = " or ".join(("(T, 4, 4)", "(T, n_arms, 4, 4)")[r - 3] for r in ranks)
    if ds.ndim not in ranks or ds.shape[-2:] != (4, 4):
        yield demo.error(key, f"poses of shape {wanted}", f"shape {ds.shape}")
        return
    if ds.shape[0] != steps:
        yield demo.error(key, f"{steps} rows to match {demo.ref}", str(ds.shape[0]))
        return
    poses = ds[()]
    if not np.issubdtype(poses.dtype, np.floating):
        yield demo.error(key, "a floating-point dtype", str(poses.dtype))
        return
    finite = list(_check_finite(demo, key, poses))
    if finite:
        yield from finite
        return
    yield from _check_rigid(demo, key, poses.astype(np.float64).reshape(-1, 4, 4))


def _check_rigid(demo: _Demo, key: str, poses: np.ndarray) -> Iterator[DatasetError]:
    """Homogeneous rigid transforms: last row [0, 0, 0, 1] and a proper rotation block."""
    last_row_err = np.abs(poses[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    bad = np.flatnonzero(last_row_err > TOL)
    if bad.size:
        row = int(bad[0])
        yield demo.error(key, "last row [0, 0, 0, 1]", f"{poses[row, 3].tolist()} at pose {row}")
        return
    rot = poses[:, :3, :3]
    gram_err = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(-2, -1))
    det = np.linalg.det(rot)
    bad = np.flatnonzero((gram_err > TOL) | (det < 0))
    if bad.size:
        row = int(bad[0])
        got = f"|R^T R - I| = {gram_err[row]:.3g}, det {det[row]:.4g} at pose {row}"
        yield demo.error(key, f"an orthonormal rotation block with det +1 (within {TOL})", got)


def _check_phases(demo: _Demo, group: Any, steps: int) -> Iterator[DatasetError]:
    if not isinstance(group, h5py.Group):
        yield demo.error("phases", "a group of per-arm phase indices", "a dataset")
        return
    for name in sorted(group.keys()):
        ds, key = group[name], f"phases/{name}"
        if isinstance(ds, h5py.Dataset) and ds.ndim == 1 and not np.issubdtype(ds.dtype, np.integer):
            yield demo.error(key, "an integer dtype", str(ds.dtype))
        else:
            yield from _check_vector(demo, key, ds, steps)
