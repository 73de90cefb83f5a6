"""`ArmSpec`: what the simulator needs to know about one arm, as a description rather than a module.

Every stage that drives, reads or resamples an arm goes through its spec: the MJCF names of its joints,
actuators, fingers and tool site, its joint limits and ready pose, how its actuators are driven, and which
actuator command opens or closes its gripper. The built-in Panda is one spec (`sim/panda.py`); arms of a
robosuite / MimicGen / LIBERO model file are discovered into specs (`sim/robosuite_names.py`) or given by
the user.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

DRIVES = ("position", "torque")


@dataclass(frozen=True)
class ArmSpec:
    """One arm: `joints` (its degrees of freedom, base to tip), `actuators` (one per joint, same order),
    `fingers` (the gripper's joints) and `gripper_actuators`, `base` (the root body of the arm's subtree:
    every geom below it belongs to the arm), `hand` (the body that carries the end-effector pose),
    `tcp_site` (the tool point the end-effector pose is of), `limits` and `ready` (a joint configuration
    for resets and the null-space pull), `drive` ('position': the actuators are joint position servos;
    'torque': they are motors and the controller computes torques), `gripper_open` / `gripper_closed`
    (the actuator command of each gripper actuator for gripper action -1 / +1) and `finger_bodies` (the
    bodies whose geoms grasp)."""

    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    fingers: tuple[str, ...]
    gripper_actuators: tuple[str, ...]
    base: str
    hand: str
    tcp_site: str
    limits: tuple[tuple[float, float], ...]
    ready: tuple[float, ...]
    drive: str = "position"
    gripper_open: tuple[float, ...] = ()
    gripper_closed: tuple[float, ...] = ()
    finger_bodies: tuple[str, ...] = ()
    # Normalised gripper command change per control step (robosuite's grippers walk their command towards
    # the sign of the action, 0.2 a step for the Panda and Robotiq grippers); None sets it at once.
    gripper_speed: float | None = None
    name: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.drive not in DRIVES:
            raise ValueError(
                f"arm {self.name or self.base!r}: drive must be one of {DRIVES}, got {self.drive!r}"
            )
        n = len(self.joints)
        for label, value in (("actuators", self.actuators), ("limits", self.limits), ("ready", self.ready)):
            if len(value) != n:
                raise ValueError(
                    f"arm {self.name or self.base!r}: {label} has {len(value)} entries, expected {n} "
                    f"(one per joint)"
                )
        for label, value in (("gripper_open", self.gripper_open), ("gripper_closed", self.gripper_closed)):
            if len(value) != len(self.gripper_actuators):
                raise ValueError(
                    f"arm {self.name or self.base!r}: {label} has {len(value)} entries, expected "
                    f"{len(self.gripper_actuators)} (one per gripper actuator)"
                )

    @property
    def dof(self) -> int:
        return len(self.joints)

    def check(self, model: mujoco.MjModel) -> None:
        """Raise KeyError naming the first part of the spec that the model does not have."""
        kinds = (
            (mujoco.mjtObj.mjOBJ_JOINT, (*self.joints, *self.fingers)),
            (mujoco.mjtObj.mjOBJ_ACTUATOR, (*self.actuators, *self.gripper_actuators)),
            (mujoco.mjtObj.mjOBJ_BODY, (self.base, self.hand, *self.finger_bodies)),
            (mujoco.mjtObj.mjOBJ_SITE, (self.tcp_site,)),
        )
        for kind, names in kinds:
            for n in names:
                if mujoco.mj_name2id(model, kind, n) < 0:
                    what = kind.name[6:].lower()
                    raise KeyError(f"arm {self.name or self.base!r}: the model has no {what} named {n!r}")

    def gripper_command(self, gripper: float) -> np.ndarray:
        """Actuator commands for a gripper action in [-1 (open), +1 (closed)]."""
        s = (float(np.clip(gripper, -1.0, 1.0)) + 1.0) / 2.0
        lo, hi = np.asarray(self.gripper_open), np.asarray(self.gripper_closed)
        return lo + s * (hi - lo)


def joint_addresses(model: mujoco.MjModel, joints) -> tuple[np.ndarray, np.ndarray]:
    """(qpos addresses, dof addresses) of named one-dof joints."""
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
    return (
        np.array([model.jnt_qposadr[j] for j in ids], dtype=np.int64),
        np.array([model.jnt_dofadr[j] for j in ids], dtype=np.int64),
    )


def name_ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names) -> np.ndarray:
    return np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=np.int64)
