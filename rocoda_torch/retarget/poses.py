"""Pose-path geometry for retargeting: object-frame transforms of end-effector paths and the interpolation
segment that bridges the arm into a transformed path (positions linear, rotations slerp)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytorch_kinematics.transforms as pkt
import torch

from ..geometry import invert, matrix_to_quat, pose_matrices


def object_transform(T_obj_new: np.ndarray, T_obj_src: np.ndarray) -> np.ndarray:
    """The rigid motion that takes the source object pose to the new one: T_obj_new @ T_obj_src^-1."""
    return np.asarray(T_obj_new) @ invert(T_obj_src)


def _cube_rotations() -> np.ndarray:
    """The 24 rotations that map a cube onto itself (signed permutation matrices with determinant +1)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.array(out)


CUBE_ROTATIONS = _cube_rotations()
CUBE = "cube"  # symmetry label for objects that look the same under all 24 rotations of a cube


def symmetric_transform(
    T_obj_new: np.ndarray, T_obj_src: np.ndarray, symmetry: int | str | None, *, upright: bool = False
) -> np.ndarray:
    """`object_transform` for an object that looks the same under some rotations: of the equivalent source
    poses, the one needing the least rotation. `symmetry`: n for n-fold about the object's z axis, 0 for
    any angle about it, "cube" for the 24 rotations of a cube, None for none. Without this a cube turned by
    80 degrees would swing the whole grasp path by 80 degrees instead of -10. `upright` keeps only the turn
    about the vertical (see `keep_upright`)."""
    if symmetry is None or symmetry == 1:
        T = object_transform(T_obj_new, T_obj_src)
        return keep_upright(T, T_obj_src[:3, 3]) if upright else T
    rel = invert(T_obj_src) @ T_obj_new  # the new pose seen from the source object's frame
    if symmetry == CUBE:
        candidates = CUBE_ROTATIONS
    else:
        # The turn about z that leaves the least residual rotation maximises trace(Rz(a)^T rel), which is
        # cos(a - best) times a constant: `best` in closed form (any angle), else the nearest n-fold turn.
        R = rel[:3, :3]
        best = math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
        step = 2 * math.pi / symmetry if symmetry else 0.0
        turns = [best] if symmetry == 0 else [step * k for k in range(symmetry)]
        candidates = np.array(
            [[[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0, 0, 1.0]] for a in turns]
        )
    # Residual rotation left after each candidate: the smallest angle wins (largest trace).
    traces = np.einsum("kij,ij->k", candidates, rel[:3, :3])
    best = candidates[int(np.argmax(traces))]
    S = np.eye(4)
    S[:3, :3] = best
    T = object_transform(T_obj_new, T_obj_src @ S)
    return keep_upright(T, T_obj_src[:3, 3]) if upright else T


def keep_upright(T: np.ndarray, p_src: np.ndarray) -> np.ndarray:
    """`T` reduced to a turn about the world's vertical, still taking the source object's origin `p_src`
    where T takes it. For objects that stand upright a measured tilt is noise (a held object sagging in the
    fingers) that the full rotation would turn into a tilted approach of the whole path."""
    R = T[:3, :3]
    yaw = math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.eye(4)
    out[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    out[:3, 3] = T[:3, :3] @ p_src + T[:3, 3] - out[:3, :3] @ p_src
    return out


def transform_path(T: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Apply a world-frame rigid motion to (N, 4, 4) poses: each becomes T @ pose, so every pose keeps its
    relation to the moved object (MimicGen's T_obj_new T_obj_src^-1 T_eef_src(t))."""
    return np.einsum("ij,njk->nik", np.asarray(T), np.asarray(poses))


def interpolate(start: np.ndarray, end: np.ndarray, steps: int) -> np.ndarray:
    """`steps` poses from just after `start` to `end` inclusive: positions linear, rotations slerp."""
    if steps <= 0:
        return np.zeros((0, 4, 4))
    alphas = np.arange(1, steps + 1, dtype=np.float64) / steps
    pos = start[:3, 3][None] + alphas[:, None] * (end[:3, 3] - start[:3, 3])[None]
    q0 = torch.as_tensor(matrix_to_quat(start[:3, :3]))
    q1 = torch.as_tensor(matrix_to_quat(end[:3, :3]))
    if float(torch.dot(q0, q1)) < 0:  # take the short way round
        q1 = -q1
    n = len(alphas)
    if float(torch.dot(q0, q1)) > 1.0 - 1e-6:  # nearly the same rotation: slerp would divide by ~sin(0)
        lerp = q0.numpy()[None] + alphas[:, None] * (q1 - q0).numpy()[None]
        quats = lerp / np.linalg.norm(lerp, axis=1, keepdims=True)
    else:
        quats = pkt.quaternion_slerp(q0.repeat(n, 1), q1.repeat(n, 1), torch.as_tensor(alphas)).numpy()
    return pose_matrices(pos, quats)


def pose_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(metres, radians) between two poses."""
    dp = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return dp, float(math.acos(max(-1.0, min(1.0, cos))))


def bridge_steps(a: np.ndarray, b: np.ndarray, minimum: int, speed: float, rot_speed: float) -> int:
    """How many interpolation steps bridge a to b: at least `minimum`, and slow enough that no step moves
    more than `speed` metres or `rot_speed` radians (a long bridge in MimicGen's fixed 5 steps would fling a
    held object)."""
    dp, dr = pose_distance(a, b)
    return max(minimum, math.ceil(dp / speed), math.ceil(dr / rot_speed))
