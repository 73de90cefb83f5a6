"""`ControlledEnv`: a Scene with one controller per arm, stepped at the control rate: the interface of the
simulator boundary (`sim/boundary.py`). Implementations: `TaskEnv` (`sim/task_env.py`, the built-in tasks)
and `ModelFileEnv` (`sim/model_env.py`, a recorded dataset's own model)."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import mujoco
import numpy as np

from ..episodes import ActionSpace, EpisodeMeta
from ..geometry import matrix_to_quat, pose_matrices
from . import native
from .controller import POS_SCALE, ROT_SCALE, ArmController, matrix_from_axis_angle, quat_from_matrix
from .scene import Scene

ACTION_KINDS = ("delta_eef", "abs_eef", "joint")


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """robosuite observations store quaternions xyzw; this is the only place we convert."""
    return np.asarray(q)[..., [1, 2, 3, 0]]


class ControlledEnv(ABC):
    """Steps a Scene at `control_hz`; each step applies one action row to every arm (robosuite's action
    layout: the arms' slices one after the other, each ending with its gripper command).

    After `reset`/`set_state` and every `step`, the MuJoCo data is forwarded at the current state, so poses,
    contacts and renders describe the state that the next action will be taken in. Subclasses say what the
    scene is (`objects`, `symmetries`, `cameras`), how a new scene is drawn (`reset`), and what its signals
    and success are.
    """

    objects: tuple[str, ...] = ()
    subtasks: tuple = ()  # Subtask declarations for retargeting (tasks.base.Subtask)
    symmetries: dict[str, int | str] = {}
    success_signals: tuple[str, ...] = ()
    cameras: tuple[str, ...] = ()

    def __init__(
        self,
        scene: Scene,
        *,
        action_kind: str,
        control_hz: float,
        pos_scale: float = POS_SCALE,
        rot_scale: float = ROT_SCALE,
    ) -> None:
        if action_kind not in ACTION_KINDS:
            raise ValueError(f"action_kind must be one of {ACTION_KINDS}, got {action_kind!r}")
        self.scene = scene
        self.model = scene.model
        self.action_kind = action_kind
        self.control_hz = float(control_hz)
        self.controllers = {
            arm: ArmController(scene, arm, pos_scale=pos_scale, rot_scale=rot_scale)
            for arm in scene.arm_specs
        }
        self._substepped = [c for c in self.controllers.values() if c.needs_substeps]
        self.substeps = max(1, round(1.0 / (self.control_hz * self.model.opt.timestep)))
        dofs = {c.dof for c in self.controllers.values()}
        if action_kind == "joint" and len(dofs) > 1:
            raise ValueError(f"joint actions need arms with one number of joints, got {sorted(dofs)}")
        self.dims_per_arm = (dofs.pop() + 1) if action_kind == "joint" else 7
        self.pos_scale, self.rot_scale = pos_scale, rot_scale
        self.t = 0
        # Torque-driven arms: the control step in C where it compiled (native.py), else the Python law.
        self.native_control = True
        self._native = None  # the arms' ctypes structs, built on the first step; False: Python
        # A list here collects each step's controls, one row per physics substep (benchmarks replay them).
        self.control_log: list[np.ndarray] | None = None

    # ---- description ---------------------------------------------------------------------------------
    @property
    def arms(self) -> tuple[str, ...]:
        return tuple(self.scene.arm_specs)

    @property
    def action_dim(self) -> int:
        return self.dims_per_arm * len(self.arms)

    def action_space(self) -> ActionSpace:
        return ActionSpace(self.action_kind, self.arms, self.dims_per_arm, self.pos_scale, self.rot_scale)

    # ---- episode control -----------------------------------------------------------------------------
    def set_state(self, state: np.ndarray) -> None:
        self.scene.set_state(state)
        for ctrl in self.controllers.values():
            ctrl.hold()

    def start_episode(self, state: np.ndarray) -> None:
        """Set `state` as the first state of an episode (controllers as the recording framework resets
        them); `set_state` is for states in the middle of one."""
        self.set_state(state)

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf")
        m, d = self.model, self.scene.data
        # The warm start is cleared so each control step depends on (state, action) alone: replays are exact.
        d.qacc_warmstart[:] = 0.0
        k = self.dims_per_arm
        for i, ctrl in enumerate(self.controllers.values()):
            a = action[i * k : (i + 1) * k]
            if self.action_kind == "delta_eef":
                ctrl.apply_delta(a)
            elif self.action_kind == "abs_eef":
                goal = np.eye(4)
                goal[:3, 3] = a[:3]
                goal[:3, :3] = matrix_from_axis_angle(a[3:6])
                ctrl.apply_pose(goal, a[6])
            else:
                ctrl.goal = ctrl.eef_pose()
                ctrl.apply_joints(a[:-1], a[-1])
        log = None if self.control_log is None else np.empty((self.substeps, m.nu))
        if self._substepped:
            # Torques from the kinematics of the state they act on: step1 (positions, velocities, mass
            # matrix, bias forces), the control law, then step2 (forces and integration).
            arms = self._native_arms()  # first: the controllers fill its goal buffers as the step begins
            for ctrl in self._substepped:
                ctrl.begin_control_step()
            if arms is not None:
                for ctrl, arm in zip(self._substepped, arms, strict=True):
                    ctrl.update_native_arm(arm)
                out = None if log is None else log.ctypes.data
                step = native.library().rocoda_torque_substeps
                if step(m._address, d._address, arms, len(arms), self.substeps, out) != 0:
                    raise ValueError(
                        "torque-driven arms: refresh_every must be >= 1 and an arm needs 1 to "
                        f"{native.MAX_DOF} joints, got {[(a.refresh, a.n) for a in arms]} (refresh, joints)"
                    )
            else:
                for k in range(self.substeps):
                    mujoco.mj_step1(m, d)
                    for ctrl in self._substepped:
                        ctrl.substep()
                    if log is not None:
                        log[k] = d.ctrl
                    mujoco.mj_step2(m, d)
        else:
            mujoco.mj_step(m, d, nstep=self.substeps)
            if log is not None:
                log[:] = d.ctrl  # position servos hold one control over the step
        if log is not None:
            self.control_log.append(log)
        mujoco.mj_forward(m, d)
        self.t += 1

    def _native_arms(self):
        """The torque-driven arms as a ctypes array for osc_native.c, or None (the Python law runs)."""
        if not self.native_control:
            return None
        if self._native is None:
            structs = [c.native_arm() for c in self._substepped] if native.enabled() else [None]
            if any(s is None for s in structs):
                self._native = False
            else:
                self._native = (native.ArmStruct * len(structs))(*structs)
        return self._native or None

    def get_state(self) -> np.ndarray:
        return self.scene.get_state()

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a new initial scene from `rng`, set it and return its state."""

    @abstractmethod
    def success(self) -> bool:
        """Whether the task is done at the current state."""

    @abstractmethod
    def meta(self) -> EpisodeMeta:
        """The metadata of episodes recorded in this env."""

    def signals(self) -> dict[str, bool]:
        """Subtask signals at the current state (MimicGen's subtask_term_signals); none by default."""
        return {}

    def gripper_qpos(self, fingers: np.ndarray) -> np.ndarray:
        """The `<arm>_gripper_qpos` observation from finger joint positions (T, n_fingers)."""
        return fingers

    def set_render_state(self, state: np.ndarray) -> None:
        """Pose the scene as a camera frame of `state` shows it (positions only: enough to render)."""
        self.scene.set_pose_state(state)

    def episode_attrs(self) -> dict:
        """Per-demo attributes every episode recorded in this env carries (a recorded scene's model_file)."""
        return {}

    def object_observations_of(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """The observation keys that depend on object states (what a counterfactual changes)."""
        return {"object": self.object_obs_of(states)}

    def stale_obs_keys(self) -> list[str]:
        """Recorded observation keys that cannot be recomputed at changed states."""
        return []

    # ---- readings ------------------------------------------------------------------------------------
    def eef_poses(self) -> np.ndarray:
        """(n_arms, 4, 4) end-effector poses."""
        return np.stack([c.eef_pose() for c in self.controllers.values()])

    def goal_poses(self) -> np.ndarray:
        return np.stack([c.goal.copy() for c in self.controllers.values()])

    def object_poses(self) -> dict[str, np.ndarray]:
        return {name: self.scene.object_pose_matrix(name) for name in self.objects}

    def observe(self) -> dict[str, np.ndarray]:
        """Low-dimensional observations in robosuite's key names and conventions (quaternions xyzw)."""
        obs: dict[str, np.ndarray] = {}
        for arm, ctrl in self.controllers.items():
            T = ctrl.eef_pose()
            q = ctrl.joint_positions()
            obs[f"{arm}_joint_pos"] = q
            obs[f"{arm}_joint_pos_cos"] = np.cos(q)
            obs[f"{arm}_joint_pos_sin"] = np.sin(q)
            obs[f"{arm}_joint_vel"] = ctrl.joint_velocities()
            obs[f"{arm}_eef_pos"] = T[:3, 3].copy()
            obs[f"{arm}_eef_quat"] = quat_wxyz_to_xyzw(quat_from_matrix(T[:3, :3]))
            obs[f"{arm}_gripper_qpos"] = self.gripper_qpos(ctrl.finger_positions()[None])[0]
        obs["object"] = self.object_obs_of(self.scene.get_state())[0]
        return obs

    def object_poses_of(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """(T, 4, 4) pose of every object along flat states, read from their free joints (no simulation)."""
        states = np.atleast_2d(states)
        out = {}
        for name in self.objects:
            qp = self.scene.object_qpos_slice(name)
            q = states[:, 1 + qp.start : 1 + qp.stop]
            out[name] = pose_matrices(q[:, :3], q[:, 3:7])
        return out

    def object_obs_of(self, states: np.ndarray) -> np.ndarray:
        """The 'object' observation of `observe()` along flat states, without simulating: per object,
        position, quaternion xyzw and the positions of the joints inside it (none for a rigid object)."""
        states = np.atleast_2d(states)
        parts = []
        for name in self.objects:
            qp = self.scene.object_qpos_slice(name)
            q = states[:, 1 + qp.start : 1 + qp.stop]
            # An articulated object's joint positions (a lid's angle) follow its pose.
            inner = states[:, 1 + self.scene.object_joint_qpos_index(name)]
            parts.append(np.concatenate((q[:, :3], quat_wxyz_to_xyzw(q[:, 3:7]), inner), axis=1))
        return np.concatenate(parts, axis=1) if parts else np.zeros((len(states), 0))

    def object_position_columns(self) -> dict[str, int]:
        """Where each object's position (3 values) starts in the 'object' observation of `object_obs_of`."""
        out, start = {}, 0
        for name in self.objects:
            out[name] = start
            start += 7 + len(self.scene.object_joint_qpos_index(name))
        return out

    def observations_of(self, states: np.ndarray, eef_poses: np.ndarray) -> dict[str, np.ndarray]:
        """`observe()` along recorded flat states and (T, n_arms, 4, 4) end-effector poses, without
        simulating (the same keys and values as stepping through the states would give)."""
        states = np.atleast_2d(states)
        nq = self.model.nq
        obs: dict[str, np.ndarray] = {}
        for i, (arm, ctrl) in enumerate(self.controllers.items()):
            q = states[:, 1 + ctrl.qpos_idx]
            obs[f"{arm}_joint_pos"] = q
            obs[f"{arm}_joint_pos_cos"] = np.cos(q)
            obs[f"{arm}_joint_pos_sin"] = np.sin(q)
            obs[f"{arm}_joint_vel"] = states[:, 1 + nq + ctrl.dof_idx]
            obs[f"{arm}_eef_pos"] = eef_poses[:, i, :3, 3].copy()
            obs[f"{arm}_eef_quat"] = quat_wxyz_to_xyzw(matrix_to_quat(eef_poses[:, i, :3, :3]))
            obs[f"{arm}_gripper_qpos"] = self.gripper_qpos(states[:, 1 + ctrl.finger_qpos_idx])
        obs["object"] = self.object_obs_of(states)
        return obs

    def render(self, camera: str, height: int = 84, width: int = 84) -> np.ndarray:
        return self.scene.render(camera, height, width)


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])
