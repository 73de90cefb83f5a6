"""What the built-in tasks share: the single-arm camera, open boxes (bins, baskets, sockets), the grasp and
rest predicates, the yaw helpers and the pick-and-place program. A new task is mostly declarations on top.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..expert import CLOSE, OPEN, Do, Hold, MoveTo, gripper_yaw, nearest_symmetric_yaw, top_down
from ..mjcf import TABLE_TOP, camera_xml, fmt
from ..panda import FINGER_TRAVEL
from ..scene import Scene

ARM = "robot0"
LIFT = 0.01  # how far above its resting height an object must be to count as lifted
REST_SPEED = 0.05  # m/s below which an object counts as resting
SINGLE_ARM_BASE = (-0.56, 0.0, TABLE_TOP)  # where a one-arm task's robot0 stands, facing +x
FINGER_PAD_INNER = 0.006  # a built-in finger pad's inner face sits this far from the centre at zero opening


# ---- model pieces ------------------------------------------------------------------------------------
def single_arm_agentview_xml() -> str:
    """The front view of the one-arm tasks: from across the table, looking down at the robot's workspace."""
    return camera_xml("agentview", (0.62, 0.0, 1.42), (-0.12, 0.0, 0.8), fovy=50)


def open_box_geoms(
    name: str,
    inner_half: tuple[float, float],
    *,
    floor: float,
    wall: float,
    height: float,
    rgba,
    walls_on_floor: bool,
    origin=(0.0, 0.0, 0.0),
    geom_class: str = "rocoda_fixture",
    material: str = "",
) -> str:
    """Geoms of an open box (a floor plate and four walls around `inner_half`), in the frame of the body
    that holds them, its floor's bottom at `origin`. `floor`/`wall` are half thicknesses; `height` is the
    walls' height above the floor's top (`walls_on_floor`) or above the floor's bottom."""
    ix, iy = inner_half
    ox, oy, oz = origin
    base = 2 * floor if walls_on_floor else 0.0
    wz = oz + base + height / 2
    mat = f' material="{material}"' if material else ""
    parts = {
        "floor": ((0.0, 0.0, oz + floor), (ix + 2 * wall, iy + 2 * wall, floor)),
        "wall_px": ((ix + wall, 0.0, wz), (wall, iy + 2 * wall, height / 2)),
        "wall_nx": ((-ix - wall, 0.0, wz), (wall, iy + 2 * wall, height / 2)),
        "wall_py": ((0.0, iy + wall, wz), (ix, wall, height / 2)),
        "wall_ny": ((0.0, -iy - wall, wz), (ix, wall, height / 2)),
    }
    return "".join(
        f'<geom name="{name}_{part}" type="box" pos="{fmt((ox + p[0], oy + p[1], p[2]))}" size="{fmt(s)}" '
        f'rgba="{fmt(rgba)}" class="{geom_class}"{mat}/>'
        for part, (p, s) in parts.items()
    )


# ---- predicates ----------------------------------------------------------------------------------------
def fingers_on(scene: Scene, arm: str, obj: str) -> bool:
    """Both fingers of `arm` touch `obj`."""
    obj_geoms = scene.entity_geoms(obj)
    return all(
        scene.geoms_in_contact(scene.body_geoms(f), obj_geoms) for f in scene.arm_specs[arm].finger_bodies
    )


def lifted(scene: Scene, obj: str, rest_height: float, lift: float = LIFT) -> bool:
    """`obj`'s centre is `lift` above where it rests on the table (`rest_height` above the table top)."""
    return bool(scene.object_pose(obj)[0][2] > TABLE_TOP + rest_height + lift)


def grasped(scene: Scene, arm: str, obj: str, rest_height: float, lift: float = LIFT) -> bool:
    """Both fingers touch `obj` and it is off the table (MimicGen's grasp signal)."""
    return lifted(scene, obj, rest_height, lift) and fingers_on(scene, arm, obj)  # the cheap test first


def released(scene: Scene, arm: str, obj: str) -> bool:
    return not scene.in_contact(arm, obj)


def touched_by_arm(scene: Scene, obj: str) -> bool:
    return any(scene.in_contact(arm, obj) for arm in scene.arm_specs)


def resting(scene: Scene, obj: str, speed: float = REST_SPEED) -> bool:
    return bool(np.linalg.norm(scene.data.qvel[scene.object_qvel_slice(obj)][:3]) < speed)


def in_frame(scene: Scene, obj: str, frame: str) -> np.ndarray:
    """`obj`'s centre in the frame of object `frame` (its full pose, not yaw only)."""
    T = scene.object_pose_matrix(frame)
    return T[:3, :3].T @ (scene.object_pose_matrix(obj)[:3, 3] - T[:3, 3])


# ---- yaw and poses ---------------------------------------------------------------------------------------
def yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_of(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation matrix) of an object."""
    T = env.scene.object_pose_matrix(name)
    return T[:3, 3].copy(), T[:3, :3].copy()


def grasp_pose(env, arm: str, obj: str, grip, above: float, period: float = math.pi) -> np.ndarray:
    """Top-down at the grasp point `grip` (in the object's frame), raised by `above`, fingers closing across
    the object's y axis; of the yaws the object's symmetry (`period`) allows, the one nearest the arm's."""
    T = env.scene.object_pose_matrix(obj)
    point = T[:3, :3] @ np.asarray(grip, dtype=float) + T[:3, 3]
    current = gripper_yaw(env.controllers[arm].eef_pose())
    yaw = nearest_symmetric_yaw(yaw_of(T[:3, :3]), current, period)
    return top_down(point + np.array([0.0, 0.0, above]), yaw)


def grasp_in_object(env, arm: str, obj: str) -> tuple[np.ndarray, float]:
    """Where the fingertip point sits in the held object's frame, and the wrist yaw relative to it."""
    T = env.scene.object_pose_matrix(obj)
    tcp = env.controllers[arm].eef_pose()
    offset = T[:3, :3].T @ (tcp[:3, 3] - T[:3, 3])
    return offset, gripper_yaw(tcp) - yaw_of(T[:3, :3])


def carry_pose(env, arm: str, centre, yaw: float, grip: np.ndarray, rel_yaw: float) -> np.ndarray:
    """The gripper pose that puts a held object, upright, at `centre` with heading `yaw`."""
    point = np.asarray(centre, dtype=float) + yaw_matrix(yaw) @ grip
    current = gripper_yaw(env.controllers[arm].eef_pose())
    return top_down(point, nearest_symmetric_yaw(yaw + rel_yaw, current, 2 * math.pi))


def raised(env, arm: str, dz: float) -> np.ndarray:
    T = env.controllers[arm].eef_pose().copy()
    T[2, 3] += dz
    return T


def at_height(env, arm: str, z: float) -> np.ndarray:
    T = env.controllers[arm].eef_pose().copy()
    T[2, 3] = z
    return T


def preshape_command(half_width: float, margin: float = 0.003) -> float:
    """The gripper action (in -1 open .. +1 closed, still negative: an open-gripper phase) that brings the
    built-in Panda's pads to `margin` outside an object `half_width` across: the fingers then close on it
    from there instead of slamming into it from wide open (a fast pad knocks a block over)."""
    opening = min(FINGER_TRAVEL, half_width + margin - FINGER_PAD_INNER)
    return float(min(-0.05, 1.0 - 2.0 * opening / FINGER_TRAVEL))


# ---- the pick-and-place program --------------------------------------------------------------------------
PlaceFn = Callable[[object], tuple[np.ndarray, float]]  # env -> (object centre, object yaw) to set it at


@dataclass(frozen=True)
class Style:
    """The demo-to-demo variation of a teleoperator: drawn once per demo (in this order)."""

    speed: float
    approach: float
    grasp_dz: float

    @classmethod
    def draw(cls, rng: np.random.Generator, approach=(0.07, 0.11), grasp_dz=(-0.004, 0.004)) -> Style:
        return cls(rng.uniform(0.014, 0.022), rng.uniform(*approach), rng.uniform(*grasp_dz))


def pick_and_place_steps(
    style: Style,
    obj: str,
    place: PlaceFn,
    *,
    arm: str = ARM,
    grip_xy=(0.0, 0.0),
    period: float = math.pi / 2,
    yaw_period: float | None = None,
    carry_z: float = TABLE_TOP + 0.18,
    clearance: float = 0.05,
    set_down: float = 0.004,
    settle_speed: float = 0.008,
    settle_tol: float = 0.003,
    open_steps: int = 6,
    retreat: float = 0.08,
    grasp_wrist_yaw: Callable[[object], float] | None = None,
    place_wrist_yaw: Callable[[object], float] | None = None,
    align_tol: float | None = None,
    preshape: float | None = None,
    level_carry: bool = False,
) -> list:
    """Grasp `obj` from above at `grip_xy` (its frame) `style.grasp_dz` off its centre's height, lift it to
    `carry_z`, carry it over the pose `place(env)` gives for its centre, `clearance` above it, lower it to
    `set_down` above, open and retreat by `retreat`. The grasp offset is measured when the fingers close,
    so the object lands where `place` says whatever the grasp was. `period`: the object's symmetry about
    its z axis for the grasp yaw; `yaw_period`: that for the place yaw (default `period`). For an object that
    looks the same at every yaw (a cylinder), `grasp_wrist_yaw(env)` / `place_wrist_yaw(env)` fix the wrist's
    yaw (modulo pi) at the grasp / at the place instead (`place`'s yaw is then ignored): the hand is long
    across its closing axis, and these keep it clear of what stands near. `preshape`: the object's half
    width across the fingers, to close them to just outside it before the grasp (see `preshape_command`).
    `level_carry`: carry over the place at `carry_z` and only then go down (clear of anything standing
    beside the place, such as an open lid), instead of heading straight for the hover point."""
    yaw_period = period if yaw_period is None else yaw_period
    grip = (grip_xy[0], grip_xy[1], style.grasp_dz)
    held: dict[str, object] = {}

    def remember(env):
        held["grip"], held["rel_yaw"] = grasp_in_object(env, arm, obj)

    def grasp_at(above):
        def goal(env):
            if grasp_wrist_yaw is None:
                return grasp_pose(env, arm, obj, grip, above, period)
            T = env.scene.object_pose_matrix(obj)
            point = T[:3, 3] + np.array([grip[0], grip[1], grip[2] + above])
            current = gripper_yaw(env.controllers[arm].eef_pose())
            return top_down(point, nearest_symmetric_yaw(grasp_wrist_yaw(env), current, math.pi))

        return goal

    def over_place(height):
        def goal(env):
            centre, yaw = place(env)
            if place_wrist_yaw is not None:
                # The object's heading that leaves the wrist at the yaw asked for.
                yaw = place_wrist_yaw(env) - held["rel_yaw"]
            # Of the place yaws the object's symmetry allows, the one nearest the object's heading now.
            now = yaw_of(env.scene.object_pose_matrix(obj)[:3, :3])
            yaw = nearest_symmetric_yaw(yaw, now, math.pi if place_wrist_yaw is not None else yaw_period)
            target = np.asarray(centre, dtype=float) + np.array([0.0, 0.0, height])
            return carry_pose(env, arm, target, yaw, held["grip"], held["rel_yaw"])

        return goal

    def at_carry_height(goal):
        def level(env):
            T = goal(env).copy()
            T[2, 3] = carry_z
            return T

        return level

    steps = [
        MoveTo(grasp_at(style.approach), OPEN, speed=style.speed),
        MoveTo(grasp_at(0.0), OPEN, speed=0.01, tol=0.004),
        *([Hold(preshape_command(preshape), 4)] if preshape is not None else []),
        Hold(CLOSE, 8),
        Do(remember),
        MoveTo(lambda env: at_height(env, arm, carry_z), CLOSE, speed=style.speed),
        *([MoveTo(at_carry_height(over_place(clearance)), CLOSE, speed=style.speed)] if level_carry else []),
        MoveTo(over_place(clearance), CLOSE, speed=style.speed),
    ]
    if align_tol is not None:
        # Hover until the object is over the place to within `align_tol`, measuring the grasp afresh every
        # step: the two fingers are servoed apart, so the held object shifts along the closing axis while
        # the arm accelerates, and a tight fit forgives no such shift.
        def realigned(env):
            remember(env)
            return over_place(clearance)(env)

        steps += [MoveTo(realigned, CLOSE, speed=0.01, tol=align_tol, max_steps=40, track=True)]
    steps += [
        MoveTo(over_place(set_down), CLOSE, speed=settle_speed, tol=settle_tol, max_steps=60),
        Hold(OPEN, open_steps),
        MoveTo(lambda env: raised(env, arm, retreat), OPEN, speed=style.speed),
    ]
    return steps
