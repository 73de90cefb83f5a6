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


def free_bodies(model) -> set[int]:
    """Bodies with a free joint: the objects that can be pushed, picked and dropped."""
    return {
        b
        for b in range(model.nbody)
        if model.body_jntnum[b] and model.jnt_type[model.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE
    }


def contacts_at(model, data, state) -> list[tuple[int, int]]:
    """(geom, geom) pairs in contact at a flat state, each pair once, from a plain `mj_forward`."""
    data.qpos[:] = state[1 : 1 + model.nq]
    data.qvel[:] = state[1 + model.nq :]
    mujoco.mj_forward(model, data)
    return [(int(c.geom1), int(c.geom2)) for c in data.contact[: data.ncon]]


def arm_object_contacts(model, data, state, arm_root: int) -> set[tuple[int, int]]:
    """(arm geom, object body) pairs in contact at a flat state."""
    free = free_bodies(model)
    out = set()
    for g1, g2 in contacts_at(model, data, state):
        for g, other in ((g1, g2), (g2, g1)):
            if model.body_rootid[model.geom_bodyid[g]] == arm_root and model.geom_bodyid[other] in free:
                out.add((g, int(model.geom_bodyid[other])))
    return out


def acted_on(model, data, state, arm_root: int) -> set[int]:
    """Objects the arm touches at a flat state, and the objects touching those."""
    free = free_bodies(model)
    touched = {b for _, b in arm_object_contacts(model, data, state, arm_root)}
    pairs = set()
    for g1, g2 in contacts_at(model, data, state):
        b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
        pairs |= {(b1, b2), (b2, b1)}
    return touched | {b for a, b in pairs if a in touched and b in free}
