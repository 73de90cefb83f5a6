"""`transport`: the paper's Transport (robosuite's TwoArmTransport). robot0 lifts the lid off `start_bin`,
sets it down on the table and picks up the hammer that lay under it; robot1 meanwhile moves the cube from
`bin_back` into `bin_front`. Then the handover: robot1 grasps the hammer's free end, robot0 lets go and
retracts, and robot1 puts the hammer in `target_bin`.

The arms, the hammer, the handover and robot1's bins are those of `transport_handover`; this task adds the
lidded start bin and the back bin the cube starts in.
"""

from __future__ import annotations

import math

import numpy as np

from ..expert import CLOSE, OPEN, ArmProgram, Do, Expert, Hold, MoveTo, top_down
from ..mjcf import TABLE_TOP, fmt
from ..scene import Scene
from .base import Placement, PlacementVariants, Subtask, Task
from .transport_handover import (
    BIN_FLOOR,
    CUBE_HALF,
    GIVER,
    HANDLE_HALF,
    HEAD_HALF,
    TAKER,
    TransportHandover,
    bin_xml,
    cube_steps,
    giver_steps,
    handover_bodies_xml,
    inside_bin,
    remember_ready_yaw,
    taker_handover_steps,
    two_arm_world_xml,
)
from .vocabulary import (
    fingers_on,
    grasp_in_object,
    grasp_pose,
    lifted,
    open_box_geoms,
    raised,
    resting,
    touched_by_arm,
    yaw_of,
)

# The lidded bin the hammer starts in, on robot0's side: deep enough that the lid clears the hammer's head,
# wide enough across that the hand (long across its fingers) fits between its walls.
START_BIN = "start_bin"
START_CENTRE, START_INNER = (-0.25, 0.0), (0.15, 0.1)
START_WALL, START_HEIGHT = 0.006, 0.065
START_RGBA = (0.6, 0.45, 0.25, 1)
# The lid: a plate resting on the start bin's walls, with a handle on top.
LID_PLATE = (START_INNER[0] + 2 * START_WALL + 0.004, START_INNER[1] + 2 * START_WALL + 0.004, 0.005)
LID_HANDLE = (0.03, 0.012, 0.014)
LID_MASS = 0.15
LID_RGBA = (0.45, 0.3, 0.15, 1)
LID_SPOT = (-0.25, -0.29)  # where robot0 sets the lid down, beside the bin
# The bin the cube starts in, on robot1's side.
# Wide enough that the open fingers clear its walls wherever the cube sits in it.
BACK_BIN, BACK_CENTRE, BACK_INNER = "bin_back", (0.3, 0.0), (0.1, 0.1)
BACK_RGBA = (0.7, 0.35, 0.35, 1)
REST_IN_BIN = TABLE_TOP + 2 * BIN_FLOOR  # the top of a bin's floor


def lid_xml() -> str:
    plate = f'<geom name="lid_plate" type="box" size="{fmt(LID_PLATE)}" rgba="{fmt(LID_RGBA)}" '
    plate += f'mass="{LID_MASS * 0.8:.4g}" class="rocoda_object"/>'
    handle_z = LID_PLATE[2] + LID_HANDLE[2]
    handle = (
        f'<geom name="lid_handle" type="box" size="{fmt(LID_HANDLE)}" pos="0 0 {handle_z:.4g}" '
        f'rgba="0.3 0.2 0.1 1" mass="{LID_MASS * 0.2:.4g}" class="rocoda_object"/>'
    )
    return f'<body name="lid" pos="0 0 1"><freejoint name="lid_joint"/>{plate}{handle}</body>'


def start_bin_xml() -> str:
    geoms = open_box_geoms(
        START_BIN,
        START_INNER,
        floor=BIN_FLOOR,
        wall=START_WALL,
        height=START_HEIGHT,
        rgba=START_RGBA,
        walls_on_floor=False,
    )
    return f'<body name="{START_BIN}" pos="{fmt((*START_CENTRE, TABLE_TOP))}">{geoms}</body>'


def lid_on_bin_pose() -> tuple[np.ndarray, np.ndarray]:
    pos = np.array([*START_CENTRE, TABLE_TOP + START_HEIGHT + LID_PLATE[2]])
    return pos, np.array([1.0, 0.0, 0.0, 0.0])


def lid_off(scene: Scene) -> bool:
    """The lid rests on the table clear of the start bin, and no arm holds it."""
    pos, _ = scene.object_pose("lid")
    clear = abs(pos[1] - START_CENTRE[1]) > START_INNER[1] + LID_PLATE[1]
    on_table = abs(pos[2] - (TABLE_TOP + LID_PLATE[2])) < 0.01
    return bool(clear and on_table and resting(scene, "lid") and not touched_by_arm(scene, "lid"))


class Transport(PlacementVariants, Task):
    name = "transport"
    arms = {GIVER: "robot0_", TAKER: "robot1_"}
    objects = ("hammer", "cube", "lid")
    fixtures = ("table", START_BIN, BACK_BIN, "bin_front", "target_bin")
    cameras = ("agentview", "robot0_eye_in_hand", "robot1_eye_in_hand")
    horizon = 600
    symmetries = {"cube": "cube", "lid": 2}
    success_signals = ("place_cube", "place_hammer")
    # robot0 first takes the lid off (set down at a spot on the table: the world's frame), then the rest
    # is transport_handover's.
    subtasks = (
        Subtask(GIVER, "grasp_lid", "lid"),
        Subtask(GIVER, "lid_off", None),
        *TransportHandover.subtasks,
    )

    def build_xml(self) -> str:
        bodies = (
            handover_bodies_xml()
            + lid_xml()
            + start_bin_xml()
            + bin_xml(BACK_BIN, BACK_CENTRE, BACK_INNER, BACK_RGBA)
        )
        return two_arm_world_xml(self.name, bodies)

    def placements(self) -> dict[str, Placement]:
        # The hammer lies in the start bin pointing roughly at robot1; the cube sits in the back bin.
        # D1 (a config option) turns the hammer further and spreads both wider within their bins.
        sx, sy = START_CENTRE
        bx, by = BACK_CENTRE
        wide = self.placement == "D1"
        spread, turn, cube = (0.035, 0.4, 0.035) if wide else (0.03, 0.25, 0.02)
        return {
            "hammer": Placement(
                x=(sx - 0.02, sx + 0.0),
                y=(sy - spread, sy + spread),
                yaw=(-turn, turn),
                z=2 * BIN_FLOOR + HANDLE_HALF[2],
                radius=0.0,
            ),
            "cube": Placement(
                x=(bx - cube, bx + cube), y=(by - cube, by + cube), z=2 * BIN_FLOOR + CUBE_HALF, radius=0.0
            ),
        }

    def place_objects(self, scene: Scene, rng: np.random.Generator, max_tries: int = 1000) -> None:
        super().place_objects(scene, rng, max_tries)
        scene.set_object_pose("lid", *lid_on_bin_pose())

    def signals(self, scene: Scene) -> dict[str, bool]:
        out = TransportHandover().signals(scene)
        out["grasp_lid"] = fingers_on(scene, GIVER, "lid") and lifted(
            scene, "lid", START_HEIGHT + LID_PLATE[2], lift=0.01
        )
        out["lid_off"] = lid_off(scene)
        # The hammer and the cube start in bins: lifted means off the bin's floor.
        out["grasp_hammer"] = fingers_on(scene, GIVER, "hammer") and lifted(
            scene, "hammer", 2 * BIN_FLOOR + HANDLE_HALF[2]
        )
        out["grasp_cube"] = fingers_on(scene, TAKER, "cube") and lifted(
            scene, "cube", 2 * BIN_FLOOR + CUBE_HALF
        )
        return out

    def success(self, scene: Scene) -> bool:
        return TransportHandover().success(scene)

    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        flags: dict[str, bool] = {}
        giver = lid_steps(rng) + giver_steps(rng, flags)
        taker = [remember_ready_yaw(flags), *cube_steps(rng), *taker_handover_steps(rng, flags)]
        return Expert({GIVER: ArmProgram(GIVER, giver), TAKER: ArmProgram(TAKER, taker)})


def lid_steps(rng: np.random.Generator) -> list:
    """robot0: grasp the lid's handle, lift the lid off the bin, set it down on the table beside it."""
    speed = rng.uniform(0.014, 0.022)
    approach = rng.uniform(0.06, 0.1)
    grip = (rng.uniform(-0.01, 0.01), 0.0, LID_PLATE[2] + LID_HANDLE[2] + rng.uniform(-0.002, 0.004))
    spot = np.array([LID_SPOT[0] + rng.uniform(-0.02, 0.02), LID_SPOT[1] + rng.uniform(-0.01, 0.01)])
    lift = TABLE_TOP + START_HEIGHT + rng.uniform(0.14, 0.18)
    held: dict[str, np.ndarray] = {}

    def remember(env):
        held["grip"], held["rel_yaw"] = grasp_in_object(env, GIVER, "lid")

    def over_spot(env, clearance):
        T = env.scene.object_pose_matrix("lid")
        centre = np.array([*spot, TABLE_TOP + LID_PLATE[2] + clearance])
        # The lid keeps its heading: the hand carries it without turning.
        yaw = yaw_of(T[:3, :3])
        c, s = math.cos(yaw), math.sin(yaw)
        point = centre + np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ held["grip"]
        return top_down(point, yaw + held["rel_yaw"])

    def lifted_pose(env):
        T = env.controllers[GIVER].eef_pose().copy()
        T[2, 3] = lift
        return T

    return [
        MoveTo(lambda env: grasp_pose(env, GIVER, "lid", grip, approach), OPEN, speed=speed),
        MoveTo(lambda env: grasp_pose(env, GIVER, "lid", grip, 0.0), OPEN, speed=0.01, tol=0.004),
        Hold(CLOSE, 8),
        Do(remember),
        MoveTo(lifted_pose, CLOSE, speed=speed * 0.8),
        MoveTo(lambda env: over_spot(env, 0.05), CLOSE, speed=speed * 0.8),
        MoveTo(lambda env: over_spot(env, 0.006), CLOSE, speed=0.008, tol=0.003, max_steps=60),
        Hold(OPEN, 6),
        MoveTo(lambda env: raised(env, GIVER, 0.1), OPEN, speed=speed),
    ]


__all__ = ["HEAD_HALF", "Transport", "inside_bin", "lid_off"]
