"""`stack_three`: three cubes of distinct colours stacked in a fixed colour order, red at the bottom, then
green, then blue (the paper's Three Block Stack; colour is causal, so colour jitter must stay off)."""

from __future__ import annotations

import math

import numpy as np

from ..expert import (
    CLOSE,
    OPEN,
    ArmProgram,
    Do,
    Expert,
    Hold,
    MoveTo,
    gripper_yaw,
    nearest_symmetric_yaw,
    top_down,
)
from ..mjcf import TABLE_TOP, box_object_xml, camera_xml, world_xml
from ..scene import Scene
from .base import Placement, Subtask, Task

HALF = 0.021  # cube half size (robosuite's stack cubes are 0.02-0.025)
ARM = "robot0"
ORDER = ("cube_red", "cube_green", "cube_blue")  # bottom to top
COLOURS = {
    "cube_red": (0.85, 0.12, 0.1, 1),
    "cube_green": (0.1, 0.7, 0.2, 1),
    "cube_blue": (0.12, 0.25, 0.85, 1),
}


def agentview_xml() -> str:
    return camera_xml("agentview", (0.62, 0.0, 1.42), (-0.12, 0.0, 0.8), fovy=50)


def on_top(scene: Scene, upper: str, lower: str, half: float = HALF) -> bool:
    """`upper` rests on `lower`: centred over it, one cube height above, touching it."""
    pu, _ = scene.object_pose(upper)
    pl, _ = scene.object_pose(lower)
    centred = np.linalg.norm(pu[:2] - pl[:2]) < half
    height_ok = abs((pu[2] - pl[2]) - 2 * half) < 0.008
    return bool(centred and height_ok and scene.in_contact(upper, lower))


def grasped(scene: Scene, arm: str, obj: str, lift: float = 0.01) -> bool:
    """Both fingers touch `obj` and it is off the table by `lift`."""
    names = scene.arm_specs[arm]
    obj_geoms = scene.entity_geoms(obj)
    touching = all(scene.geoms_in_contact(scene.body_geoms(f), obj_geoms) for f in names.finger_bodies)
    pos, _ = scene.object_pose(obj)
    return bool(touching and pos[2] > TABLE_TOP + HALF + lift)


def released(scene: Scene, arm: str, obj: str) -> bool:
    return not scene.in_contact(arm, obj)


class StackThree(Task):
    name = "stack_three"
    arms = {ARM: "robot0_"}
    objects = ORDER
    cameras = ("agentview", "robot0_eye_in_hand")
    horizon = 500
    colour_is_causal = True
    success_signals = ("stack_green", "stack_blue")
    symmetries = dict.fromkeys(ORDER, "cube")
    subtasks = (
        Subtask(ARM, "grasp_green", "cube_green"),
        Subtask(ARM, "stack_green", "cube_red"),
        Subtask(ARM, "grasp_blue", "cube_blue"),
        Subtask(ARM, None, "cube_green"),
    )

    def build_xml(self) -> str:
        cubes = "".join(box_object_xml(n, (HALF,) * 3, COLOURS[n]) for n in ORDER)
        return world_xml(
            self.name,
            arms=[("robot0_", (-0.56, 0.0, TABLE_TOP), 0.0)],
            bodies=cubes,
            cameras=agentview_xml(),
        )

    def placements(self) -> dict[str, Placement]:
        # Apart enough that the palm (0.18 m long) never brushes the tower while grasping the next cube.
        box = {"x": (-0.12, 0.12), "y": (-0.18, 0.18), "z": HALF, "radius": 0.065}
        return {n: Placement(**box) for n in ORDER}

    def signals(self, scene: Scene) -> dict[str, bool]:
        return {
            "grasp_green": grasped(scene, ARM, "cube_green"),
            "stack_green": on_top(scene, "cube_green", "cube_red") and released(scene, ARM, "cube_green"),
            "grasp_blue": grasped(scene, ARM, "cube_blue"),
            "stack_blue": on_top(scene, "cube_blue", "cube_green") and released(scene, ARM, "cube_blue"),
        }

    def success(self, scene: Scene) -> bool:
        return (
            on_top(scene, "cube_green", "cube_red")
            and on_top(scene, "cube_blue", "cube_green")
            and released(scene, ARM, "cube_blue")
            and released(scene, ARM, "cube_green")
        )

    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        steps = pick_and_place_steps(rng, "cube_green", "cube_red", HALF, HALF)
        steps += pick_and_place_steps(rng, "cube_blue", "cube_green", HALF, HALF)
        steps.append(Hold(OPEN, 4))
        return Expert({ARM: ArmProgram(ARM, steps)})


def pick_and_place_steps(
    rng: np.random.Generator, obj: str, support: str, obj_half: float, support_half: float, arm: str = ARM
) -> list:
    """Grasp `obj` from above and set it down centred on `support`, with demo-to-demo variation in speed,
    approach height and grasp depth, as a human teleoperator's demos would have."""
    speed = rng.uniform(0.014, 0.022)
    approach = rng.uniform(0.07, 0.11)
    grasp_dz = rng.uniform(-0.004, 0.004)
    memory: dict[str, float] = {}

    def above_obj(env):
        return _over(env, arm, obj, approach)

    def at_obj(env):
        return _over(env, arm, obj, grasp_dz)

    def remember_grasp(env):
        # The held object's height below the fingertip point and its yaw relative to the gripper.
        tcp = env.controllers[arm].eef_pose()
        pos, R = _pose(env, obj)
        memory["dz"] = tcp[2, 3] - pos[2]
        memory["rel_yaw"] = _yaw(R) - gripper_yaw(tcp)

    def place_pose(env, clearance):
        pos, R = _pose(env, support)
        current = gripper_yaw(env.controllers[arm].eef_pose())
        yaw = nearest_symmetric_yaw(_yaw(R) - memory["rel_yaw"], current)
        z = pos[2] + support_half + obj_half + memory["dz"] + clearance
        return top_down((pos[0], pos[1], z), yaw)

    def lifted(env):
        T = env.controllers[arm].eef_pose().copy()
        T[2, 3] = TABLE_TOP + 0.18
        return T

    return [
        MoveTo(above_obj, OPEN, speed=speed),
        MoveTo(at_obj, OPEN, speed=0.01, tol=0.004),
        Hold(CLOSE, 8),
        Do(remember_grasp),
        MoveTo(lifted, CLOSE, speed=speed),
        MoveTo(lambda env: place_pose(env, 0.05), CLOSE, speed=speed),
        MoveTo(lambda env: place_pose(env, 0.004), CLOSE, speed=0.008, tol=0.003, max_steps=60),
        Hold(OPEN, 6),
        MoveTo(lambda env: _raised(env, arm, 0.08), OPEN, speed=speed),
    ]


def _pose(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    T = env.scene.object_pose_matrix(name)
    return T[:3, 3].copy(), T[:3, :3].copy()


def _yaw(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def _over(env, arm: str, obj: str, dz: float) -> np.ndarray:
    pos, R = _pose(env, obj)
    current = gripper_yaw(env.controllers[arm].eef_pose())
    return top_down((pos[0], pos[1], pos[2] + dz), nearest_symmetric_yaw(_yaw(R), current))


def _raised(env, arm: str, dz: float) -> np.ndarray:
    T = env.controllers[arm].eef_pose().copy()
    T[2, 3] += dz
    return T
