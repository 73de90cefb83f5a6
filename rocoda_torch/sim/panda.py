"""A 7-DoF arm with Franka Panda kinematics and a parallel gripper, written as MJCF from the published
modified-DH table (Craig convention), with primitive geoms only (no downloaded meshes).

Each DH row (a, d, alpha) gives the transform from link i-1 to link i as
RotX(alpha) * TransX(a) * TransZ(d) * RotZ(q_i), so link i sits at (a, -d sin(alpha), d cos(alpha)) in its
parent, rotated by alpha about x, and joint i turns about the link's own z axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .arms import ArmSpec

# (a, d, alpha) per joint, then the flange; Franka's published parameters.
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107
JOINT_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
READY_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
FINGER_TRAVEL = 0.04  # metres per finger
HAND_TO_TCP = 0.1034  # flange to the point between the fingertips
EYE_POS = (0.065, 0.0, 0.06)  # wrist camera, in the hand frame: beside the palm, below its edge
# Position-servo gains per joint, stiff enough that the arm covers most of a commanded delta within one
# 50 ms control step (as robosuite's OSC does); the shoulder carries the most inertia.
KP = (4800.0, 4800.0, 4000.0, 4000.0, 2000.0, 1600.0, 1200.0)
KV = (192.0, 192.0, 160.0, 160.0, 80.0, 64.0, 48.0)
LINK_RADIUS = (0.06, 0.06, 0.055, 0.055, 0.05, 0.045, 0.04)
# Finger servo: a closed finger pushes with about GRIP_KP * opening, up to GRIP_FORCE newtons (the real
# hand holds 70 N in all); a soft grip lets a long object pivot out of an off-centre grasp.
GRIP_KP = 3000.0
GRIP_FORCE = 35.0
LINK_MASS = (4.0, 3.5, 3.0, 2.5, 2.0, 1.5, 0.8)


@dataclass(frozen=True)
class ArmNames:
    """MJCF names of one arm's parts, all under a common prefix such as 'robot0_'."""

    prefix: str

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(f"{self.prefix}joint{i}" for i in range(1, 8))

    @property
    def fingers(self) -> tuple[str, str]:
        return (f"{self.prefix}finger_joint1", f"{self.prefix}finger_joint2")

    @property
    def actuators(self) -> tuple[str, ...]:
        return tuple(f"{self.prefix}act{i}" for i in range(1, 8))

    @property
    def gripper_actuators(self) -> tuple[str, str]:
        return (f"{self.prefix}finger_act1", f"{self.prefix}finger_act2")

    @property
    def base(self) -> str:
        return f"{self.prefix}base"

    @property
    def hand(self) -> str:
        return f"{self.prefix}hand"

    @property
    def finger_bodies(self) -> tuple[str, str]:
        return (f"{self.prefix}left_finger", f"{self.prefix}right_finger")

    @property
    def tcp_site(self) -> str:
        return f"{self.prefix}grip_site"

    @property
    def eye_camera(self) -> str:
        return f"{self.prefix}eye_in_hand"


def panda_arm(prefix: str, name: str = "") -> ArmSpec:
    """The spec of a built-in Panda written by `arm_body_xml(prefix, ...)`: position-servo joints, fingers
    open at 0.04 m each for gripper -1 and closed at 0 for +1."""
    names = ArmNames(prefix)
    return ArmSpec(
        joints=names.joints,
        actuators=names.actuators,
        fingers=names.fingers,
        gripper_actuators=names.gripper_actuators,
        base=names.base,
        hand=names.hand,
        tcp_site=names.tcp_site,
        limits=JOINT_LIMITS,
        ready=READY_Q,
        drive="position",
        gripper_open=(FINGER_TRAVEL, FINGER_TRAVEL),
        gripper_closed=(0.0, 0.0),
        finger_bodies=names.finger_bodies,
        name=name or prefix.rstrip("_"),
    )


def _fmt(values) -> str:
    return " ".join(f"{v:.12g}" for v in values)


def _axis_angle_quat(axis: tuple[float, float, float], angle: float) -> tuple[float, ...]:
    s = math.sin(angle / 2)
    return (math.cos(angle / 2), axis[0] * s, axis[1] * s, axis[2] * s)


def _link_origin(a: float, d: float, alpha: float) -> tuple[float, float, float]:
    return (a, -d * math.sin(alpha), d * math.cos(alpha))


def arm_body_xml(prefix: str, base_pos, base_yaw: float = 0.0, colour: str = "0.9 0.9 0.92 1") -> str:
    """The arm's kinematic tree as an MJCF <body> string, mounted at `base_pos` facing `base_yaw`."""
    names = ArmNames(prefix)
    origins = [_link_origin(*row) for row in DH] + [(0.0, 0.0, FLANGE_D)]
    opening = []
    closing = []
    base_quat = _axis_angle_quat((0, 0, 1), base_yaw)
    opening.append(
        f'<body name="{names.base}" pos="{_fmt(base_pos)}" quat="{_fmt(base_quat)}">'
        f'<geom name="{prefix}base_geom" type="cylinder" size="0.08 0.03" pos="0 0 0.03" '
        f'rgba="{colour}" class="rocoda_arm"/>'
    )
    closing.append("</body>")
    for i, (a, d, alpha) in enumerate(DH):
        pos = _link_origin(a, d, alpha)
        quat = _axis_angle_quat((1, 0, 0), alpha)
        lo, hi = JOINT_LIMITS[i]
        # The link capsule runs from this joint's origin to the next one's, expressed in this link's frame.
        child = origins[i + 1]
        seg_len = math.dist((0, 0, 0), child)
        if seg_len > 1e-6:
            shape = f'type="capsule" fromto="0 0 0 {_fmt(child)}" size="{LINK_RADIUS[i]}"'
        else:
            shape = f'type="sphere" size="{LINK_RADIUS[i]}"'
        opening.append(
            f'<body name="{prefix}link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">'
            f'<joint name="{names.joints[i]}" axis="0 0 1" range="{lo} {hi}" damping="2" armature="0.1"/>'
            f'<geom name="{prefix}link{i + 1}_geom" {shape} mass="{LINK_MASS[i]}" rgba="{colour}" '
            f'class="rocoda_arm"/>'
        )
        closing.append("</body>")
    # The hand sits on the flange, turned -45 degrees about z as on the real robot.
    hand_quat = _axis_angle_quat((0, 0, 1), -math.pi / 4)
    opening.append(
        f'<body name="{names.hand}" pos="0 0 {FLANGE_D}" quat="{_fmt(hand_quat)}" gravcomp="1">'
        f'<geom name="{prefix}hand_geom" type="box" size="0.02 0.09 0.025" pos="0 0 0.03" mass="0.6" '
        f'rgba="{colour}" class="rocoda_arm"/>'
        f'<site name="{names.tcp_site}" pos="0 0 {HAND_TO_TCP}" size="0.005" rgba="1 0 0 0.5" group="4"/>'
        f'<camera name="{names.eye_camera}" pos="{_fmt(EYE_POS)}" xyaxes="{_EYE_XYAXES}" fovy="75"/>'
        + _finger_xml(names, +1)
        + _finger_xml(names, -1)
    )
    closing.append("</body>")
    return "".join(opening) + "".join(reversed(closing))


def _eye_xyaxes() -> str:
    # The wrist camera sits beside the hand and looks at the fingertip point (cameras look along -z).
    pos, target, up = np.array(EYE_POS), np.array([0.0, 0, HAND_TO_TCP + 0.05]), np.array([-1.0, 0, 0])
    back = (pos - target) / np.linalg.norm(pos - target)
    x = np.cross(up, back)
    x /= np.linalg.norm(x)
    return _fmt(np.concatenate((x, np.cross(back, x))))


_EYE_XYAXES = _eye_xyaxes()


def _finger_xml(names: ArmNames, side: int) -> str:
    """One finger on a slide joint along the hand's y axis; pads high-friction so a grasp holds."""
    index = 1 if side > 0 else 2
    body = names.finger_bodies[index - 1]
    joint = names.fingers[index - 1]
    return (
        f'<body name="{body}" pos="0 0 0.0584" gravcomp="1">'
        f'<joint name="{joint}" type="slide" axis="0 {side} 0" range="0 {FINGER_TRAVEL}" damping="5" '
        f'armature="0.01"/>'
        f'<geom name="{body}_geom" type="box" size="0.01 0.006 0.026" pos="0 {side * 0.012} 0.026" '
        f'mass="0.05" '
        f'rgba="0.25 0.25 0.28 1" class="rocoda_finger"/>'
        f"</body>"
    )


def arm_actuator_xml(prefix: str) -> str:
    names = ArmNames(prefix)
    parts = []
    for i, (joint, act) in enumerate(zip(names.joints, names.actuators, strict=True)):
        lo, hi = JOINT_LIMITS[i]
        parts.append(
            f'<position name="{act}" joint="{joint}" kp="{KP[i]}" kv="{KV[i]}" ctrlrange="{lo} {hi}" '
            f'forcerange="-150 150"/>'
        )
    for joint, act in zip(names.fingers, names.gripper_actuators, strict=True):
        parts.append(
            f'<position name="{act}" joint="{joint}" kp="{GRIP_KP}" kv="20" ctrlrange="0 {FINGER_TRAVEL}" '
            f'forcerange="-{GRIP_FORCE} {GRIP_FORCE}"/>'
        )
    return "".join(parts)


def arm_defaults_xml() -> str:
    """Collision classes: arm links collide with objects and the table but not with each other."""
    return (
        '<default class="rocoda_arm"><geom contype="2" conaffinity="1" group="1" friction="0.8 0.01 0.001"/>'
        "</default>"
        '<default class="rocoda_finger"><geom contype="2" conaffinity="1" group="1" friction="2 0.05 0.001" '
        'condim="4" solref="0.01 1" solimp="0.95 0.99 0.001"/></default>'
    )


def ready_qpos() -> np.ndarray:
    return np.array(READY_Q, dtype=np.float64)
