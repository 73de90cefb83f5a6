"""End-effector pose and joint-position control of one arm.

Each control step turns the commanded end-effector pose into joint-position targets by one damped
least-squares step on MuJoCo's site Jacobian (with a null-space pull towards the ready pose), and the arm's
position servos track them over the control period; gravity is compensated in the model (`gravcomp`).
MuJoCo's own Jacobian is used here because it costs microseconds per step; batched IK over many poses (for
retargeting into joint space) uses pytorch-kinematics instead.

Action conventions (robosuite OSC_POSE): a delta action is (dx, dy, dz, ax, ay, az, gripper) in [-1, 1],
scaled to `pos_scale` metres and `rot_scale` radians, the rotation an axis-angle applied in the world frame;
gripper -1 opens and +1 closes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .panda import FINGER_TRAVEL, JOINT_LIMITS, READY_Q
from .scene import Scene

POS_SCALE = 0.05
ROT_SCALE = 0.5
DAMPING = 1e-2  # DLS damping, squared below
NULL_GAIN = 0.2  # fraction of the distance to the ready pose closed per step in the null space
ABS_IK_ITERS = 30
_DAMPING_6 = DAMPING**2 * np.eye(6)
_EYE_7 = np.eye(7)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=np.float64))
    return R.reshape(3, 3)


def matrix_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, rotvec / angle, angle)
    return matrix_from_quat(q)


def axis_angle_between(R_from: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """World-frame rotation vector w with exp(w) @ R_from = R_to."""
    q_err = np.empty(4)
    q_inv = np.empty(4)
    mujoco.mju_negQuat(q_inv, quat_from_matrix(R_from))
    mujoco.mju_mulQuat(q_err, quat_from_matrix(R_to), q_inv)
    w = np.empty(3)
    mujoco.mju_quat2Vel(w, q_err, 1.0)
    return w


class ArmController:
    """Turns one arm's action slice into actuator controls."""

    def __init__(self, scene: Scene, arm: str, *, pos_scale: float = POS_SCALE, rot_scale: float = ROT_SCALE):
        self.scene = scene
        self.arm = arm
        names = scene.arm_names[arm]
        m = scene.model
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in names.joints]
        self.qpos_idx = np.array([m.jnt_qposadr[j] for j in jid])
        self.dof_idx = np.array([m.jnt_dofadr[j] for j in jid])
        fid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in names.fingers]
        self.finger_qpos_idx = np.array([m.jnt_qposadr[j] for j in fid])
        self.act_idx = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in names.actuators]
        )
        self.grip_act_idx = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in names.gripper_actuators]
        )
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, names.tcp_site)
        self.lo = np.array([lim[0] for lim in JOINT_LIMITS])
        self.hi = np.array([lim[1] for lim in JOINT_LIMITS])
        self.q_rest = np.array(READY_Q)
        self.pos_scale, self.rot_scale = pos_scale, rot_scale
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._scratch = mujoco.MjData(m)  # for absolute-pose IK iterations, never stepped
        self.goal = np.eye(4)  # the last commanded end-effector pose (MimicGen's "target pose")

    # ---- reading -------------------------------------------------------------------------------------
    def joint_positions(self, data: mujoco.MjData | None = None) -> np.ndarray:
        d = self.scene.data if data is None else data
        return d.qpos[self.qpos_idx].copy()

    def joint_velocities(self) -> np.ndarray:
        return self.scene.data.qvel[self.dof_idx].copy()

    def finger_positions(self) -> np.ndarray:
        return self.scene.data.qpos[self.finger_qpos_idx].copy()

    def eef_pose(self, data: mujoco.MjData | None = None) -> np.ndarray:
        d = self.scene.data if data is None else data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self.site].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self.site]
        return T

    # ---- commands ------------------------------------------------------------------------------------
    def delta_to_goal(self, action: np.ndarray) -> np.ndarray:
        """The pose a delta action asks for, relative to the current end-effector pose."""
        a = np.clip(np.asarray(action[:6], dtype=np.float64), -1.0, 1.0)
        current = self.eef_pose()
        goal = np.eye(4)
        goal[:3, 3] = current[:3, 3] + a[:3] * self.pos_scale
        goal[:3, :3] = matrix_from_axis_angle(a[3:6] * self.rot_scale) @ current[:3, :3]
        return goal

    def goal_to_delta(self, goal: np.ndarray) -> np.ndarray:
        """The delta action (6,) that asks for `goal` from the current pose, clipped to [-1, 1]."""
        current = self.eef_pose()
        dpos = (goal[:3, 3] - current[:3, 3]) / self.pos_scale
        drot = axis_angle_between(current[:3, :3], goal[:3, :3]) / self.rot_scale
        return np.clip(np.concatenate((dpos, drot)), -1.0, 1.0)

    def apply_delta(self, action: np.ndarray) -> None:
        self.apply_pose(self.delta_to_goal(action), gripper=float(action[6]))

    def apply_pose(self, goal: np.ndarray, gripper: float, *, iterations: int = 1) -> None:
        """Servo towards an absolute end-effector pose (4x4, world frame)."""
        self.goal = np.array(goal, dtype=np.float64)
        if iterations == 1:
            q_des = self._ik_step(self.scene.data, self.joint_positions(), self.goal)
        else:
            q_des = self.solve_ik(self.goal, self.joint_positions(), iterations=iterations)
        self.apply_joints(q_des, gripper)

    def apply_joints(self, q_des: np.ndarray, gripper: float) -> None:
        d = self.scene.data
        d.ctrl[self.act_idx] = np.clip(q_des, self.lo, self.hi)
        d.ctrl[self.grip_act_idx] = FINGER_TRAVEL * (1.0 - float(np.clip(gripper, -1.0, 1.0))) / 2.0

    # ---- inverse kinematics ----------------------------------------------------------------------------
    def _ik_step(self, data: mujoco.MjData, q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        m = self.scene.model
        mujoco.mj_jacSite(m, data, self._jacp, self._jacr, self.site)
        J = np.vstack((self._jacp[:, self.dof_idx], self._jacr[:, self.dof_idx]))
        current = self.eef_pose(data)
        err = np.concatenate(
            (goal[:3, 3] - current[:3, 3], axis_angle_between(current[:3, :3], goal[:3, :3]))
        )
        J_pinv = J.T @ np.linalg.inv(J @ J.T + _DAMPING_6)
        dq = J_pinv @ err
        dq += (_EYE_7 - J_pinv @ J) @ (NULL_GAIN * (self.q_rest - q))
        return np.clip(q + dq, self.lo, self.hi)

    def solve_ik(self, goal: np.ndarray, q_init: np.ndarray, *, iterations: int = ABS_IK_ITERS) -> np.ndarray:
        """Joint positions reaching `goal`, iterating on a scratch copy of the model (state untouched)."""
        m, s = self.scene.model, self._scratch
        s.qpos[:] = self.scene.data.qpos
        q = np.array(q_init, dtype=np.float64)
        for _ in range(iterations):
            s.qpos[self.qpos_idx] = q
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            q = self._ik_step(s, q, goal)
        return q
