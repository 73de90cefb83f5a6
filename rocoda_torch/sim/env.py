"""`TaskEnv`: a built-in task's Scene with one controller per arm, stepped at the control rate."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..episodes import ActionSpace, EpisodeMeta
from ..geometry import matrix_to_quat, pose_matrices
from .controller import POS_SCALE, ROT_SCALE, ArmController, matrix_from_axis_angle, quat_from_matrix
from .mjcf import CONTROL_HZ, TIMESTEP
from .panda import ready_qpos
from .scene import Scene
from .tasks.base import Task

ACTION_KINDS = ("delta_eef", "abs_eef", "joint")


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """robosuite observations store quaternions xyzw; this is the only place we convert."""
    return np.asarray(q)[..., [1, 2, 3, 0]]


class TaskEnv:
    """Steps a task at `control_hz`; each step applies one action row to every arm.

    After `reset` and every `step`, the MuJoCo data is forwarded at the current state, so poses, contacts
    and renders describe the state that the next action will be taken in.
    """

    def __init__(self, task: Task, *, action_kind: str = "delta_eef") -> None:
        if action_kind not in ACTION_KINDS:
            raise ValueError(f"action_kind must be one of {ACTION_KINDS}, got {action_kind!r}")
        self.task = task
        self.action_kind = action_kind
        self.model = mujoco.MjModel.from_xml_string(task.build_xml())
        self.scene = Scene(self.model, arms=task.arms, objects=task.objects, fixtures=task.fixtures)
        self.controllers = {arm: ArmController(self.scene, arm) for arm in task.arms}
        self.substeps = round(1.0 / (CONTROL_HZ * TIMESTEP))
        self.dims_per_arm = 8 if action_kind == "joint" else 7
        self.t = 0

    # ---- description ---------------------------------------------------------------------------------
    @property
    def arms(self) -> tuple[str, ...]:
        return tuple(self.task.arms)

    @property
    def action_dim(self) -> int:
        return self.dims_per_arm * len(self.arms)

    def action_space(self) -> ActionSpace:
        return ActionSpace(self.action_kind, self.arms, self.dims_per_arm, POS_SCALE, ROT_SCALE)

    def meta(self) -> EpisodeMeta:
        return EpisodeMeta(
            task=self.task.name,
            env_name=f"rocoda/{self.task.name}",
            env_args={
                "env_name": f"rocoda/{self.task.name}",
                "type": "rocoda",
                "env_kwargs": {
                    "task": self.task.name,
                    "task_config": self.task.config(),
                    "control_freq": CONTROL_HZ,
                    "action_kind": self.action_kind,
                },
            },
            entities=self.scene.entities,
            cameras=self.task.cameras,
            action_space=self.action_space(),
            control_hz=CONTROL_HZ,
        )

    # ---- episode control -----------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """A new initial state: arms at the ready pose, objects placed by the task's sampler, settled."""
        d = self.scene.data
        mujoco.mj_resetData(self.model, d)
        for ctrl in self.controllers.values():
            d.qpos[ctrl.qpos_idx] = ready_qpos()
            d.qpos[ctrl.finger_qpos_idx] = 0.04
            ctrl.apply_joints(ready_qpos(), -1.0)
        self.task.place_objects(self.scene, rng)
        self.scene.forward()
        # Let objects come to rest on their supports before the demo begins.
        mujoco.mj_step(self.model, d, nstep=50)
        d.time = 0.0
        d.qvel[:] = 0.0
        self.scene.set_state(self.scene.get_state())
        for ctrl in self.controllers.values():
            ctrl.goal = ctrl.eef_pose()
        self.t = 0
        return self.scene.get_state()

    def set_state(self, state: np.ndarray) -> None:
        self.scene.set_state(state)
        for ctrl in self.controllers.values():
            ctrl.goal = ctrl.eef_pose()

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action contains NaN or inf")
        d = self.scene.data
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
                ctrl.apply_joints(a[:7], a[7])
        mujoco.mj_step(self.model, d, nstep=self.substeps)
        mujoco.mj_forward(self.model, d)
        self.t += 1

    def get_state(self) -> np.ndarray:
        return self.scene.get_state()

    # ---- readings ------------------------------------------------------------------------------------
    def success(self) -> bool:
        return self.task.success(self.scene)

    def signals(self) -> dict[str, bool]:
        return self.task.signals(self.scene)

    def eef_poses(self) -> np.ndarray:
        """(n_arms, 4, 4) end-effector poses."""
        return np.stack([c.eef_pose() for c in self.controllers.values()])

    def goal_poses(self) -> np.ndarray:
        return np.stack([c.goal.copy() for c in self.controllers.values()])

    def object_poses(self) -> dict[str, np.ndarray]:
        return {name: self.scene.object_pose_matrix(name) for name in self.task.objects}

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
            fingers = ctrl.finger_positions()
            obs[f"{arm}_gripper_qpos"] = np.array([fingers[0], -fingers[1]])
        parts = []
        for name in self.task.objects:
            pos, quat = self.scene.object_pose(name)
            parts.append(np.concatenate((pos, quat_wxyz_to_xyzw(quat))))
        obs["object"] = np.concatenate(parts) if parts else np.zeros(0)
        return obs

    def object_poses_of(self, states: np.ndarray) -> dict[str, np.ndarray]:
        """(T, 4, 4) pose of every object along flat states, read from their free joints (no simulation)."""
        states = np.atleast_2d(states)
        out = {}
        for name in self.task.objects:
            qp = self.scene.object_qpos_slice(name)
            q = states[:, 1 + qp.start : 1 + qp.stop]
            out[name] = pose_matrices(q[:, :3], q[:, 3:7])
        return out

    def object_obs_of(self, states: np.ndarray) -> np.ndarray:
        """The 'object' observation of `observe()` along flat states, without simulating."""
        states = np.atleast_2d(states)
        parts = []
        for name in self.task.objects:
            qp = self.scene.object_qpos_slice(name)
            q = states[:, 1 + qp.start : 1 + qp.stop]
            parts.append(np.concatenate((q[:, :3], quat_wxyz_to_xyzw(q[:, 3:7])), axis=1))
        return np.concatenate(parts, axis=1) if parts else np.zeros((len(states), 0))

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
            fingers = states[:, 1 + ctrl.finger_qpos_idx]
            obs[f"{arm}_gripper_qpos"] = np.stack((fingers[:, 0], -fingers[:, 1]), axis=1)
        obs["object"] = self.object_obs_of(states)
        return obs

    def render(self, camera: str, height: int = 84, width: int = 84) -> np.ndarray:
        return self.scene.render(camera, height, width)


def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])
