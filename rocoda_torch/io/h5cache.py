"""Per-process, read-only HDF5 handles, so lazy arrays survive fork and spawn into DataLoader workers."""

from __future__ import annotations

import os

import h5py
import numpy as np

_handles: dict[tuple[int, str], h5py.File] = {}


def open_readonly(path: str) -> h5py.File:
    """A read-only handle to `path` owned by the calling process (a forked child opens its own)."""
    key = (os.getpid(), os.path.realpath(path))
    handle = _handles.get(key)
    if handle is None or not handle.id.valid:
        handle = h5py.File(path, "r")
        _handles[key] = handle
    return handle


def close_all() -> None:
    """Close this process's handles (e.g. before the file is replaced)."""
    for key in [k for k in _handles if k[0] == os.getpid()]:
        handle = _handles.pop(key)
        if handle.id.valid:
            handle.close()


def forget(path: str) -> None:
    """Close this process's handle to `path`, if any, so the next read sees a file that replaced it."""
    handle = _handles.pop((os.getpid(), os.path.realpath(path)), None)
    if handle is not None and handle.id.valid:
        handle.close()


def read_rows(dataset: h5py.Dataset, rows) -> np.ndarray:
    """`dataset[rows]` for any row indices (repeats and any order allowed), fast where the dataset is
    stored one uncompressed row per chunk (the frame cache): h5py's fancy indexing costs ~4 ms a row there,
    reading each row's chunk directly ~50 us."""
    rows = np.asarray(rows, dtype=np.int64)
    row_shape = dataset.shape[1:]
    one_row_chunks = dataset.chunks == (1, *row_shape) and not dataset.compression and not dataset.shuffle
    if not one_row_chunks or dataset.fletcher32 or dataset.scaleoffset is not None:
        unique, inverse = np.unique(rows, return_inverse=True)  # h5py reads increasing, distinct rows
        return dataset[unique][inverse]
    out = np.empty((len(rows), *row_shape), dataset.dtype)
    origin = (0,) * len(row_shape)
    for j, r in enumerate(rows):
        if not 0 <= r < dataset.shape[0]:
            raise IndexError(f"row {r} is outside {dataset.name} of {dataset.shape[0]} rows")
        mask, data = dataset.id.read_direct_chunk((int(r), *origin))
        if mask:  # a filter was applied to this chunk after all: let h5py decode it
            out[j] = dataset[int(r)]
        else:
            out[j] = np.frombuffer(data, dataset.dtype).reshape(row_shape)
    return out
