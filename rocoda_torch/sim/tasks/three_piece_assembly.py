"""`three_piece_assembly`: insert piece 1 into the base's socket, then piece 2 into piece 1's socket (the
paper's Three-Piece Assembly, after MimicGen's).

Every socket is rectangular and 3 mm wider than its peg on each side, so a piece only goes in turned the
socket's way (either of the two headings a rectangle allows): the orientation constraint of the task. The
base is a heavy free body; piece 1 is a block with a socket on its top; piece 2 is a peg.
"""

from __future__ import annotations

import math

import numpy as np

from ..expert import OPEN, ArmProgram, Expert, Hold
from ..mjcf import fmt, world_xml
from ..scene import Scene
from .base import Placement, PlacementVariants, Subtask, Task
from .vocabulary import (
    ARM,
    SINGLE_ARM_BASE,
    Style,
    grasped,
    in_frame,
    open_box_geoms,
    pick_and_place_steps,
    released,
    single_arm_agentview_xml,
    yaw_of,
)

CLEARANCE = 0.003  # per side, between a peg and its socket
WALL = 0.004  # half thickness of a socket wall

# Piece 1: a block (its body frame at the block's centre) with a socket on its top for piece 2. Proportioned
# like the stacking cubes: wide enough that the first finger to touch it pushes it along rather than tipping
# it, tall enough that the fingers overlap it deeply when they close, short enough to stay clear of the palm.
BLOCK_HALF = (0.034, 0.036, 0.02)
# The socket's walls along the gripped faces stand back from them: a closing finger strikes hard enough to
# sink into a thin wall and be held there, so the fingers must only ever meet the solid block.
WALL_INSET = 0.006
SOCKET1_INNER = (BLOCK_HALF[0] - 2 * WALL, BLOCK_HALF[1] - WALL_INSET - 2 * WALL)
SOCKET1_DEPTH = 0.01
# Piece 2: a peg that fits piece 1's socket.
PEG_HALF = (SOCKET1_INNER[0] - CLEARANCE, SOCKET1_INNER[1] - CLEARANCE, 0.018)
# The base: a plate with a socket for piece 1's block (its body frame on the table under its centre).
BASE_FLOOR = 0.005  # half thickness
BASE_WALL = 0.006
BASE_SOCKET_INNER = (BLOCK_HALF[0] + CLEARANCE, BLOCK_HALF[1] + CLEARANCE)
BASE_SOCKET_DEPTH = 0.01
BASE_MASS = 2.0

PIECE_1_RGBA = (0.2, 0.45, 0.85, 1)
PIECE_2_RGBA = (0.9, 0.55, 0.1, 1)
BASE_RGBA = (0.35, 0.35, 0.38, 1)

# Where a seated piece's centre sits in its support's frame.
SEATED_1 = np.array([0.0, 0.0, 2 * BASE_FLOOR + BLOCK_HALF[2]])
SEATED_2 = np.array([0.0, 0.0, BLOCK_HALF[2] + PEG_HALF[2]])
SEAT_TOL_XY, SEAT_TOL_Z, SEAT_TOL_YAW = 0.004, 0.004, 0.1


def base_xml() -> str:
    geoms = open_box_geoms(
        "base",
        BASE_SOCKET_INNER,
        floor=BASE_FLOOR,
        wall=BASE_WALL,
        height=BASE_SOCKET_DEPTH,
        rgba=BASE_RGBA,
        walls_on_floor=True,
        geom_class="rocoda_object",
    )
    mass = f' mass="{BASE_MASS / 5:.4g}"'
    geoms = geoms.replace('class="rocoda_object"', f'class="rocoda_object"{mass}')
    return f'<body name="base" pos="0 0 1"><freejoint name="base_joint"/>{geoms}</body>'


def piece_1_xml() -> str:
    hz = BLOCK_HALF[2]
    (ix, iy), w, h = SOCKET1_INNER, WALL, SOCKET1_DEPTH / 2
    wz = hz + h
    parts = {
        "block": ((0.0, 0.0, 0.0), BLOCK_HALF),
        "wall_px": ((ix + w, 0.0, wz), (w, iy + 2 * w, h)),
        "wall_nx": ((-ix - w, 0.0, wz), (w, iy + 2 * w, h)),
        "wall_py": ((0.0, iy + w, wz), (ix, w, h)),
        "wall_ny": ((0.0, -iy - w, wz), (ix, w, h)),
    }
    geoms = "".join(
        f'<geom name="piece_1_{n}" type="box" pos="{fmt(p)}" size="{fmt(s)}" rgba="{fmt(PIECE_1_RGBA)}" '
        f'mass="{0.1 if n == "block" else 0.01}" class="rocoda_object"/>'
        for n, (p, s) in parts.items()
    )
    return f'<body name="piece_1" pos="0 0 1"><freejoint name="piece_1_joint"/>{geoms}</body>'


def piece_2_xml() -> str:
    return (
        '<body name="piece_2" pos="0 0 1"><freejoint name="piece_2_joint"/>'
        f'<geom name="piece_2_geom" type="box" size="{fmt(PEG_HALF)}" rgba="{fmt(PIECE_2_RGBA)}" mass="0.08" '
        'class="rocoda_object"/></body>'
    )


def seated(scene: Scene, piece: str, support: str, where: np.ndarray) -> bool:
    """`piece` sits in `support`'s socket: centred, at the socket's depth, turned the socket's way (either
    heading of a rectangle), upright, touching it."""
    p = in_frame(scene, piece, support)
    Tp, Ts = scene.object_pose_matrix(piece), scene.object_pose_matrix(support)
    rel = yaw_of(Ts[:3, :3].T @ Tp[:3, :3])
    turned = abs((rel + math.pi / 2) % math.pi - math.pi / 2) < SEAT_TOL_YAW
    centred = np.all(np.abs(p[:2] - where[:2]) < SEAT_TOL_XY)
    deep = abs(p[2] - where[2]) < SEAT_TOL_Z
    return bool(centred and deep and turned and Tp[2, 2] > 0.99 and scene.in_contact(piece, support))


class ThreePieceAssembly(PlacementVariants, Task):
    name = "three_piece_assembly"
    arms = {ARM: "robot0_"}
    objects = ("base", "piece_1", "piece_2")
    cameras = ("agentview", "robot0_eye_in_hand")
    horizon = 500
    colour_is_causal = False
    symmetries = {"base": 2, "piece_1": 2, "piece_2": 2}
    success_signals = ("insert_1", "insert_2")
    subtasks = (
        Subtask(ARM, "grasp_1", "piece_1"),
        Subtask(ARM, "insert_1", "base"),
        Subtask(ARM, "grasp_2", "piece_2"),
        Subtask(ARM, None, "piece_1"),
    )

    def build_xml(self) -> str:
        return world_xml(
            self.name,
            arms=[("robot0_", SINGLE_ARM_BASE, 0.0)],
            bodies=base_xml() + piece_1_xml() + piece_2_xml(),
            cameras=single_arm_agentview_xml(),
        )

    def placements(self) -> dict[str, Placement]:
        # D0: the base near the middle facing the robot, the pieces either side at any heading; D1 wider.
        wide = self.placement == "D1"
        base_yaw = (-0.6, 0.6) if wide else (-0.2, 0.2)
        return {
            "base": Placement(
                x=(-0.06, 0.1) if wide else (-0.02, 0.06),
                y=(-0.04, 0.04) if wide else (-0.02, 0.02),
                yaw=base_yaw,
                z=0.0,
                radius=0.07,
            ),
            "piece_1": Placement(
                x=(-0.14, 0.1) if wide else (-0.08, 0.06), y=(0.13, 0.22), z=BLOCK_HALF[2], radius=0.06
            ),
            "piece_2": Placement(
                x=(-0.14, 0.1) if wide else (-0.08, 0.06), y=(-0.22, -0.13), z=PEG_HALF[2], radius=0.06
            ),
        }

    def signals(self, scene: Scene) -> dict[str, bool]:
        return {
            "grasp_1": grasped(scene, ARM, "piece_1", BLOCK_HALF[2]),
            "insert_1": seated(scene, "piece_1", "base", SEATED_1) and released(scene, ARM, "piece_1"),
            "grasp_2": grasped(scene, ARM, "piece_2", PEG_HALF[2]),
            "insert_2": seated(scene, "piece_2", "piece_1", SEATED_2) and released(scene, ARM, "piece_2"),
        }

    def success(self, scene: Scene) -> bool:
        s = self.signals(scene)
        return s["insert_1"] and s["insert_2"]

    def make_expert(self, env, rng: np.random.Generator) -> Expert:
        def socket_of(support: str, where: np.ndarray):
            def place(env):
                T = env.scene.object_pose_matrix(support)
                return T[:3, :3] @ where + T[:3, 3], yaw_of(T[:3, :3])

            return place

        # Each piece is held low enough to resist tipping and high enough that the fingertips clear the
        # socket's rim when it is let go 4 mm above its seat.
        common = {"period": math.pi, "align_tol": 0.002, "set_down": 0.004}
        steps = pick_and_place_steps(
            Style.draw(rng, grasp_dz=(0.0, 0.004)),
            "piece_1",
            socket_of("base", SEATED_1),
            preshape=BLOCK_HALF[1],
            **common,
        )
        steps += pick_and_place_steps(
            Style.draw(rng, grasp_dz=(-0.002, 0.002)),
            "piece_2",
            socket_of("piece_1", SEATED_2),
            preshape=PEG_HALF[1],
            **common,
        )
        steps.append(Hold(OPEN, 4))
        return Expert({ARM: ArmProgram(ARM, steps)})
