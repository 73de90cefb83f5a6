"""`coffee`: pick a coffee pod, insert it into the machine's pod holder and close the machine's lid (the
paper's Coffee, after MimicGen's).

The machine is one object: a heavy free body (its base, the pod holder, two rails and a back tower) with
the lid on a hinge joint, so the lid's angle is part of the machine's state (it travels with the machine
when CausalResample takes the machine from another demo, and is in the machine's `object` observation).
The lid's hinge is on the robot's side of the holder; it starts open, tipped just past upright towards the
robot and resting on its joint limit, so the robot closes it by pushing it over and pressing it down. The
holder is a square cup 4 mm wider than the pod on every side; the inserted pod's top stands just under the
closed lid, so the lid only closes over a pod that is fully in.
"""

from __future__ import annotations

import math

import numpy as np

from ..expert import CLOSE, ArmProgram, Expert, Hold, MoveTo, top_down
from ..mjcf import TABLE_TOP, cylinder_object_xml, fmt, world_xml
from ..scene import Scene
from .base import Placement, PlacementVariants, Subtask, Task
from .vocabulary import (
    ARM,
    SINGLE_ARM_BASE,
    Style,
    grasped,
    in_frame,
    pick_and_place_steps,
    raised,
    single_arm_agentview_xml,
    touched_by_arm,
    yaw_matrix,
    yaw_of,
)

POD_RADIUS, POD_HALF = 0.018, 0.025
MACHINE = "coffee_machine"
LID_JOINT = "coffee_machine_lid_hinge"

# The machine's frame: origin on the table under the base's centre, x away from the robot (at yaw 0).
BASE_HALF = (0.1, 0.085, 0.01)
BASE_X = 0.015
HOLDER_X = 0.02  # centre of the pod holder
HOLDER_FLOOR = 0.05  # height of the holder's floor above the table
HOLDER_INNER = POD_RADIUS + 0.004  # half width of the holder's square cup
HOLDER_WALL = 0.003  # half thickness
HOLDER_DEPTH = 0.026
# The rails the closed lid rests on, either side of the holder, wider apart than the open fingers' span.
RAIL_Y, RAIL_HALF = 0.072, (0.06, 0.006)
LID_REST = HOLDER_FLOOR + 2 * POD_HALF + 0.004  # the closed lid's bottom: just over an inserted pod
HINGE_X = -0.045
LID_HALF = (0.055, 0.08, 0.004)
LID_OPEN = math.radians(105)  # past upright, so it rests on its limit until pushed
OPEN_LID_TOP = LID_REST + 2 * LID_HALF[0] * math.sin(LID_OPEN) + 0.01  # above the table
LID_CLOSED_BELOW = 0.08  # radians: the lid counts as closed under this angle
MACHINE_MASS = 3.0
MACHINE_RGBA = (0.2, 0.2, 0.22, 1)
HOLDER_RGBA = (0.75, 0.75, 0.78, 1)
LID_RGBA = (0.55, 0.1, 0.1, 1)
POD_RGBA = (0.85, 0.65, 0.15, 1)


def machine_xml() -> str:
    """The machine's body: base, pedestal, holder cup, rails, back tower, and the hinged lid."""
    ped_half = HOLDER_INNER + 2 * HOLDER_WALL
    ped_z = BASE_HALF[2] * 2
    boxes = {
        "base": ((BASE_X, 0.0, BASE_HALF[2]), BASE_HALF, MACHINE_RGBA),
        "pedestal": (
            (HOLDER_X, 0.0, (ped_z + HOLDER_FLOOR) / 2),
            (ped_half, ped_half, (HOLDER_FLOOR - ped_z) / 2),
            MACHINE_RGBA,
        ),
        "tower": ((0.1, 0.0, 0.1), (0.012, 0.08, 0.09), MACHINE_RGBA),
    }
    inner, w, h = HOLDER_INNER, HOLDER_WALL, HOLDER_DEPTH / 2
    wz = HOLDER_FLOOR + h
    boxes |= {
        "holder_px": ((HOLDER_X + inner + w, 0.0, wz), (w, inner + 2 * w, h), HOLDER_RGBA),
        "holder_nx": ((HOLDER_X - inner - w, 0.0, wz), (w, inner + 2 * w, h), HOLDER_RGBA),
        "holder_py": ((HOLDER_X, inner + w, wz), (inner, w, h), HOLDER_RGBA),
        "holder_ny": ((HOLDER_X, -inner - w, wz), (inner, w, h), HOLDER_RGBA),
    }
    rail_h = (LID_REST - ped_z) / 2
    for side, name in ((1, "rail_l"), (-1, "rail_r")):
        boxes[name] = (
            (0.01, side * RAIL_Y, ped_z + rail_h),
            (RAIL_HALF[0], RAIL_HALF[1], rail_h),
            MACHINE_RGBA,
        )
    geoms = "".join(
        f'<geom name="{MACHINE}_{n}" type="box" pos="{fmt(p)}" size="{fmt(s)}" rgba="{fmt(c)}" '
        f'class="rocoda_object" mass="{MACHINE_MASS / len(boxes):.4g}"/>'
        for n, (p, s, c) in boxes.items()
    )
    lid = (
        f'<body name="{MACHINE}_lid" pos="{fmt((HINGE_X, 0.0, LID_REST + LID_HALF[2]))}">'
        f'<joint name="{LID_JOINT}" type="hinge" axis="0 -1 0" range="-0.02 {LID_OPEN:.4f}" damping="0.02" '
        'armature="0.001"/>'
        f'<geom name="{MACHINE}_lid_geom" type="box" pos="{fmt((LID_HALF[0], 0.0, 0.0))}" '
        f'size="{fmt(LID_HALF)}" rgba="{fmt(LID_RGBA)}" class="rocoda_object" mass="0.08"/>'
        f'<geom name="{MACHINE}_lid_handle" type="box" '
        f'pos="{fmt((2 * LID_HALF[0] - 0.01, 0, LID_HALF[2] + 0.006))}" '
        f'size="0.008 0.03 0.006" rgba="{fmt(LID_RGBA)}" class="rocoda_object" mass="0.01"/>'
        "</body>"
    )
    return f'<body name="{MACHINE}" pos="0 0 1"><freejoint name="{MACHINE}_joint"/>{geoms}{lid}</body>'


def lid_angle(scene: Scene) -> float:
    return scene.joint_position(LID_JOINT)


def pod_inserted(scene: Scene) -> bool:
    """The pod's centre is inside the holder's cup, its bottom on the holder floor, upright."""
    p = in_frame(scene, "coffee_pod", MACHINE)
    inside = abs(p[0] - HOLDER_X) < HOLDER_INNER and abs(p[1]) < HOLDER_INNER
    seated = abs(p[2] - (HOLDER_FLOOR + POD_HALF)) < 0.006
    up = scene.object_pose_matrix("coffee_pod")[2, 2] > 0.97
    return bool(inside and seated and up and scene.in_contact("coffee_pod", MACHINE))


def lid_closed(scene: Scene) -> bool:
    return lid_angle(scene) < LID_CLOSED_BELOW


class Coffee(PlacementVariants, Task):
    name = "coffee"
    arms = {ARM: "robot0_"}
    objects = ("coffee_pod", MACHINE)
    cameras = ("agentview", "robot0_eye_in_hand")
    horizon = 500
    colour_is_causal = False
    symmetries = {"coffee_pod": 0}
    success_signals = ("insert", "lid_closed")
    subtasks = (
        Subtask(ARM, "grasp", "coffee_pod"),
        Subtask(ARM, "insert", MACHINE),
        Subtask(ARM, None, MACHINE),
    )

    def build_xml(self) -> str:
        pod = cylinder_object_xml("coffee_pod", POD_RADIUS, POD_HALF, POD_RGBA, mass=0.05)
        return world_xml(
            self.name,
            arms=[("robot0_", SINGLE_ARM_BASE, 0.0)],
            bodies=machine_xml() + pod,
            cameras=single_arm_agentview_xml(),
        )

    def placements(self) -> dict[str, Placement]:
        # D0 as MimicGen's: small boxes, the machine facing the robot; D1 wider, the machine turned too.
        if self.placement == "D0":
            machine = Placement(x=(0.05, 0.1), y=(0.08, 0.16), yaw=(-0.15, 0.15), z=0.0, radius=0.11)
            pod = Placement(x=(-0.06, 0.04), y=(-0.22, -0.1), z=POD_HALF, radius=0.03)
        else:
            machine = Placement(x=(0.0, 0.14), y=(0.02, 0.2), yaw=(-0.5, 0.5), z=0.0, radius=0.11)
            pod = Placement(x=(-0.16, 0.06), y=(-0.24, -0.04), z=POD_HALF, radius=0.03)
        return {MACHINE: machine, "coffee_pod": pod}

    def place_objects(self, scene: Scene, rng: np.random.Generator, max_tries: int = 1000) -> None:
        super().place_objects(scene, rng, max_tries)
        scene.set_joint_position(LID_JOINT, LID_OPEN)

    def signals(self, scene: Scene) -> dict[str, bool]:
        inserted = pod_inserted(scene)
        return {
            "grasp": grasped(scene, ARM, "coffee_pod", POD_HALF),
            "insert": inserted and not scene.in_contact(ARM, "coffee_pod"),
            "lid_closed": lid_closed(scene),
        }

    def success(self, scene: Scene) -> bool:
        return pod_inserted(scene) and lid_closed(scene) and not touched_by_arm(scene, "coffee_pod")

    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        # Held at its middle (a pod held by its top swings on the pads), let go a centimetre above the
        # holder's floor, where the fingertips are still above the rim.
        style = Style.draw(rng, approach=(0.06, 0.1), grasp_dz=(0.002, 0.008))

        def in_holder(env):
            T = env.scene.object_pose_matrix(MACHINE)
            centre = T[:3, :3] @ np.array([HOLDER_X, 0.0, HOLDER_FLOOR + POD_HALF]) + T[:3, 3]
            return centre, 0.0

        def across_machine(env):
            # The hand is long across the fingers' closing axis: keep that axis along the machine's y so the
            # hand stays clear of the open lid and the back tower while it lowers the pod in.
            return yaw_of(env.scene.object_pose_matrix(MACHINE)[:3, :3])

        def along_machine(env):
            # At the pod, the hand long along the machine's x: pointing away from the machine.
            return across_machine(env) + math.pi / 2

        steps = pick_and_place_steps(
            style,
            "coffee_pod",
            in_holder,
            grasp_wrist_yaw=along_machine,
            place_wrist_yaw=across_machine,
            carry_z=TABLE_TOP + OPEN_LID_TOP + 0.09,  # over the open lid's edge, whichever way it comes
            set_down=0.012,
            align_tol=0.002,
            level_carry=True,
            retreat=0.05,
        )
        steps += close_lid_steps(rng, style)
        steps.append(Hold(CLOSE, 4))
        return Expert({ARM: ArmProgram(ARM, steps)})


def close_lid_steps(rng: np.random.Generator, style: Style) -> list:
    """Push the open lid over its hinge with the closed fingers, then press it shut from above."""
    push_height = rng.uniform(0.06, 0.075)  # above the hinge, on the lid's face
    press_x = rng.uniform(0.0, 0.02)  # along the closed lid, past the holder's centre

    def in_machine(env, point) -> np.ndarray:
        T = env.scene.object_pose_matrix(MACHINE)
        return T[:3, :3] @ np.asarray(point) + T[:3, 3]

    def wrist_yaw(env) -> float:
        # Fingers closing along the lid's width: the closed pair is a paddle facing the lid and the hand, long
        # across the closing axis, stays clear of the lid above it.
        return yaw_of(env.scene.object_pose_matrix(MACHINE)[:3, :3])

    def at(point):
        return lambda env: top_down(in_machine(env, point), wrist_yaw(env))

    hinge_z = LID_REST + LID_HALF[2]
    over_lid = hinge_z + 2 * LID_HALF[0] + 0.03  # fingertips clear of the open lid's top edge
    face = HINGE_X + push_height / math.tan(LID_OPEN) - 0.045  # in front of the open lid's face
    return [
        MoveTo(at((HOLDER_X, 0.0, over_lid)), CLOSE, speed=style.speed),
        MoveTo(at((face, 0.0, over_lid)), CLOSE, speed=style.speed),
        MoveTo(at((face, 0.0, hinge_z + push_height)), CLOSE, speed=0.012),
        MoveTo(at((HINGE_X + 0.035, 0.0, hinge_z + push_height)), CLOSE, speed=0.008, max_steps=60),
        MoveTo(at((HOLDER_X + press_x, 0.0, hinge_z + 0.05)), CLOSE, speed=0.012),
        MoveTo(
            at((HOLDER_X + press_x, 0.0, hinge_z + LID_HALF[2] + 0.004)), CLOSE, speed=0.006, max_steps=40
        ),
        Hold(CLOSE, 4),
        MoveTo(lambda env: raised(env, ARM, 0.1), CLOSE, speed=style.speed),
    ]


__all__ = ["Coffee", "lid_angle", "lid_closed", "pod_inserted", "yaw_matrix"]
