"""Poses read straight from a flat `[time, qpos, qvel]` state with numpy: the tests' own, independent of
the library's Scene, so that a task's success can be judged without its predicates."""

from __future__ import annotations

import mujoco
import numpy as np


def rotation_wxyz(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def free_joint_address(model, body: str) -> int:
    j = model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)]
    return int(model.jnt_qposadr[j])


def body_pose(model, qpos, body: str) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation matrix) of a free-jointed body from qpos."""
    a = free_joint_address(model, body)
    return qpos[a : a + 3].copy(), rotation_wxyz(qpos[a + 3 : a + 7])
