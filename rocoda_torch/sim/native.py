"""The torque-driven arms' control step in C (`osc_native.c`), compiled on first use.

In Python the operational-space law costs more than the physics it drives: tens of small numpy calls at
every 2 ms substep. `osc_native.c` runs a whole control step (every substep's mj_step1, law, mj_step2) in
one call, against the MuJoCo that is installed: its headers and shared library ship with the `mujoco`
wheel, so a C compiler (`$CC`, else `cc`) is all it needs. The library is built once per source, MuJoCo
version and platform into `<cache>/native/` (an atomic rename: concurrent processes never load half a
file), and loaded with ctypes. Without a compiler, or with `ROCODA_NATIVE=0`, the Python law in
`controller.py` (the reference; a test holds the two together) does the same work more slowly.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import mujoco

from ..paths import default_cache_root

SOURCE = Path(__file__).with_name("osc_native.c")
MAX_DOF = 16  # ROCODA_MAXDOF in the C file: larger arms take the Python law


class ArmStruct(ctypes.Structure):
    """`rocoda_arm` of osc_native.c: one torque-driven arm's indices, gains, goal and buffers."""

    _fields_ = [
        ("n", ctypes.c_int),
        ("site", ctypes.c_int),
        ("refresh", ctypes.c_int),
        ("joint_mode", ctypes.c_int),
        ("geared", ctypes.c_int),
        ("qadr", ctypes.c_void_p),
        ("dadr", ctypes.c_void_p),
        ("act", ctypes.c_void_p),
        ("tau_lo", ctypes.c_void_p),
        ("tau_hi", ctypes.c_void_p),
        ("gear", ctypes.c_void_p),
        ("q_rest", ctypes.c_void_p),
        ("goal_pos", ctypes.c_void_p),
        ("rot_error", ctypes.c_void_p),
        ("joint_goal", ctypes.c_void_p),
        ("kp", ctypes.c_double),
        ("null_kp", ctypes.c_double),
        ("vel_gain", ctypes.c_double),
        ("null_kd", ctypes.c_double),
        ("joint_kp", ctypes.c_double),
        ("law", ctypes.c_void_p),
        ("mass", ctypes.c_void_p),
        ("jac", ctypes.c_void_p),
    ]


def _mujoco_library() -> Path | None:
    here = Path(mujoco.__file__).parent
    found = sorted(here.glob("libmujoco.so*")) + sorted(here.glob("libmujoco*.dylib"))
    return found[0] if found else None


def _compile(target: Path) -> str | None:
    """Build the shared library at `target`; None when done, else why not (one line)."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    lib = _mujoco_library()
    include = Path(mujoco.__file__).parent / "include"
    if compiler is None:
        return "no C compiler found (set CC or install one, e.g. gcc)"
    if lib is None or not (include / "mujoco" / "mujoco.h").exists():
        return f"the mujoco package at {Path(mujoco.__file__).parent} ships no headers or shared library"
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=target.stem + ".", suffix=".tmp", dir=target.parent)
        os.close(fd)
    except OSError as err:
        return f"cannot write to {target.parent}: {err}"
    cmd = [compiler, "-O2", "-fPIC", "-shared", "-std=c99", f"-I{include}", str(SOURCE), str(lib), "-lm"]
    cmd += ["-o", tmp]
    if sys.platform != "darwin":
        cmd.insert(-2, f"-Wl,-rpath,{lib.parent}")
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            last = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else f"exit {done.returncode}"
            return f"{compiler} failed: {last}"
        os.replace(tmp, target)  # atomic: another process sees the old name or a whole library
        return None
    except (OSError, subprocess.TimeoutExpired) as err:
        return f"{compiler} could not run: {err}"
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled control step, or None (the Python law then runs; a warning says why, once)."""
    if os.environ.get("ROCODA_NATIVE", "1") == "0":
        return None
    digest = hashlib.sha256(
        SOURCE.read_bytes() + f"|{mujoco.__version__}|{sys.platform}|{platform.machine()}".encode()
    ).hexdigest()[:16]
    target = default_cache_root() / "native" / f"osc-{digest}.so"
    if not target.exists():
        why = _compile(target)
        if why is not None:
            warnings.warn(
                f"rocoda_torch: the compiled torque controller is not available ({why}); torque-driven "
                f"arms use the Python law, the same torques, slower",
                RuntimeWarning,
                stacklevel=2,
            )
            return None
    lib = ctypes.CDLL(str(target))
    arm_p = ctypes.POINTER(ArmStruct)
    lib.rocoda_torque_substeps.argtypes = [
        ctypes.c_void_p,
        ctypes.c_void_p,
        arm_p,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_void_p,
    ]
    lib.rocoda_torque_substeps.restype = ctypes.c_int
    lib.rocoda_law_matrix.argtypes = [ctypes.c_void_p, ctypes.c_void_p, arm_p]
    lib.rocoda_law_matrix.restype = ctypes.c_int
    return lib


def enabled() -> bool:
    return library() is not None
