"""End-effector pose and joint-position control of one arm, whatever its `ArmSpec` says it is.

- Position-servo arms (the built-in Panda): each control step turns the commanded end-effector pose into
  joint-position targets by one damped least-squares step on MuJoCo's site Jacobian (with a null-space
  pull towards the ready pose), and the servos track them over the control period; gravity is compensated
  in the model (`gravcomp`).
- Torque-driven arms (robosuite's, whose actuators are motors): an operational-space controller computes
  torques at every physics substep, `J^T Lambda (kp e - kd v)` with the arm's own mass matrix, a null-space
  pull towards the ready pose and the bias forces (gravity, Coriolis) compensated, as robosuite's OSC_POSE
  does (kp 150, critically damped). Joint-position commands become a joint-space PD law on top of the
  same compensation.

MuJoCo's own Jacobian is used because it costs microseconds per step; batched IK over many poses (for
retargeting into joint space) uses pytorch-kinematics instead.

Action conventions (robosuite OSC_POSE): a delta action is (dx, dy, dz, ax, ay, az, gripper) in [-1, 1],
scaled to `pos_scale` metres and `rot_scale` radians, the rotation an axis-angle applied in the world frame;
gripper -1 opens and +1 closes.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .arms import joint_addresses, name_ids
from .scene import Scene

POS_SCALE = 0.05
ROT_SCALE = 0.5
DAMPING = 1e-2  # DLS damping, squared below
NULL_GAIN = 0.2  # fraction of the distance to the ready pose closed per step in the null space
ABS_IK_ITERS = 30
_DAMPING_6 = DAMPING**2 * np.eye(6)
OSC_KP = 150.0  # robosuite OSC_POSE's default stiffness, critically damped
OSC_NULL_KP = 10.0
JOINT_KP = 100.0  # joint-space PD of torque-driven arms given joint targets
_RIDGE_6 = 1e-9 * np.eye(6)  # keeps the task-space inverses finite at a singular configuration
_BLOCK_DIAGONAL = np.kron(np.eye(2), np.ones((3, 3)))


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


def _full_mass(m: mujoco.MjModel, d: mujoco.MjData, out: np.ndarray) -> None:
    """The dense joint-space inertia matrix (mujoco 4 takes the data, mujoco 3 its sparse qM)."""
    if hasattr(d, "qM"):
        mujoco.mj_fullM(m, out, d.qM)
    else:
        mujoco.mj_fullM(m, d, out)


class ArmController:
    """Turns one arm's action slice into actuator commands (see the module docstring for the two drives).

    `substep()` must run before every physics substep when `needs_substeps` (torque drive); position-servo
    arms are set once per control step."""

    def __init__(self, scene: Scene, arm: str, *, pos_scale: float = POS_SCALE, rot_scale: float = ROT_SCALE):
        self.scene = scene
        self.arm = arm
        spec = scene.arm_specs[arm]
        self.spec = spec
        m = scene.model
        self.qpos_idx, self.dof_idx = joint_addresses(m, spec.joints)
        self.finger_qpos_idx, _ = joint_addresses(m, spec.fingers)
        self.act_idx = name_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, spec.actuators)
        self.grip_act_idx = name_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, spec.gripper_actuators)
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, spec.tcp_site)
        self.lo = np.array([lim[0] for lim in spec.limits])
        self.hi = np.array([lim[1] for lim in spec.limits])
        self.q_rest = np.array(spec.ready, dtype=np.float64)
        self.dof = spec.dof
        self._eye = np.eye(self.dof)
        self.pos_scale, self.rot_scale = pos_scale, rot_scale
        self.torque = spec.drive == "torque"
        self.needs_substeps = self.torque
        gear = m.actuator_gear[self.act_idx, 0]
        self._gear = np.where(gear == 0, 1.0, gear)
        limited = m.actuator_ctrllimited[self.act_idx].astype(bool)
        rng = m.actuator_ctrlrange[self.act_idx]
        self._tau_lo = np.where(limited, rng[:, 0], -np.inf)
        self._tau_hi = np.where(limited, rng[:, 1], np.inf)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._jac = np.zeros((6, m.nv))  # translation rows, then rotation rows (torque drive)
        self._pair = np.zeros((2, 6, 6))
        self._mass = np.zeros((m.nv, m.nv))
        self._mass_idx = (self.dof_idx[:, None] * m.nv + self.dof_idx[None, :]).ravel()  # the arm's block
        self._scratch = mujoco.MjData(m)  # for absolute-pose IK iterations, never stepped
        self.goal = np.eye(4)  # the last commanded end-effector pose (MimicGen's "target pose")
        self.joint_goal: np.ndarray | None = None  # torque drive: joint targets instead of a pose
        self.gripper_goal = -1.0
        self.gripper_now = -1.0  # the gripper command actually applied (moves at gripper_speed)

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
        if self.torque:
            self.joint_goal = None
            self._set_gripper(gripper)
            return
        if iterations == 1:
            q_des = self._ik_step(self.scene.data, self.joint_positions(), self.goal)
        else:
            q_des = self.solve_ik(self.goal, self.joint_positions(), iterations=iterations)
        self.apply_joints(q_des, gripper)

    def apply_joints(self, q_des: np.ndarray, gripper: float) -> None:
        q_des = np.clip(np.asarray(q_des, dtype=np.float64), self.lo, self.hi)
        if self.torque:
            self.joint_goal = q_des
        else:
            self.scene.data.ctrl[self.act_idx] = q_des
        self._set_gripper(gripper)

    def hold(self) -> None:
        """Command the current pose and joints (after a reset or a state set), the gripper as it is."""
        self.goal = self.eef_pose()
        self.joint_goal = None
        self.sync_gripper()
        if not self.torque:
            self.scene.data.ctrl[self.act_idx] = np.clip(self.joint_positions(), self.lo, self.hi)

    def _set_gripper(self, gripper: float) -> None:
        self.gripper_goal = float(np.clip(gripper, -1.0, 1.0))
        speed = self.spec.gripper_speed
        if speed is None:
            self.gripper_now = self.gripper_goal
        else:
            # As robosuite's grippers: each control step the command walks towards the sign of the action.
            self.gripper_now = float(np.clip(self.gripper_now + speed * np.sign(self.gripper_goal), -1, 1))
        self.scene.data.ctrl[self.grip_act_idx] = self.spec.gripper_command(self.gripper_now)

    def sync_gripper(self) -> None:
        """Take the gripper command from the actuators' current controls (after a state is set)."""
        lo, hi = np.asarray(self.spec.gripper_open), np.asarray(self.spec.gripper_closed)
        span = hi - lo
        if len(span) and np.all(np.abs(span) > 0):
            s = float(np.mean((self.scene.data.ctrl[self.grip_act_idx] - lo) / span))
            self.gripper_now = float(np.clip(2.0 * s - 1.0, -1.0, 1.0))

    def substep(self) -> None:
        """Torques of a torque-driven arm for the next physics substep."""
        self.scene.data.ctrl[self.act_idx] = np.clip(self._torques(), self._tau_lo, self._tau_hi) / self._gear

    def _torques(self) -> np.ndarray:
        """OSC torques, written with few numpy calls: it runs at every physics substep."""
        m, d = self.scene.model, self.scene.data
        dof = self.dof_idx
        q, qd = d.qpos[self.qpos_idx], d.qvel[dof]
        _full_mass(m, d, self._mass)
        M = self._mass.take(self._mass_idx).reshape(self.dof, self.dof)
        bias = d.qfrc_bias[dof]
        if self.joint_goal is not None:
            kd = 2.0 * np.sqrt(JOINT_KP)
            return M @ (JOINT_KP * (self.joint_goal - q) - kd * qd) + bias
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self.site)
        J = self._jac[:, dof]
        R, G = d.site_xmat[self.site].reshape(3, 3), self.goal[:3, :3]
        e_pos = self.goal[:3, 3] - d.site_xpos[self.site]
        # robosuite's orientation error: half the sum of the cross products of current and goal axes.
        e_rot = 0.5 * (R[[1, 2, 0]] * G[[2, 0, 1]] - R[[2, 0, 1]] * G[[1, 2, 0]]).sum(axis=1)
        X = np.linalg.solve(M, J.T)  # M^-1 J^T
        # The inverse task-space inertia, then its block-diagonal part beside it: position and orientation
        # decoupled, each with its own task-space inertia (robosuite's default), and the full one for the
        # null-space projection. One call inverts both (the block-diagonal part's inverse is its blocks').
        pair = self._pair
        np.matmul(J, X, out=pair[0])
        np.multiply(pair[0], _BLOCK_DIAGONAL, out=pair[1])
        pair += _RIDGE_6
        lam, lam_pr = np.linalg.inv(pair)
        lam_p, lam_r = lam_pr[:3, :3], lam_pr[3:, 3:]
        v = J @ qd
        kd = 2.0 * np.sqrt(OSC_KP)
        force = lam_p @ (OSC_KP * e_pos - kd * v[:3])
        torque = lam_r @ (OSC_KP * e_rot - kd * v[3:])
        tau = J[:3].T @ force + J[3:].T @ torque
        # Null-space pull to the rest pose, projected (I - J^T Jbar^T) so it does not move the end effector.
        kd_null = 2.0 * np.sqrt(OSC_NULL_KP)
        tau_null = M @ (OSC_NULL_KP * (self.q_rest - q) - kd_null * qd)
        return tau + tau_null - J.T @ (lam @ (X.T @ tau_null)) + bias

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
        dq += (self._eye - J_pinv @ J) @ (NULL_GAIN * (self.q_rest - q))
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
