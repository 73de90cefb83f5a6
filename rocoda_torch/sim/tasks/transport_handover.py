"""`transport_handover`: a two-arm task with a handover (the paper's Transport without the lid and the back
bin; `transport` is the paper's, built on this one).

robot0 picks a hammer up by its handle end and lifts it to the middle of the table while robot1, on the
other side, puts a cube into `bin_front`. The arms only interact at the handover: robot1 grasps the hammer's
free end, robot0 lets go and retracts, and robot1 carries the hammer into `target_bin`.
"""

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
    WaitUntil,
    gripper_yaw,
    nearest_symmetric_yaw,
    top_down,
)
from ..mjcf import TABLE_TOP, box_object_xml, camera_xml, fmt, world_xml
from ..scene import Scene
from .base import Placement, Subtask, Task
from .vocabulary import (
    Style,
    carry_pose,
    fingers_on,
    grasp_in_object,
    grasp_pose,
    lifted,
    open_box_geoms,
    pick_and_place_steps,
    raised,
    resting,
    touched_by_arm,
)

GIVER, TAKER = "robot0", "robot1"
BASE_X = 0.65  # the arms' bases sit at x = -BASE_X and +BASE_X, facing each other
TABLE_HALF = (0.8, 0.45)

CUBE_HALF = 0.02
HANDLE_HALF = (0.1, 0.013, 0.013)  # the hammer's body frame is the handle's centre, its x axis the handle
HEAD_HALF = (0.02, 0.018, 0.024)
HEAD_X = 0.1  # the head sits over the handle's +x end, its bottom flush with the handle's
HANDLE_MASS, HEAD_MASS = 0.1, 0.05

BIN_FLOOR = 0.005  # half thickness of a bin's floor plate
BIN_WALL = 0.006  # half thickness of a wall
BIN_WALL_HEIGHT = 0.03
BINS = {  # name: (centre on the table, inner half size)
    "bin_front": ((0.3, -0.24), (0.07, 0.07)),
    "target_bin": ((0.22, 0.24), (0.16, 0.075)),
}
BIN_RGBA = {"bin_front": (0.25, 0.45, 0.7, 1), "target_bin": (0.35, 0.6, 0.35, 1)}


# ---- model -----------------------------------------------------------------------------------------
def hammer_xml() -> str:
    head_pos = (HEAD_X, 0.0, HEAD_HALF[2] - HANDLE_HALF[2])
    return (
        '<body name="hammer" pos="0 0 1"><freejoint name="hammer_joint"/>'
        f'<geom name="hammer_handle" type="box" size="{fmt(HANDLE_HALF)}" rgba="0.55 0.35 0.2 1" '
        f'mass="{HANDLE_MASS}" class="rocoda_object"/>'
        f'<geom name="hammer_head" type="box" size="{fmt(HEAD_HALF)}" pos="{fmt(head_pos)}" '
        f'rgba="0.4 0.4 0.45 1" mass="{HEAD_MASS}" class="rocoda_object"/>'
        "</body>"
    )


def bin_xml(name: str, centre, inner_half, rgba) -> str:
    """A static open box on the table: a floor plate and four low walls around `inner_half`."""
    geoms = open_box_geoms(
        name,
        inner_half,
        floor=BIN_FLOOR,
        wall=BIN_WALL,
        height=BIN_WALL_HEIGHT,
        rgba=rgba,
        walls_on_floor=False,
    )
    return f'<body name="{name}" pos="{fmt((centre[0], centre[1], TABLE_TOP))}">{geoms}</body>'


def handover_bodies_xml() -> str:
    """The hammer, the cube and robot1's two bins."""
    bodies = hammer_xml() + box_object_xml("cube", (CUBE_HALF,) * 3, (0.85, 0.15, 0.1, 1))
    return bodies + "".join(bin_xml(n, c, h, BIN_RGBA[n]) for n, (c, h) in BINS.items())


def two_arm_world_xml(name: str, bodies: str) -> str:
    """The long table with robot0 and robot1 facing each other across it, and the front camera."""
    return world_xml(
        name,
        arms=[("robot0_", (-BASE_X, 0.0, TABLE_TOP), 0.0), ("robot1_", (BASE_X, 0.0, TABLE_TOP), math.pi)],
        bodies=bodies,
        cameras=agentview_xml(),
        table_size=TABLE_HALF,
    )


def agentview_xml() -> str:
    # From the front edge of the long table, high enough to see both arms and all bins.
    return camera_xml("agentview", (0.0, -1.45, 2.0), (0.0, 0.05, 0.92), fovy=58)


# ---- state tests -----------------------------------------------------------------------------------
def inside_bin(scene: Scene, obj: str, bin_name: str) -> bool:
    """The object's centre lies within the bin's inner walls, below their top, and it touches the bin."""
    (cx, cy), (ix, iy) = BINS[bin_name]
    pos, _ = scene.object_pose(obj)
    within = abs(pos[0] - cx) < ix and abs(pos[1] - cy) < iy
    low = pos[2] < TABLE_TOP + BIN_WALL_HEIGHT + 0.01
    return bool(within and low and scene.in_contact(obj, bin_name))


# ---- the task --------------------------------------------------------------------------------------
class TransportHandover(Task):
    name = "transport_handover"
    arms = {GIVER: "robot0_", TAKER: "robot1_"}
    objects = ("hammer", "cube")
    fixtures = ("table", "bin_front", "target_bin")
    cameras = ("agentview", "robot0_eye_in_hand", "robot1_eye_in_hand")
    horizon = 350
    symmetries = {"cube": "cube"}
    success_signals = ("place_cube", "place_hammer")
    subtasks = (
        Subtask(GIVER, "grasp_hammer", "hammer"),
        # The giver carries the hammer to a meeting point in the world, so its part is not moved with it.
        Subtask(GIVER, None, None, sync="handover"),
        Subtask(TAKER, "grasp_cube", "cube"),
        Subtask(TAKER, "place_cube", "bin_front"),
        Subtask(TAKER, "grasp_hammer_r1", "hammer", sync="handover"),
        Subtask(TAKER, None, "target_bin"),
    )

    def build_xml(self) -> str:
        return two_arm_world_xml(self.name, handover_bodies_xml())

    def placements(self) -> dict[str, Placement]:
        # The hammer points roughly from robot0 to robot1, so robot1 can reach its head end at the handover.
        return {
            "hammer": Placement(
                x=(-0.22, -0.14), y=(-0.12, 0.12), yaw=(-0.4, 0.4), z=HANDLE_HALF[2], radius=0.12
            ),
            "cube": Placement(x=(0.22, 0.34), y=(-0.08, 0.08), z=CUBE_HALF, radius=0.03),
        }

    def signals(self, scene: Scene) -> dict[str, bool]:
        r1_on_hammer = fingers_on(scene, TAKER, "hammer")
        return {
            "grasp_hammer": fingers_on(scene, GIVER, "hammer") and lifted(scene, "hammer", HANDLE_HALF[2]),
            "grasp_cube": fingers_on(scene, TAKER, "cube") and lifted(scene, "cube", CUBE_HALF),
            "place_cube": self._cube_placed(scene),
            "grasp_hammer_r1": r1_on_hammer,
            "handover_done": r1_on_hammer and not scene.in_contact(GIVER, "hammer"),
            "place_hammer": self._hammer_placed(scene),
        }

    def success(self, scene: Scene) -> bool:
        return self._cube_placed(scene) and self._hammer_placed(scene)

    @staticmethod
    def _cube_placed(scene: Scene) -> bool:
        return (
            inside_bin(scene, "cube", "bin_front")
            and resting(scene, "cube")
            and not scene.in_contact(TAKER, "cube")
        )

    @staticmethod
    def _hammer_placed(scene: Scene) -> bool:
        return (
            inside_bin(scene, "hammer", "target_bin")
            and resting(scene, "hammer")
            and not touched_by_arm(scene, "hammer")
        )

    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        flags: dict[str, bool] = {}
        giver = giver_steps(rng, flags)
        taker = [remember_ready_yaw(flags), *cube_steps(rng), *taker_handover_steps(rng, flags)]
        return Expert({GIVER: ArmProgram(GIVER, giver), TAKER: ArmProgram(TAKER, taker)})


# ---- the expert ------------------------------------------------------------------------------------
# The two programs share `flags`: each arm announces what it has done (at the handover, closed on the
# hammer, clear of it) and the other waits on that, as two teleoperators would call out to each other.
def giver_steps(rng: np.random.Generator, flags: dict[str, bool]) -> list:
    """robot0: grasp the hammer's handle end, lift it to the handover pose, hold until robot1 has closed on
    it, then open and retract."""
    speed = rng.uniform(0.014, 0.022)
    approach = rng.uniform(0.06, 0.1)
    grip = (-rng.uniform(0.05, 0.08), 0.0, rng.uniform(0.0, 0.005))  # grasp point in the hammer's frame
    lift = rng.uniform(0.09, 0.13)
    centre = np.array(
        [rng.uniform(-0.03, 0.02), rng.uniform(-0.05, 0.05), TABLE_TOP + rng.uniform(0.17, 0.23)]
    )
    yaw = rng.uniform(-0.15, 0.15)
    held: dict[str, np.ndarray] = {}

    def remember(env):
        held["grip"], held["rel_yaw"] = grasp_in_object(env, GIVER, "hammer")

    def handover_pose(env):
        return carry_pose(env, GIVER, centre, yaw, held["grip"], held["rel_yaw"])

    def rest_pose(env):
        return top_down((-BASE_X + 0.3, 0.0, TABLE_TOP + 0.35), 0.0)

    return [
        MoveTo(lambda env: grasp_pose(env, GIVER, "hammer", grip, approach), OPEN, speed=speed),
        MoveTo(lambda env: grasp_pose(env, GIVER, "hammer", grip, 0.0), OPEN, speed=0.01, tol=0.004),
        Hold(CLOSE, 8),
        Do(remember),
        MoveTo(lambda env: raised(env, GIVER, lift), CLOSE, speed=speed),
        MoveTo(handover_pose, CLOSE, speed=speed, tol=0.004),
        Hold(CLOSE, 4),  # let the hammer stop swinging before robot1 comes for it
        Do(lambda env: flags.update(at_handover=True)),
        WaitUntil(lambda env: flags.get("taker_closed", False), CLOSE, max_steps=400),
        Hold(OPEN, 6),
        MoveTo(lambda env: raised(env, GIVER, 0.06), OPEN, speed=speed),
        Do(lambda env: flags.update(giver_clear=True)),
        MoveTo(rest_pose, OPEN, speed=speed),
    ]


def remember_ready_yaw(flags: dict) -> Do:
    """robot1 notes its wrist's yaw at the ready pose, to come back to it before the handover."""
    return Do(lambda env: flags.update(taker_ready_yaw=gripper_yaw(env.controllers[TAKER].eef_pose())))


def cube_steps(rng: np.random.Generator) -> list:
    """robot1: pick the cube and set it down in bin_front."""
    style = Style.draw(rng)
    carry = rng.uniform(0.14, 0.2)
    (bx, by), _ = BINS["bin_front"]
    spot = np.array([bx + rng.uniform(-0.01, 0.01), by + rng.uniform(-0.01, 0.01), TABLE_TOP + 2 * BIN_FLOOR])

    def in_bin(env):
        # A cube looks the same every 90 degrees: the program sets it down at the nearest of those.
        return spot + np.array([0.0, 0.0, CUBE_HALF]), 0.0

    return pick_and_place_steps(style, "cube", in_bin, arm=TAKER, carry_z=TABLE_TOP + carry)


def taker_handover_steps(rng: np.random.Generator, flags: dict[str, bool]) -> list:
    """robot1: wait high above the middle, take the hammer's head end once robot0 holds it still, wait for
    robot0 to let go, then carry the hammer into target_bin and release it."""
    speed = rng.uniform(0.014, 0.022)
    approach = rng.uniform(0.06, 0.1)
    grip = (rng.uniform(0.03, 0.055), 0.0, rng.uniform(0.0, 0.004))
    wait_at = (rng.uniform(0.2, 0.28), rng.uniform(-0.12, -0.04), TABLE_TOP + rng.uniform(0.34, 0.4))
    (bx, by), _ = BINS["target_bin"]
    spot = np.array(
        [bx + rng.uniform(-0.015, 0.015), by + rng.uniform(-0.01, 0.01), TABLE_TOP + 2 * BIN_FLOOR]
    )
    yaw = rng.uniform(-0.1, 0.1)
    held: dict[str, np.ndarray] = {}

    def remember(env):
        held["grip"], held["rel_yaw"] = grasp_in_object(env, TAKER, "hammer")
        flags["taker_closed"] = True

    def waiting_pose(env):
        # Back to the wrist's yaw at the ready pose (the cube may have left it near a joint limit), the
        # nearer of the two that grasp the hammer alike.
        ready = flags.get("taker_ready_yaw", gripper_yaw(env.controllers[TAKER].eef_pose()))
        now = gripper_yaw(env.controllers[TAKER].eef_pose())
        return top_down(wait_at, nearest_symmetric_yaw(ready, now, math.pi))

    def over_bin(env, clearance):
        centre = spot + np.array([0.0, 0.0, HANDLE_HALF[2] + clearance])
        return carry_pose(env, TAKER, centre, yaw, held["grip"], held["rel_yaw"])

    return [
        MoveTo(waiting_pose, OPEN, speed=speed),
        WaitUntil(lambda env: flags.get("at_handover", False), OPEN, max_steps=400),
        MoveTo(lambda env: grasp_pose(env, TAKER, "hammer", grip, approach), OPEN, speed=speed),
        MoveTo(lambda env: grasp_pose(env, TAKER, "hammer", grip, 0.0), OPEN, speed=0.01, tol=0.004),
        Hold(CLOSE, 8),
        Do(remember),
        WaitUntil(lambda env: flags.get("giver_clear", False), CLOSE, max_steps=100),
        MoveTo(lambda env: raised(env, TAKER, 0.04), CLOSE, speed=speed),
        MoveTo(lambda env: over_bin(env, 0.06), CLOSE, speed=speed),
        MoveTo(lambda env: over_bin(env, 0.008), CLOSE, speed=0.008, tol=0.003, max_steps=60),
        Hold(OPEN, 6),
        MoveTo(lambda env: raised(env, TAKER, 0.1), OPEN, speed=speed),
    ]
