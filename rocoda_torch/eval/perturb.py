"""Rollout-time perturbations: a fixed intervention in the scene that tests what a policy does after it.

`MissedGrasp` makes the policy's first grasp attempt miss: when it first commands the gripper closed with
the tool near the grasp target (and the grasp signal off), the target slides `distance` away on its support,
so the fingers close on air. The paper's re-grasping case: after a failed grasp, does the policy reopen the
gripper and grasp again? Counting re-grasps in plain rollouts tests little when the first grasp rarely
misses; here every perturbed rollout has missed.
"""

from __future__ import annotations

import numpy as np

from ..sim.task_env import TaskEnv

HEADINGS = 8  # directions tried, in a seeded order, for a clear spot


class MissedGrasp:
    """One rollout's perturbation (see the module docstring). `moved` says whether it happened: it does
    only once, and not at all where no heading leaves the target clear of arms and other objects and still
    on the support it rested on."""

    def __init__(
        self,
        env: TaskEnv,
        arm: str,
        target: str,
        rng: np.random.Generator,
        *,
        distance: float = 0.08,
        near: float = 0.05,
    ) -> None:
        self.env, self.arm, self.target = env, arm, target
        self.distance, self.near = float(distance), float(near)
        self.order = rng.permutation(HEADINGS)
        self.triggered = False  # the first grasp attempt came
        self.moved = False

    def before_step(self, command: float, grasp_on: bool) -> None:
        """Call with the gripper command about to be executed and the grasp signal now."""
        if self.triggered or command <= 0 or grasp_on:
            return
        scene = self.env.scene
        pos, quat = scene.object_pose(self.target)
        tool = scene.eef_pose_matrix(self.arm)[:3, 3]
        if np.linalg.norm(tool - pos) > self.near:
            return  # closing away from the target is not a grasp attempt
        self.triggered = True
        supports, _ = self._contacts(scene)
        if not supports:
            return  # resting on nothing (already lifted): nothing to slide it along
        state = scene.get_state()
        for k in self.order:
            angle = 2 * np.pi * k / HEADINGS
            spot = pos + self.distance * np.array([np.cos(angle), np.sin(angle), 0.0])
            scene.set_object_pose(self.target, spot, quat)
            scene.forward()
            touching, blocked = self._contacts(scene)
            if touching and touching <= supports and not blocked:
                self.moved = True
                return
            scene.set_state(state)

    def _contacts(self, scene) -> tuple[set[str], bool]:
        """The fixtures the target touches ('' for the world: the table, the floor), and whether it
        touches an arm or another object."""
        kinds = {e.name: e.kind for e in scene.entities}
        supports, blocked = set(), False
        for c in scene.contacts():
            if self.target not in (c.entity1, c.entity2):
                continue
            other = c.entity2 if c.entity1 == self.target else c.entity1
            if other and kinds.get(other) != "fixture":
                blocked = True
            else:
                supports.add(other)
        return supports, blocked
