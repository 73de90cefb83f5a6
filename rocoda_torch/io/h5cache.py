"""Per-process, read-only HDF5 handles, so lazy arrays survive fork and spawn into DataLoader workers."""

from __future__ import annotations

import os

import h5py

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
