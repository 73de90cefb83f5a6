"""Batched forward and inverse kinematics of an arm with pytorch-kinematics, in world coordinates.

The closed-loop controller uses MuJoCo's Jacobian (microseconds per step); this module is for many poses
at once: recovering end-effector paths from joint-space datasets and turning retargeted end-effector
paths into joint positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytorch_kinematics as pk
import torch

from .panda import JOINT_LIMITS, READY_Q, arm_urdf


@dataclass
class IKResult:
    q: np.ndarray  # (N, 7) joint positions
    converged: np.ndarray  # (N,) bool
    pos_error: np.ndarray  # (N,) metres
    rot_error: np.ndarray  # (N,) radians


class ArmKinematics:
    """FK/IK of one arm whose base sits at `base_pose` (4x4, world)."""

    def __init__(self, base_pose: np.ndarray | None = None, *, dtype: torch.dtype = torch.float64) -> None:
        self.dtype = dtype
        self.chain = pk.build_serial_chain_from_urdf(arm_urdf(), "tcp").to(dtype=dtype)
        self.base = np.eye(4) if base_pose is None else np.asarray(base_pose, dtype=np.float64)
        self._base_inv = np.linalg.inv(self.base)
        self.limits = torch.tensor(JOINT_LIMITS, dtype=dtype)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(N, 7) joint positions -> (N, 4, 4) world poses of the fingertip point."""
        q = torch.as_tensor(np.atleast_2d(q), dtype=self.dtype)
        local = self.chain.forward_kinematics(q).get_matrix().cpu().numpy()
        return self.base @ local

    def ik(
        self,
        goals: np.ndarray,
        rng: np.random.Generator,
        *,
        initial: np.ndarray | None = None,
        iterations: int = 40,
        num_retries: int = 8,
        pos_tolerance: float = 1e-3,
        rot_tolerance: float = 1e-2,
    ) -> IKResult:
        """Joint positions reaching each of `goals` (N, 4, 4, world).

        Each goal starts from its own row of `initial` (N, 7) (the ready pose if None): along a path, the
        previous solution, which keeps consecutive solutions on one branch. Goals that do not converge from
        there are retried by pytorch-kinematics' PseudoInverseIK from `num_retries` starts drawn from `rng`
        (never torch's global RNG).
        """
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 4, 4)
        n = len(goals)
        q0 = (
            np.tile(READY_Q, (n, 1))
            if initial is None
            else np.asarray(initial, dtype=np.float64).reshape(n, 7)
        )
        local = torch.as_tensor(self._base_inv @ goals, dtype=self.dtype)
        q, pos_err, rot_err = self._damped_least_squares(
            local, torch.as_tensor(q0, dtype=self.dtype), iterations
        )
        converged = (pos_err < pos_tolerance) & (rot_err < rot_tolerance)
        todo = np.flatnonzero(~converged.numpy())
        if len(todo) and num_retries > 0:
            lo, hi = self.limits[:, 0].numpy(), self.limits[:, 1].numpy()
            starts = np.concatenate((np.asarray(READY_Q)[None], rng.uniform(lo, hi, size=(num_retries, 7))))
            solver = pk.PseudoInverseIK(
                self.chain,
                retry_configs=torch.as_tensor(starts, dtype=self.dtype),
                joint_limits=self.limits,
                max_iterations=max(iterations, 50),
                pos_tolerance=pos_tolerance,
                rot_tolerance=rot_tolerance,
                early_stopping_any_converged=True,
            )
            sol = solver.solve(pk.Transform3d(matrix=local[todo], dtype=self.dtype))
            # Of each goal's retries, the converged one nearest its own start wins.
            dist = torch.linalg.norm(
                sol.solutions - torch.as_tensor(q0[todo], dtype=self.dtype)[:, None], dim=-1
            )
            score = torch.where(sol.converged, dist, dist + 1e6 * (sol.err_pos + sol.err_rot) + 1e3)
            best = score.argmin(dim=1)
            rows = torch.arange(len(todo))
            q[todo] = sol.solutions[rows, best]
            pos_err[todo] = sol.err_pos[rows, best]
            rot_err[todo] = sol.err_rot[rows, best]
            converged = (pos_err < pos_tolerance) & (rot_err < rot_tolerance)
        return IKResult(q.numpy(), converged.numpy(), pos_err.numpy(), rot_err.numpy())

    def _damped_least_squares(
        self, goals: torch.Tensor, q: torch.Tensor, iterations: int, damping: float = 1e-2
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Batched DLS from per-goal starts, inside the joint limits; errors in the base frame."""
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        eye = torch.eye(6, dtype=self.dtype)
        for step in range(iterations + 1):
            J, T = self.chain.jacobian(q, ret_eef_pose=True)  # (N, 6, 7) and (N, 4, 4), base frame
            pos_err = goals[:, :3, 3] - T[:, :3, 3]
            rot_err = pk.matrix_to_axis_angle(goals[:, :3, :3] @ T[:, :3, :3].transpose(1, 2))
            err = torch.cat((pos_err, rot_err), dim=1)
            if step == iterations:  # the last pass only measures the error
                break
            JJt = J @ J.transpose(1, 2) + damping**2 * eye
            dq = (J.transpose(1, 2) @ torch.linalg.solve(JJt, err.unsqueeze(-1))).squeeze(-1)
            q = torch.minimum(torch.maximum(q + dq, lo), hi)
        return q, pos_err.norm(dim=1), rot_err.norm(dim=1)
