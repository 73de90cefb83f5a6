"""Scripted experts: per-arm programs of motion primitives that emit robosuite-style delta actions.

A program is a list of steps run in order. A `MoveTo` walks a commanded pose towards its goal at a bounded
speed and emits, each control step, the delta action from the arm's actual pose to the commanded one; the
step ends once the arm is within tolerance (or after `max_steps`). Goals are functions of the env, read
when the step starts (or every step with `track=True`), so a program adapts to where objects really are.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .controller import axis_angle_between, matrix_from_axis_angle
from .env import ControlledEnv

PoseFn = Callable[[ControlledEnv], np.ndarray]
OPEN, CLOSE = -1.0, 1.0


def top_down(pos, yaw: float) -> np.ndarray:
    """A gripper pose pointing straight down at `pos`, its fingers closing along the rotated y axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = pos
    return T


def gripper_yaw(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


def nearest_symmetric_yaw(target_yaw: float, reference_yaw: float, period: float = math.pi / 2) -> float:
    """The yaw `target_yaw + k * period` closest to `reference_yaw` (a cube looks the same every 90 deg)."""
    k = round((reference_yaw - target_yaw) / period)
    return target_yaw + k * period


@dataclass
class MoveTo:
    goal: PoseFn
    gripper: float
    speed: float = 0.02  # metres per control step
    rot_speed: float = 0.12  # radians per control step
    tol: float = 0.006
    rot_tol: float = 0.05
    max_steps: int = 120
    track: bool = False


@dataclass
class Hold:
    gripper: float
    steps: int


@dataclass
class WaitUntil:
    condition: Callable[[ControlledEnv], bool]
    gripper: float
    max_steps: int = 200


@dataclass
class Do:
    """Runs a side effect (such as remembering a grasp offset) and takes no control step."""

    effect: Callable[[ControlledEnv], None]


Step = MoveTo | Hold | WaitUntil | Do


class ArmProgram:
    def __init__(self, arm: str, steps: list[Step]) -> None:
        self.arm = arm
        self.steps = steps
        self.index = 0
        self.count = 0
        self.command: np.ndarray | None = None  # commanded pose, walked towards the goal
        self.goal: np.ndarray | None = None
        self.gripper = OPEN
        self.timed_out: list[int] = []

    @property
    def done(self) -> bool:
        return self.index >= len(self.steps)

    def act(self, env: ControlledEnv) -> np.ndarray:
        ctrl = env.controllers[self.arm]
        if self.command is None:
            self.command = ctrl.eef_pose()
        while not self.done:
            step = self.steps[self.index]
            if isinstance(step, Do):
                step.effect(env)
                self._next()
                continue
            if isinstance(step, MoveTo):
                if self.goal is None or step.track:
                    self.goal = step.goal(env)
                self.gripper = step.gripper
                if self.count > 0 and self._arrived(ctrl.eef_pose(), step):
                    self._next()
                    continue
                if self.count >= step.max_steps:
                    self.timed_out.append(self.index)
                    self._next()
                    continue
                self._advance_command(step)
            elif isinstance(step, Hold):
                self.gripper = step.gripper
                if self.count >= step.steps:
                    self._next()
                    continue
            elif isinstance(step, WaitUntil):
                self.gripper = step.gripper
                if step.condition(env):
                    self._next()
                    continue
                if self.count >= step.max_steps:
                    self.timed_out.append(self.index)
                    self._next()
                    continue
            self.count += 1
            break
        return np.concatenate((ctrl.goal_to_delta(self.command), [self.gripper]))

    def _next(self) -> None:
        self.index += 1
        self.count = 0
        self.goal = None

    def _advance_command(self, step: MoveTo) -> None:
        cmd, goal = self.command, self.goal
        dp = goal[:3, 3] - cmd[:3, 3]
        dist = float(np.linalg.norm(dp))
        if dist > step.speed:
            dp *= step.speed / dist
        w = axis_angle_between(cmd[:3, :3], goal[:3, :3])
        angle = float(np.linalg.norm(w))
        if angle > step.rot_speed:
            w *= step.rot_speed / angle
        new = np.eye(4)
        new[:3, 3] = cmd[:3, 3] + dp
        new[:3, :3] = matrix_from_axis_angle(w) @ cmd[:3, :3]
        self.command = new

    def _arrived(self, actual: np.ndarray, step: MoveTo) -> bool:
        goal = self.goal
        pos_ok = np.linalg.norm(goal[:3, 3] - actual[:3, 3]) < step.tol
        rot_ok = np.linalg.norm(axis_angle_between(actual[:3, :3], goal[:3, :3])) < step.rot_tol
        cmd_ok = np.allclose(self.command[:3, 3], goal[:3, 3], atol=1e-9)
        return bool(pos_ok and rot_ok and cmd_ok)


class Expert:
    """Runs one program per arm in lock step and concatenates their actions in the env's arm order."""

    def __init__(self, programs: dict[str, ArmProgram]) -> None:
        self.programs = programs

    @property
    def done(self) -> bool:
        return all(p.done for p in self.programs.values())

    def act(self, env: ControlledEnv) -> np.ndarray:
        return np.concatenate([self.programs[arm].act(env) for arm in env.arms])

    @property
    def timed_out(self) -> dict[str, list[int]]:
        return {arm: p.timed_out for arm, p in self.programs.items() if p.timed_out}


def relative_pose(T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
    """T_from^-1 @ T_to."""
    return np.linalg.solve(T_from, T_to)


def yaw_rotation(yaw: float) -> np.ndarray:
    return matrix_from_axis_angle(np.array([0.0, 0.0, yaw]))
