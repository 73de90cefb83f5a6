"""`stack_three`: three cubes of distinct colours stacked in a fixed colour order, red at the bottom, then
green, then blue (the paper's Three Block Stack; colour is causal, so colour jitter must stay off)."""

from __future__ import annotations

import numpy as np

from ..expert import OPEN, ArmProgram, Expert, Hold
from ..mjcf import box_object_xml, world_xml
from ..scene import Scene
from .base import Placement, Subtask, Task
from .vocabulary import (
    ARM,
    SINGLE_ARM_BASE,
    Style,
    pick_and_place_steps,
    released,
    single_arm_agentview_xml,
    yaw_of,
)
from .vocabulary import grasped as grasped_above

HALF = 0.021  # cube half size (robosuite's stack cubes are 0.02-0.025)
ORDER = ("cube_red", "cube_green", "cube_blue")  # bottom to top
COLOURS = {
    "cube_red": (0.85, 0.12, 0.1, 1),
    "cube_green": (0.1, 0.7, 0.2, 1),
    "cube_blue": (0.12, 0.25, 0.85, 1),
}


def on_top(scene: Scene, upper: str, lower: str, half: float = HALF) -> bool:
    """`upper` rests on `lower`: centred over it, one cube height above, touching it."""
    pu, _ = scene.object_pose(upper)
    pl, _ = scene.object_pose(lower)
    centred = np.linalg.norm(pu[:2] - pl[:2]) < half
    height_ok = abs((pu[2] - pl[2]) - 2 * half) < 0.008
    return bool(centred and height_ok and scene.in_contact(upper, lower))


def grasped(scene: Scene, arm: str, obj: str, lift: float = 0.01) -> bool:
    """Both fingers touch `obj` and it is off the table by `lift`."""
    return grasped_above(scene, arm, obj, HALF, lift)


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
            arms=[("robot0_", SINGLE_ARM_BASE, 0.0)],
            bodies=cubes,
            cameras=single_arm_agentview_xml(),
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
        steps = pick_and_place_steps(Style.draw(rng), "cube_green", on_cube("cube_red"))
        steps += pick_and_place_steps(Style.draw(rng), "cube_blue", on_cube("cube_green"))
        steps.append(Hold(OPEN, 4))
        return Expert({ARM: ArmProgram(ARM, steps)})


def on_cube(support: str):
    """Where a cube goes to sit on `support`: centred one cube height above it, turned its way."""

    def place(env):
        T = env.scene.object_pose_matrix(support)
        return T[:3, 3] + np.array([0.0, 0.0, 2 * HALF]), yaw_of(T[:3, :3])

    return place
