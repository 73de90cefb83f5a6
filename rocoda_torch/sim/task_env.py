"""`TaskEnv`: the built-in tasks' implementation of the simulator boundary."""

from __future__ import annotations

import mujoco
import numpy as np

from ..episodes import EpisodeMeta
from .arms import ArmSpec
from .env import ControlledEnv
from .mjcf import CONTROL_HZ, TIMESTEP
from .panda import panda_arm
from .scene import Scene
from .tasks.base import Task


class TaskEnv(ControlledEnv):
    """A built-in task (`sim/tasks/`): its MJCF, Panda arms, placement ranges, signals and success."""

    def __init__(self, task: Task, *, action_kind: str = "delta_eef") -> None:
        self.task = task
        model = mujoco.MjModel.from_xml_string(task.build_xml())
        specs: dict[str, ArmSpec] = {name: panda_arm(prefix, name) for name, prefix in task.arms.items()}
        scene = Scene(model, arms=specs, objects=task.objects, fixtures=task.fixtures)
        if abs(model.opt.timestep - TIMESTEP) > 1e-12:
            raise ValueError(f"task {task.name!r}: built-in tasks step at {TIMESTEP} s")
        super().__init__(scene, action_kind=action_kind, control_hz=CONTROL_HZ)
        self.objects = tuple(task.objects)
        self.subtasks = tuple(task.subtasks)
        self.symmetries = dict(task.symmetries)
        self.success_signals = tuple(task.success_signals)
        self.cameras = tuple(task.cameras)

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

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """A new initial state: arms at the ready pose, objects placed by the task's sampler, settled."""
        d = self.scene.data
        mujoco.mj_resetData(self.model, d)
        for ctrl in self.controllers.values():
            d.qpos[ctrl.qpos_idx] = ctrl.q_rest
            d.qpos[ctrl.finger_qpos_idx] = ctrl.spec.gripper_open
            ctrl.apply_joints(ctrl.q_rest, -1.0)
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

    def success(self) -> bool:
        return self.task.success(self.scene)

    def signals(self) -> dict[str, bool]:
        return self.task.signals(self.scene)

    def gripper_qpos(self, fingers: np.ndarray) -> np.ndarray:
        # The built-in second finger slides along -y with a positive range; robosuite's Panda reports it
        # negative (its joint range is [-0.04, 0]).
        return np.stack((fingers[:, 0], -fingers[:, 1]), axis=1)
