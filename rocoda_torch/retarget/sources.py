"""What retargeting reads from each source demo: per-arm target and end-effector poses, gripper commands,
object poses and subtask signals, and the subtask boundaries (MimicGen's convention)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..episodes import Episode, EpisodeSet
from ..sim.env import ControlledEnv
from ..sim.kinematics import ArmKinematics
from ..sim.tasks.base import Subtask


@dataclass
class SourceDemo:
    name: str
    target: np.ndarray  # (T, n_arms, 4, 4) commanded end-effector poses
    eef: np.ndarray  # (T, n_arms, 4, 4) actual end-effector poses
    gripper: np.ndarray  # (T, n_arms) gripper commands in [-1, 1]
    objects: dict[str, np.ndarray]  # name -> (T, 4, 4)
    signals: dict[str, np.ndarray]  # name -> (T,)

    @property
    def length(self) -> int:
        return len(self.gripper)


def _per_arm(poses: np.ndarray | None) -> np.ndarray | None:
    """(T, 4, 4) poses of one arm as (T, 1, 4, 4); (T, n_arms, 4, 4) as they are."""
    if poses is None:
        return None
    poses = np.asarray(poses, dtype=np.float64)
    return poses[:, None] if poses.ndim == 3 else poses


def load_sources(episodes: EpisodeSet, env: ControlledEnv) -> list[SourceDemo]:
    """Read every episode, filling what datagen_info lacks: end-effector poses by forward kinematics of the
    recorded joint states, target poses from the actions (joint targets through FK, delta actions applied
    to the recorded pose)."""
    arms = env.arms
    n = len(arms)
    kin = {arm: ArmKinematics(env.scene.model, env.scene.arm_specs[arm]) for arm in arms}
    out = []
    for ep in episodes:
        dg = ep.datagen
        eef = _per_arm(None if dg is None else dg.eef_pose)
        if eef is None:
            eef = np.stack([kin[a].fk(_arm_joints(ep, env, a)) for a in arms], axis=1)
        target = _per_arm(None if dg is None else dg.target_pose)
        if target is None:
            target = _targets_from_actions(ep, env, eef, kin)
        gripper = _gripper(ep, env)
        objects = {k: np.asarray(v) for k, v in (dg.object_poses.items() if dg is not None else [])}
        if not objects:
            objects = env.object_poses_of(ep.states)
        signals = {k: np.asarray(v) for k, v in (dg.subtask_term_signals.items() if dg is not None else [])}
        if eef.shape[1] != n or target.shape[1] != n:
            raise ValueError(
                f"demo {ep.name}: datagen_info poses are for {eef.shape[1]} arms, the task has {n}"
            )
        out.append(SourceDemo(ep.name, target, eef, gripper, objects, signals))
    return out


def _arm_joints(ep: Episode, env: ControlledEnv, arm: str) -> np.ndarray:
    return np.asarray(ep.states)[:, 1 + env.controllers[arm].qpos_idx]


def _gripper(ep: Episode, env: ControlledEnv) -> np.ndarray:
    dg = ep.datagen
    if dg is not None and dg.gripper_action is not None:
        g = np.asarray(dg.gripper_action, dtype=np.float64).reshape(len(ep), -1)
        if g.shape[1] == len(env.arms):
            return g
    k = env.dims_per_arm
    return np.asarray(ep.actions)[:, [i * k + k - 1 for i in range(len(env.arms))]]


def _targets_from_actions(ep: Episode, env: ControlledEnv, eef: np.ndarray, kin) -> np.ndarray:
    from ..geometry import axis_angle_to_matrix

    actions = np.asarray(ep.actions, dtype=np.float64)
    k = env.dims_per_arm
    out = np.empty_like(eef)
    for i, arm in enumerate(env.arms):
        a = actions[:, i * k : (i + 1) * k]
        if env.action_kind == "joint":
            out[:, i] = kin[arm].fk(a[:, :-1])
        elif env.action_kind == "abs_eef":
            out[:, i] = eef[:, i]
            out[:, i, :3, 3] = a[:, :3]
            out[:, i, :3, :3] = axis_angle_to_matrix(a[:, 3:6])
        else:
            ctrl = env.controllers[arm]
            out[:, i] = eef[:, i]
            out[:, i, :3, 3] += np.clip(a[:, :3], -1, 1) * ctrl.pos_scale
            R = axis_angle_to_matrix(np.clip(a[:, 3:6], -1, 1) * ctrl.rot_scale)
            out[:, i, :3, :3] = R @ eef[:, i, :3, :3]
    return out


def subtask_bounds(
    src: SourceDemo, subtasks: Sequence[Subtask], offsets: Sequence[int]
) -> list[tuple[int, int]]:
    """[start, end) of each of one arm's subtasks in a source demo: subtask k ends at the first 0->1
    transition of its signal after the previous end, shifted by `offsets[k]`; the last ends with the demo."""
    T = src.length
    bounds = []
    start = 0
    for k, sub in enumerate(subtasks):
        if k == len(subtasks) - 1 or sub.signal is None:
            end = T
        else:
            if sub.signal not in src.signals:
                raise KeyError(
                    f"demo {src.name}: datagen_info/subtask_term_signals has no {sub.signal!r}; "
                    f"has {sorted(src.signals)}"
                )
            sig = np.asarray(src.signals[sub.signal]).astype(np.int64)
            rises = np.flatnonzero(np.diff(sig, prepend=0) > 0)
            rises = rises[rises > start]
            if len(rises) == 0:
                raise ValueError(f"demo {src.name}: signal {sub.signal!r} never turns on after step {start}")
            end = int(np.clip(rises[0] + offsets[k], start + 1, T - (len(subtasks) - 1 - k)))
        bounds.append((start, end))
        start = end
    return bounds
