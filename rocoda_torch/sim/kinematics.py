"""Batched forward and inverse kinematics of an arm with pytorch-kinematics, in world coordinates.

The closed-loop controller uses MuJoCo's Jacobian (microseconds per step); this module is for many poses
at once: recovering end-effector paths from joint-space datasets and turning retargeted end-effector
paths into joint positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch

from .arms import ArmSpec


@dataclass
class IKResult:
    q: np.ndarray  # (N, dof) joint positions
    converged: np.ndarray  # (N,) bool
    pos_error: np.ndarray  # (N,) metres
    rot_error: np.ndarray  # (N,) radians


class ArmKinematics:
    """FK/IK of one arm of a MuJoCo model, in world coordinates.

    The chain is read from the compiled model (body frames, joint positions and axes from the arm's base
    body to its tool site) and handed to pytorch-kinematics as URDF, because pytorch-kinematics 0.10's MJCF
    parser does not accept the joint-type enums of mujoco 4. Any serial arm with one hinge or slide joint
    per body works: the built-in Panda and robosuite's arms alike.
    """

    def __init__(self, model: mujoco.MjModel, spec: ArmSpec, *, dtype: torch.dtype = torch.float64) -> None:
        self.dtype = dtype
        self.spec = spec
        self.dof = spec.dof
        self.chain = pk.build_serial_chain_from_urdf(chain_urdf(model, spec), "tcp").to(dtype=dtype)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec.base)
        self.base = np.eye(4)
        self.base[:3, :3] = data.xmat[b].reshape(3, 3)
        self.base[:3, 3] = data.xpos[b]
        self._base_inv = np.linalg.inv(self.base)
        self.limits = torch.tensor(spec.limits, dtype=dtype)
        self.ready = np.asarray(spec.ready, dtype=np.float64)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(N, dof) joint positions -> (N, 4, 4) world poses of the fingertip point."""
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

        Each goal starts from its own row of `initial` (N, dof) (the ready pose if None): along a path, the
        previous solution, which keeps consecutive solutions on one branch. Goals that do not converge from
        there are retried by pytorch-kinematics' PseudoInverseIK from `num_retries` starts drawn from `rng`
        (never torch's global RNG).
        """
        goals = np.asarray(goals, dtype=np.float64).reshape(-1, 4, 4)
        n = len(goals)
        q0 = (
            np.tile(self.ready, (n, 1))
            if initial is None
            else np.asarray(initial, dtype=np.float64).reshape(n, self.dof)
        )
        local = torch.as_tensor(self._base_inv @ goals, dtype=self.dtype)
        q, pos_err, rot_err = self._damped_least_squares(
            local, torch.as_tensor(q0, dtype=self.dtype), iterations
        )
        converged = (pos_err < pos_tolerance) & (rot_err < rot_tolerance)
        todo = np.flatnonzero(~converged.numpy())
        if len(todo) and num_retries > 0:
            lo, hi = self.limits[:, 0].numpy(), self.limits[:, 1].numpy()
            starts = np.concatenate((self.ready[None], rng.uniform(lo, hi, size=(num_retries, self.dof))))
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
            J, T = self.chain.jacobian(q, ret_eef_pose=True)  # (N, 6, dof) and (N, 4, 4), base frame
            pos_err = goals[:, :3, 3] - T[:, :3, 3]
            rot_err = pk.matrix_to_axis_angle(goals[:, :3, :3] @ T[:, :3, :3].transpose(1, 2))
            err = torch.cat((pos_err, rot_err), dim=1)
            if step == iterations:  # the last pass only measures the error
                break
            JJt = J @ J.transpose(1, 2) + damping**2 * eye
            dq = (J.transpose(1, 2) @ torch.linalg.solve(JJt, err.unsqueeze(-1))).squeeze(-1)
            q = torch.minimum(torch.maximum(q + dq, lo), hi)
        return q, pos_err.norm(dim=1), rot_err.norm(dim=1)


_ONE_DOF = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


def chain_urdf(model: mujoco.MjModel, spec: ArmSpec) -> str:
    """URDF of the serial chain from `spec.base` to `spec.tcp_site`, read from the compiled model: one
    fixed joint per body frame, one revolute (hinge) or prismatic (slide) joint per arm joint at its
    position and axis, and the site as the `tcp` link. Raises ValueError where the chain is not serial or
    holds joints the spec does not name."""
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec.base)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, spec.tcp_site)
    bodies = []
    b = int(model.site_bodyid[site])
    while b != base:
        if b <= 0:
            raise ValueError(
                f"arm {spec.name!r}: tool site {spec.tcp_site!r} is not below base {spec.base!r}"
            )
        bodies.append(b)
        b = int(model.body_parentid[b])
    bodies.reverse()
    index = {j: i for i, j in enumerate(spec.joints)}
    links, joints, seen = ['<link name="base"/>'], [], []
    parent = "base"
    for b in bodies:
        frame = f"b{b}"
        links.append(f'<link name="{frame}"/>')
        joints.append(_fixed(f"f{b}", parent, frame, model.body_pos[b], model.body_quat[b]))
        parent = frame
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            kind = model.jnt_type[j]
            if name not in index or int(kind) not in _ONE_DOF:
                raise ValueError(
                    f"arm {spec.name!r}: joint {name!r} on the chain to {spec.tcp_site!r} is not one of the "
                    f"arm's hinge or slide joints {list(spec.joints)}"
                )
            lo, hi = spec.limits[index[name]]
            moved, back = f"j{j}", f"b{b}_after_j{j}"
            urdf_type = "revolute" if int(kind) == int(mujoco.mjtJoint.mjJNT_HINGE) else "prismatic"
            links += [f'<link name="{moved}"/>', f'<link name="{back}"/>']
            joints.append(
                f'<joint name="{name}" type="{urdf_type}"><parent link="{parent}"/><child link="{moved}"/>'
                f'<origin xyz="{_xyz(model.jnt_pos[j])}" rpy="0 0 0"/><axis xyz="{_xyz(model.jnt_axis[j])}"/>'
                f'<limit lower="{lo}" upper="{hi}" effort="100" velocity="3"/></joint>'
            )
            joints.append(_fixed(f"u{j}", moved, back, -model.jnt_pos[j], (1.0, 0.0, 0.0, 0.0)))
            parent = back
            seen.append(name)
    if seen != list(spec.joints):
        raise ValueError(
            f"arm {spec.name!r}: the chain from {spec.base!r} to {spec.tcp_site!r} has joints {seen}, "
            f"expected {list(spec.joints)} in that order"
        )
    links.append('<link name="tcp"/>')
    joints.append(_fixed("tcp_joint", parent, "tcp", model.site_pos[site], model.site_quat[site]))
    return '<robot name="arm">' + "".join(links + joints) + "</robot>"


def _fixed(name: str, parent: str, child: str, pos, quat) -> str:
    return (
        f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{_xyz(pos)}" rpy="{_xyz(_rpy(quat))}"/></joint>'
    )


def _xyz(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in v)


def _rpy(quat) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a wxyz quaternion, gimbal lock included."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    R = R.reshape(3, 3)
    if abs(R[2, 0]) < 1.0 - 1e-12:
        pitch = math.asin(-R[2, 0])
        return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])
    pitch = math.copysign(math.pi / 2, -R[2, 0])
    return math.atan2(-R[1, 2], R[1, 1]), pitch, 0.0
