"""Batched SE(3) helpers on numpy arrays, computed with pytorch_kinematics.transforms (quaternions wxyz).

Used wherever many poses are converted at once (trajectories, datasets); the per-step control loop uses
MuJoCo's own routines instead (see sim/controller.py).
"""

from __future__ import annotations

import numpy as np
import pytorch_kinematics.transforms as pkt
import torch


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def pose_matrices(pos: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 3) positions and (..., 4) unit quaternions -> (..., 4, 4) homogeneous matrices."""
    pos, quat = np.asarray(pos, dtype=np.float64), np.asarray(quat_wxyz, dtype=np.float64)
    out = np.zeros((*pos.shape[:-1], 4, 4))
    out[..., :3, :3] = pkt.quaternion_to_matrix(_t(quat)).numpy()
    out[..., :3, 3] = pos
    out[..., 3, 3] = 1.0
    return out


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) quaternions wxyz with w >= 0."""
    return pkt.standardize_quaternion(pkt.matrix_to_quaternion(_t(R))).numpy()


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    return pkt.matrix_to_axis_angle(_t(R)).numpy()


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    rotvec = _t(rotvec)
    return pkt.quaternion_to_matrix(pkt.axis_angle_to_quaternion(rotvec)).numpy()


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms (R^T, -R^T p)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
