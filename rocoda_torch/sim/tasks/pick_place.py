"""`pick_place`: pick up the tomato sauce and place it in the basket, among grocery distractors (the paper's
LIBERO-Object setting). Colour is not causal: only the target's identity and pose matter.

Variants share one model layout: all six objects are free bodies in every variant, and the distractors
that are not in play are parked on the floor behind the agentview camera, so a state recorded in one
variant can be set in any other.

Held-out appearance: `texture` (a name in `mjcf.TEXTURES`) is baked into the model by `build_xml` as a
material on every object and on the basket. Materials only change rendering, never the physics, so the
same state and actions give the same trajectory with or without a texture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ..expert import OPEN, ArmProgram, Expert, Hold, gripper_yaw, top_down
from ..mjcf import TABLE_TOP, TEXTURES, fmt, world_xml
from ..scene import Scene
from . import vocabulary
from .base import Placement, Subtask, Task
from .vocabulary import (
    ARM,
    SINGLE_ARM_BASE,
    Style,
    open_box_geoms,
    pick_and_place_steps,
    single_arm_agentview_xml,
)

TARGET = "tomato_sauce"
MAX_DISTRACTORS = 5


@dataclass(frozen=True)
class Grocery:
    """A primitive-shaped object: a cylinder (radius, half height) or a box (half sizes)."""

    name: str
    shape: str
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]

    @property
    def half_height(self) -> float:
        return self.size[-1]

    @property
    def footprint(self) -> float:
        """Radius of the circle that holds the object's outline seen from above."""
        return self.size[0] if self.shape == "cylinder" else math.hypot(self.size[0], self.size[1])


# The target first, then the distractors in the fixed order in which `num_distractors` takes them. Every
# object is at most 0.05 m wide across some horizontal direction and no taller than the target (0.08 m), so
# the gripper can take any of them from above and its hand clears the neighbours of the target.
GROCERIES = (
    Grocery(TARGET, "cylinder", (0.025, 0.04), (0.85, 0.1, 0.08, 1)),
    Grocery("ketchup", "box", (0.02, 0.03, 0.04), (0.95, 0.45, 0.08, 1)),
    Grocery("milk", "box", (0.022, 0.022, 0.04), (0.95, 0.95, 0.92, 1)),
    Grocery("butter", "box", (0.035, 0.02, 0.015), (0.95, 0.85, 0.3, 1)),
    Grocery("cream_cheese", "cylinder", (0.024, 0.018), (0.55, 0.75, 0.95, 1)),
    Grocery("alphabet_soup", "cylinder", (0.022, 0.035), (0.2, 0.6, 0.25, 1)),
)
BY_NAME = {g.name: g for g in GROCERIES}
DISTRACTORS = tuple(g.name for g in GROCERIES[1:])

# The basket: a static body on the table, a floor and four low walls around a square inner area.
BASKET_POS = (0.0, 0.27)
BASKET_INNER_HALF = 0.07
BASKET_WALL = 0.005  # half thickness of the floor and of the walls
BASKET_WALL_HEIGHT = 0.05  # above the floor's top
BASKET_FLOOR_TOP = TABLE_TOP + 2 * BASKET_WALL
BASKET_RGBA = (0.42, 0.3, 0.18, 1)

# Table area the target and active distractors start in: within reach, and clear of the basket (its outer
# edge is at y = 0.19) by more than an open gripper's half span.
PLACE_X = (-0.15, 0.15)
PLACE_Y = (-0.21, 0.12)
GRIP_CLEARANCE = 0.025  # extra footprint radius of the target, so the open fingers fit beside it

# Open fingers, seen from above in the gripper frame: outer faces at +-0.058 along the closing axis, pads
# 0.02 wide across it (from panda.py's finger geometry at full opening).
FINGER_REACH = 0.058
FINGER_HALF_WIDTH = 0.01

# Parked distractors rest upright on the floor behind the agentview camera (it looks towards -x from
# x = 0.62) and far beyond what the wrist camera sees over the table.
PARK_X = 1.8
PARK_Y0, PARK_DY = -0.5, 0.25

CARRY_HEIGHT = (0.17, 0.2)  # fingertip point above the table while carrying the target


def grocery_xml(g: Grocery, material: str = "") -> str:
    mat = f' material="{material}"' if material else ""
    return (
        f'<body name="{g.name}" pos="0 0 1"><freejoint name="{g.name}_joint"/>'
        f'<geom name="{g.name}_geom" type="{g.shape}" size="{fmt(g.size)}" rgba="{fmt(g.rgba)}" mass="0.1" '
        f'class="rocoda_object"{mat}/></body>'
    )


def basket_xml(material: str = "") -> str:
    """Floor and four walls; the walls stand on the floor's rim so the inner area is exactly square."""
    t = BASKET_WALL
    geoms = open_box_geoms(
        "basket",
        (BASKET_INNER_HALF, BASKET_INNER_HALF),
        floor=t,
        wall=t,
        height=BASKET_WALL_HEIGHT,
        rgba=BASKET_RGBA,
        walls_on_floor=True,
        material=material,
    )
    return f'<body name="basket" pos="{fmt((*BASKET_POS, TABLE_TOP))}">{geoms}</body>'


def park_pose(name: str) -> tuple[np.ndarray, np.ndarray]:
    """The fixed floor pose of a distractor that is not in play (one slot per distractor)."""
    i = DISTRACTORS.index(name)
    pos = np.array([PARK_X, PARK_Y0 + PARK_DY * i, BY_NAME[name].half_height])
    return pos, np.array([1.0, 0.0, 0.0, 0.0])


def grasped(scene: Scene, obj: str = TARGET, lift: float = 0.01) -> bool:
    """Both fingers touch `obj` and it is at least `lift` above its resting height on the table."""
    return vocabulary.grasped(scene, ARM, obj, BY_NAME[obj].half_height, lift)


def in_basket(scene: Scene, obj: str = TARGET) -> bool:
    """`obj`'s centre is inside the basket's inner box and the object touches the basket floor."""
    pos, _ = scene.object_pose(obj)
    inside_xy = np.all(np.abs(pos[:2] - np.array(BASKET_POS)) < BASKET_INNER_HALF)
    inside_z = BASKET_FLOOR_TOP < pos[2] < BASKET_FLOOR_TOP + BASKET_WALL_HEIGHT
    floor = {mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, "basket_floor")}
    on_floor = scene.geoms_in_contact(scene.entity_geoms(obj), floor)
    return bool(inside_xy and inside_z and on_floor)


def placed(scene: Scene) -> bool:
    return in_basket(scene) and not scene.in_contact(ARM, TARGET)


class PickPlace(Task):
    name = "pick_place"
    arms = {ARM: "robot0_"}
    objects = tuple(g.name for g in GROCERIES)
    fixtures = ("table", "basket")
    cameras = ("agentview", "robot0_eye_in_hand")
    horizon = 400
    colour_is_causal = False
    success_signals = ("place",)
    symmetries = {TARGET: 0}
    subtasks = (Subtask(ARM, "grasp", TARGET), Subtask(ARM, None, "basket"))

    def __init__(self, num_distractors: int = 2, texture: str | None = None) -> None:
        whole = isinstance(num_distractors, (int, np.integer)) and not isinstance(num_distractors, bool)
        if not (whole and 0 <= num_distractors <= MAX_DISTRACTORS):
            raise ValueError(
                f"num_distractors must be an int in 0..{MAX_DISTRACTORS}, got {num_distractors!r}"
            )
        if texture is not None and texture not in TEXTURES:
            raise ValueError(f"unknown texture {texture!r}; known textures are {sorted(TEXTURES)} (or None)")
        self.num_distractors = int(num_distractors)
        self.texture = texture

    def config(self) -> dict:
        return {"num_distractors": self.num_distractors, "texture": self.texture}

    @property
    def active_distractors(self) -> tuple[str, ...]:
        return DISTRACTORS[: self.num_distractors]

    @property
    def parked_distractors(self) -> tuple[str, ...]:
        return DISTRACTORS[self.num_distractors :]

    # ---- model ---------------------------------------------------------------------------------------
    def build_xml(self) -> str:
        material = f"mat_{self.texture}" if self.texture else ""
        bodies = basket_xml(material) + "".join(grocery_xml(g, material) for g in GROCERIES)
        return world_xml(
            self.name,
            arms=[("robot0_", SINGLE_ARM_BASE, 0.0)],
            bodies=bodies,
            cameras=single_arm_agentview_xml(),
        )

    # ---- initial states ------------------------------------------------------------------------------
    def placements(self) -> dict[str, Placement]:
        """Ranges of the objects in play only; the parked ones are placed by `place_objects`."""
        out = {}
        for name in (TARGET, *self.active_distractors):
            g = BY_NAME[name]
            radius = g.footprint + (GRIP_CLEARANCE if name == TARGET else 0.004)
            out[name] = Placement(x=PLACE_X, y=PLACE_Y, z=g.half_height, radius=radius)
        return out

    def place_objects(self, scene: Scene, rng: np.random.Generator, max_tries: int = 1000) -> None:
        super().place_objects(scene, rng, max_tries)
        for name in self.parked_distractors:
            scene.set_object_pose(name, *park_pose(name))

    # ---- signals -------------------------------------------------------------------------------------
    def signals(self, scene: Scene) -> dict[str, bool]:
        return {"grasp": grasped(scene), "place": placed(scene)}

    def success(self, scene: Scene) -> bool:
        return placed(scene)

    # ---- expert --------------------------------------------------------------------------------------
    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        steps = pick_to_basket_steps(rng, self.active_distractors)
        steps.append(Hold(OPEN, 4))
        return Expert({ARM: ArmProgram(ARM, steps)})


def pick_to_basket_steps(rng: np.random.Generator, neighbours: tuple[str, ...]) -> list:
    """Take the target from above, carry it high over the basket, lower it in and let go, with the
    demo-to-demo variation in speed, heights, grasp depth and release point a teleoperator's demos have."""
    g = BY_NAME[TARGET]
    # Approach above the target's top; fingertip point 4-14 mm above its centre.
    style = Style.draw(rng, approach=(0.05 + g.half_height, 0.09 + g.half_height), grasp_dz=(0.004, 0.014))
    carry = rng.uniform(*CARRY_HEIGHT)
    release = rng.uniform(0.004, 0.02)  # target's bottom above the basket floor when let go
    drop_xy = rng.uniform(-0.01, 0.01, size=2)  # where in the basket, off its centre
    yaw_bias = rng.uniform(-0.3, 0.3)
    chosen: dict[str, float] = {}

    def clearest(env):
        # Chosen once, when the hand first heads for the target: the yaw keeping the open fingers clearest
        # of the neighbours (the target is round, so any yaw grasps it).
        if "yaw" not in chosen:
            current = gripper_yaw(env.controllers[ARM].eef_pose())
            chosen["yaw"] = clearest_grasp_yaw(env.scene, neighbours, current + yaw_bias)
        return chosen["yaw"]

    def in_basket(env):
        x, y = np.array(BASKET_POS) + drop_xy
        return np.array([x, y, BASKET_FLOOR_TOP + g.half_height]), 0.0

    return pick_and_place_steps(
        style,
        TARGET,
        in_basket,
        carry_z=TABLE_TOP + carry,
        grasp_wrist_yaw=clearest,
        place_wrist_yaw=lambda env: gripper_yaw(env.controllers[ARM].eef_pose()),
        set_down=release,
        level_carry=True,
        retreat=0.1,
    )


def clearest_grasp_yaw(scene: Scene, neighbours: tuple[str, ...], preferred: float) -> float:
    """The gripper yaw whose open fingers keep clearest of the neighbours around the target (the target is
    round, so any yaw grasps it); among yaws clear enough, the one nearest `preferred`."""
    target, _ = scene.object_pose(TARGET)
    others = [(scene.object_pose(n)[0][:2] - target[:2], BY_NAME[n].footprint) for n in neighbours]
    candidates = preferred + np.linspace(-math.pi / 2, math.pi / 2, 37)[:-1]
    clearances = np.array([_finger_clearance(yaw, others) for yaw in candidates])
    enough = min(clearances.max(), 0.02)
    ok = np.flatnonzero(clearances >= enough - 1e-9)
    best = ok[np.argmin(np.abs(candidates[ok] - preferred))]
    return float(candidates[best])


def _finger_clearance(yaw: float, others: list[tuple[np.ndarray, float]]) -> float:
    """Smallest gap between the open fingers' footprint at `yaw` and a neighbour's footprint circle."""
    axis = top_down((0, 0, 0), yaw)[:2, 1]  # the fingers close along the gripper's y axis
    across = np.array([-axis[1], axis[0]])
    gap = math.inf
    for rel, radius in others:
        along_out = max(abs(rel @ axis) - FINGER_REACH, 0.0)
        across_out = max(abs(rel @ across) - FINGER_HALF_WIDTH, 0.0)
        gap = min(gap, math.hypot(along_out, across_out) - radius)
    return gap
