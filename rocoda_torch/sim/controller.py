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

import math

import mujoco
import numpy as np

from . import native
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
_VEL_GAIN = -(2.0 * math.sqrt(OSC_KP) / OSC_KP)  # kd / kp, critically damped: torques per unit velocity
_NULL_KD = 2.0 * math.sqrt(OSC_NULL_KP)
JOINT_KP = 100.0  # joint-space PD of torque-driven arms given joint targets
_RIDGE_6 = 1e-9 * np.eye(6)  # keeps the task-space inverses finite at a singular configuration
_BLOCK_DIAGONAL = np.kron(np.eye(2), np.ones((3, 3)))
_EYE_3, _EYE_4 = np.eye(3), np.eye(4)  # copied, not rebuilt: np.eye costs more than the step's arithmetic


def _clip(x: np.ndarray, lo, hi) -> np.ndarray:
    # np.clip's result, without its Python wrappers (these run several times a control step).
    return np.minimum(np.maximum(x, lo), hi)


def _clip_scalar(x: float, lo: float, hi: float) -> float:
    return min(max(float(x), lo), hi)


# At every substep, as robosuite: compiled (native.py) that costs no more than every 5th did in Python;
# the Python law alone runs about twice as fast with 5 (docs/external.md has the trade-off).
REFRESH_EVERY = 1

try:  # numpy's LAPACK kernels without np.linalg's Python wrapper, whose checks cost more than the 7x7 solve
    from numpy.linalg import _umath_linalg as _lapack

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _lapack.solve(a, b, signature="dd->d")

    def _inv(a: np.ndarray) -> np.ndarray:
        return _lapack.inv(a, signature="d->d")

except ImportError:  # pragma: no cover - a numpy without the private module: the same results, slower
    _solve, _inv = np.linalg.solve, np.linalg.inv


_XYZ, _YZX, _ZXY = [0, 1, 2], [1, 2, 0], [2, 0, 1]


def _rotation_error_matrix(G: np.ndarray) -> np.ndarray:
    """L (3, 9) with L @ R.ravel() = 0.5 * sum_i R[:, i] x G[:, i] (robosuite's orientation error)."""
    # Component k of r_i x g_i is R[a, i] G[b, i] - R[b, i] G[a, i], (k, a, b) cyclic.
    L = np.zeros((3, 3, 3))  # [component, row of R, column of R]
    L[_XYZ, _YZX] = 0.5 * G[_ZXY]
    L[_XYZ, _ZXY] = -0.5 * G[_YZX]
    return L.reshape(3, 9)


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A run of consecutive indices as a slice (a view, cheaper to read at every substep)."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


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
    angle = math.sqrt(rotvec @ rotvec)
    if angle < 1e-12:
        return _EYE_3.copy()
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
        self._geared = bool(np.any(self._gear != 1.0))
        self._q, self._v, self._act = (_as_slice(i) for i in (self.qpos_idx, self.dof_idx, self.act_idx))
        limited = m.actuator_ctrllimited[self.act_idx].astype(bool)
        rng = m.actuator_ctrlrange[self.act_idx]
        self._tau_lo = np.where(limited, rng[:, 0], -np.inf)
        self._tau_hi = np.where(limited, rng[:, 1], np.inf)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._jac = np.zeros((6, m.nv))  # translation rows, then rotation rows (torque drive)
        self._mass = np.zeros((m.nv, m.nv))
        self._mass_idx = (self.dof_idx[:, None] * m.nv + self.dof_idx[None, :]).ravel()  # the arm's block
        self._scratch = mujoco.MjData(m)  # for absolute-pose IK iterations, never stepped
        self.goal = np.eye(4)  # the last commanded end-effector pose (MimicGen's "target pose")
        self.joint_goal: np.ndarray | None = None  # torque drive: joint targets instead of a pose
        self.gripper_goal = -1.0
        self.gripper_now = -1.0  # the gripper command actually applied (moves at gripper_speed)
        self.refresh_every = REFRESH_EVERY  # torque drive: substeps between two computations of its matrices
        self._law: np.ndarray | None = None
        self._inputs: tuple[np.ndarray, ...] | None = None  # bound on the first torque substep
        self._ctrl_view: np.ndarray | None = None
        self._pair = np.zeros((2, 6, 6))
        self._rot_error = _rotation_error_matrix(np.eye(3))
        self._substep_count = 0
        self._native_buffers: dict[str, np.ndarray] | None = None

    def __getstate__(self) -> dict:
        # The state views are views of this scene's MjData: a copy or a pickle binds its own afresh.
        state = self.__dict__.copy()
        state["_inputs"] = state["_ctrl_view"] = None
        state["_native_buffers"] = None  # pointed to by the env's ctypes structs, which it rebuilds
        return state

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
        T = _EYE_4.copy()
        T[:3, :3] = d.site_xmat[self.site].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self.site]
        return T

    # ---- commands ------------------------------------------------------------------------------------
    def delta_to_goal(self, action: np.ndarray) -> np.ndarray:
        """The pose a delta action asks for, relative to the current end-effector pose."""
        a = _clip(np.asarray(action[:6], dtype=np.float64), -1.0, 1.0)
        current = self.eef_pose()
        goal = _EYE_4.copy()
        goal[:3, 3] = current[:3, 3] + a[:3] * self.pos_scale
        goal[:3, :3] = matrix_from_axis_angle(a[3:6] * self.rot_scale) @ current[:3, :3]
        return goal

    def goal_to_delta(self, goal: np.ndarray) -> np.ndarray:
        """The delta action (6,) that asks for `goal` from the current pose, clipped to [-1, 1]."""
        current = self.eef_pose()
        dpos = (goal[:3, 3] - current[:3, 3]) / self.pos_scale
        drot = axis_angle_between(current[:3, :3], goal[:3, :3]) / self.rot_scale
        return _clip(np.concatenate((dpos, drot)), -1.0, 1.0)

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
        q_des = _clip(np.asarray(q_des, dtype=np.float64), self.lo, self.hi)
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
        self.gripper_goal = _clip_scalar(gripper, -1.0, 1.0)
        speed = self.spec.gripper_speed
        if speed is None:
            self.gripper_now = self.gripper_goal
        else:
            # As robosuite's grippers: each control step the command walks towards the sign of the action.
            step = speed * np.sign(self.gripper_goal)
            self.gripper_now = _clip_scalar(self.gripper_now + step, -1.0, 1.0)
        self.scene.data.ctrl[self.grip_act_idx] = self.spec.gripper_command(self.gripper_now)

    def sync_gripper(self) -> None:
        """Take the gripper command from the actuators' current controls (after a state is set)."""
        lo, hi = np.asarray(self.spec.gripper_open), np.asarray(self.spec.gripper_closed)
        span = hi - lo
        if len(span) and np.all(np.abs(span) > 0):
            s = float(np.mean((self.scene.data.ctrl[self.grip_act_idx] - lo) / span))
            self.gripper_now = _clip_scalar(2.0 * s - 1.0, -1.0, 1.0)

    def begin_control_step(self) -> None:
        """Start a control step's substeps: the torque law's matrices are taken afresh from this state."""
        self._substep_count = 0
        self._law = None
        self._rot_error = _rotation_error_matrix(self.goal[:3, :3])  # the goal holds for the whole step
        if self._inputs is None:
            self._bind_state_views()
        b = self._native_buffers
        if b is not None:
            b["goal_pos"][:] = self.goal[:3, 3]
            b["rot_error"][:] = self._rot_error
            b["q_rest"][:] = self.q_rest  # a new episode may set another (ModelFileEnv.start_episode)
            if self.joint_goal is not None:
                b["joint_goal"][:] = self.joint_goal

    # ---- the compiled law (native.py) ------------------------------------------------------------------
    def native_arm(self) -> native.ArmStruct | None:
        """This arm as osc_native.c's `rocoda_arm` (None for a position-servo arm or one too large): its
        indices, gains and buffers (copies, which live on this controller); `begin_control_step` fills in
        the goal and the rest pose."""
        if not self.torque or not 1 <= self.dof <= native.MAX_DOF:
            return None
        m, n = self.scene.model, self.dof
        b = self._native_buffers = {
            "qadr": np.array(self.qpos_idx, dtype=np.intc),
            "dadr": np.array(self.dof_idx, dtype=np.intc),
            "act": np.array(self.act_idx, dtype=np.intc),
            "tau_lo": np.array(self._tau_lo, dtype=np.float64),
            "tau_hi": np.array(self._tau_hi, dtype=np.float64),
            "gear": np.array(self._gear, dtype=np.float64),
            "q_rest": np.array(self.q_rest, dtype=np.float64),
            "goal_pos": np.zeros(3),
            "rot_error": np.zeros((3, 9)),
            "joint_goal": np.zeros(n),
            "law": np.zeros((n, 12 + 3 * n + 1)),
            "mass": np.zeros((m.nv, m.nv)),
            "jac": np.zeros((6, m.nv)),
        }
        return native.ArmStruct(
            n=n,
            site=self.site,
            refresh=self.refresh_every,
            joint_mode=0,
            geared=int(self._geared),
            kp=OSC_KP,
            null_kp=OSC_NULL_KP,
            vel_gain=_VEL_GAIN,
            null_kd=_NULL_KD,
            joint_kp=JOINT_KP,
            **{name: buf.ctypes.data for name, buf in b.items()},
        )

    def update_native_arm(self, arm: native.ArmStruct) -> None:
        """The scalars of `arm` that change between control steps (after `begin_control_step`)."""
        arm.joint_mode = int(self.joint_goal is not None)
        arm.refresh = self.refresh_every

    def _bind_state_views(self) -> None:
        """Views of the state entries the torque law reads at every substep, and of the controls it sets:
        MjData's arrays never move, so the views are taken once and read without indexing each time."""
        d = self.scene.data
        views = [d.site_xpos[self.site], d.site_xmat[self.site]]
        gather = [self._q, self._v, self._v]
        self._inputs_direct = all(isinstance(i, slice) for i in gather)
        if self._inputs_direct:
            views += [d.qpos[self._q], d.qvel[self._v], d.qfrc_bias[self._v]]
        self._inputs = (*views, np.ones(1))
        self._z = np.empty(12 + 3 * self.dof + 1)
        self._tau = np.empty(self.dof)
        self._ctrl_view = d.ctrl[self._act] if isinstance(self._act, slice) else None

    def _state_vector(self) -> np.ndarray:
        """z = (tool position, tool rotation matrix, joint positions, joint velocities, bias forces, 1)."""
        if self._inputs_direct:
            return np.concatenate(self._inputs, out=self._z)
        d = self.scene.data
        xpos, xmat, one = self._inputs
        return np.concatenate((xpos, xmat, d.qpos[self._q], d.qvel[self._v], d.qfrc_bias[self._v], one))

    def substep(self) -> None:
        """Torques of a torque-driven arm for the next physics substep (`_torques` inlined: this runs at
        every substep, where each Python call counts)."""
        if self._law is None or self._substep_count % self.refresh_every == 0:
            if self._inputs is None:
                self._bind_state_views()
            self._law = self._law_matrix()
        self._substep_count += 1
        z = np.concatenate(self._inputs, out=self._z) if self._inputs_direct else self._state_vector()
        tau = np.matmul(self._law, z, out=self._tau)
        np.maximum(tau, self._tau_lo, out=tau)  # two ufuncs: cheaper than np.clip's wrapper
        if self._geared:
            np.minimum(tau, self._tau_hi, out=tau)
            tau /= self._gear
            self.scene.data.ctrl[self._act] = tau
        elif self._ctrl_view is not None:
            np.minimum(tau, self._tau_hi, out=self._ctrl_view)
        else:
            np.minimum(tau, self._tau_hi, out=tau)
            self.scene.data.ctrl[self._act] = tau

    def _torques(self) -> np.ndarray:
        """The torque law at this substep: one product `W z`, z the state vector of `_state_vector` (the
        tool pose, joint positions and velocities and the bias forces, gravity and Coriolis, as MuJoCo
        computed them for this substep, and a 1 for the constant part). It runs at every physics substep.

        The pose and orientation errors are exactly linear in z for a fixed goal; W holds the
        state-dependent matrices (mass matrix, Jacobian, task-space inertia), which robosuite's OSC_POSE
        recomputes at every substep. Their computation is most of the controller's cost and they change
        little over a few 2 ms substeps, so they are refreshed every `refresh_every` substeps (1: at
        every one, as robosuite)."""
        if self._inputs is None:
            self._bind_state_views()
        if self._law is None or self._substep_count % self.refresh_every == 0:
            self._law = self._law_matrix()
        self._substep_count += 1
        return np.matmul(self._law, self._state_vector(), out=self._tau)

    def _law_matrix(self) -> np.ndarray:
        """W of the torque law at the current state (see `_torques`), its columns in the order of z."""
        m, d = self.scene.model, self.scene.data
        n, dof = self.dof, self.dof_idx
        _full_mass(m, d, self._mass)
        M = self._mass.take(self._mass_idx).reshape(n, n)
        W = np.zeros((n, 12 + 3 * n + 1))
        W[:, 12 + 2 * n : 12 + 3 * n] = self._eye  # the bias forces, compensated
        if self.joint_goal is not None:  # M (kp (q_goal - q) - kd qd)
            W[:, 12 : 12 + n] = -JOINT_KP * M
            W[:, 12 + n : 12 + 2 * n] = -2.0 * np.sqrt(JOINT_KP) * M
            W[:, -1] = JOINT_KP * (M @ self.joint_goal)
            return W
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self.site)
        J = self._jac[:, dof]
        X = _solve(M, J.T)  # M^-1 J^T (M is a mass matrix: never singular)
        # The inverse task-space inertia, then its block-diagonal part beside it: position and orientation
        # decoupled, each with its own task-space inertia (robosuite's default), and the full one for the
        # null-space projection. One call inverts both (the block-diagonal part's inverse is its blocks').
        pair = self._pair
        np.matmul(J, X, out=pair[0])
        np.multiply(pair[0], _BLOCK_DIAGONAL, out=pair[1])
        pair += _RIDGE_6
        lam, lam_pr = _inv(pair)
        A = np.empty((n, 6))  # torques per unit pose error
        np.matmul(J[:3].T, lam_pr[:3, :3], out=A[:, :3])
        np.matmul(J[3:].T, lam_pr[3:, 3:], out=A[:, 3:])
        A *= OSC_KP
        # Null-space pull to the rest pose, projected (I - J^T Jbar^T) so it does not move the end effector.
        null = (self._eye - J.T @ (lam @ X.T)) @ M
        # e_pos = goal - x; e_rot = robosuite's orientation error, half the sum of the cross products of the
        # current and goal axes, linear in the entries of the current rotation matrix R. Written into W
        # without temporaries (the same floating-point operations).
        np.negative(A[:, :3], out=W[:, :3])
        np.matmul(A[:, 3:], self._rot_error, out=W[:, 3:12])
        np.multiply(null, -OSC_NULL_KP, out=W[:, 12 : 12 + n])
        damping = np.multiply(A @ J, _VEL_GAIN, out=W[:, 12 + n : 12 + 2 * n])
        damping -= _NULL_KD * null
        W[:, -1] = A[:, :3] @ self.goal[:3, 3] + OSC_NULL_KP * (null @ self.q_rest)
        return W

    # ---- inverse kinematics ----------------------------------------------------------------------------
    def _ik_step(self, data: mujoco.MjData, q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        m = self.scene.model
        mujoco.mj_jacSite(m, data, self._jacp, self._jacr, self.site)
        J = np.empty((6, self.dof))
        J[:3], J[3:] = self._jacp[:, self._v], self._jacr[:, self._v]
        current = self.eef_pose(data)
        err = np.empty(6)
        err[:3] = goal[:3, 3] - current[:3, 3]
        err[3:] = axis_angle_between(current[:3, :3], goal[:3, :3])
        J_pinv = J.T @ _inv(J @ J.T + _DAMPING_6)
        dq = J_pinv @ err
        dq += (self._eye - J_pinv @ J) @ (NULL_GAIN * (self.q_rest - q))
        return _clip(q + dq, self.lo, self.hi)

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
