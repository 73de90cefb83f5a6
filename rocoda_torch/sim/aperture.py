"""How wide a hand is open and how wide an object is across it, read from the geometry, not the joints.

A finger joint's position is not the gap between the fingers: the built-in Panda's finger pads stand
12 mm apart when its joints read closed (so a 42 mm cube is held at a summed joint opening of 30 mm), and
other grippers turn hinges whose angles are no length at all. The gap here is the smallest distance
between the collision geoms of two finger bodies (MuJoCo's `mj_geomDistance`); an object's width is the
extent of its collision geoms' bounding boxes along the line between the fingers. A hand can close around
an object when the first exceeds the second.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .arms import ArmSpec
from .scene import Scene

FAR = 1.0  # m: gaps are measured up to this; a hand is never open wider


def collision_geoms_below(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Geoms that collide (contype or conaffinity set) on `body` or any body below it (robosuite's finger
    pads hang on child bodies of the finger)."""
    below = np.zeros(model.nbody, dtype=bool)
    below[body] = True
    for b in range(body + 1, model.nbody):  # MuJoCo numbers a body after its parent
        below[b] = below[model.body_parentid[b]]
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    return np.flatnonzero(below[model.geom_bodyid] & colliding)


class FingerGap:
    """The gap between one arm's fingers, and the line it is measured along, in the scene's current data.

    Needs an arm spec with at least two `finger_bodies` that carry colliding geoms; the error names the arm
    and what it lacks."""

    def __init__(self, scene: Scene, arm: str) -> None:
        spec: ArmSpec = scene.arm_specs[arm]
        m = scene.model
        bodies = [scene.body_id(b) for b in spec.finger_bodies]
        geoms = [collision_geoms_below(m, b) for b in bodies]
        if len(bodies) < 2 or any(len(g) == 0 for g in geoms):
            raise ValueError(
                f"arm {arm!r}: measuring the finger gap needs two or more finger_bodies with colliding "
                f"geoms; its spec names {list(spec.finger_bodies)}"
            )
        self.scene, self.bodies = scene, bodies
        # Every pair of geoms on different fingers: the gap is the nearest of them.
        self.pairs = [
            (int(a), int(b))
            for i in range(len(geoms))
            for j in range(i + 1, len(geoms))
            for a in geoms[i]
            for b in geoms[j]
        ]
        self._fromto = np.zeros(6)

    def width(self) -> float:
        """The smallest distance between the fingers, in metres (negative where they press into each
        other)."""
        m, d = self.scene.model, self.scene.data
        return min(mujoco.mj_geomDistance(m, d, a, b, FAR, self._fromto) for a, b in self.pairs)

    def axis(self) -> np.ndarray:
        """Unit vector from the first finger body to the second: the line the fingers close along."""
        x = self.scene.data.xpos
        v = x[self.bodies[1]] - x[self.bodies[0]]
        return v / np.linalg.norm(v)


def extent_along(scene: Scene, name: str, direction: np.ndarray) -> float:
    """How wide entity `name` is along `direction` (metres): the spread of its colliding geoms' bounding
    boxes projected on the line."""
    m, d = scene.model, scene.data
    u = np.asarray(direction, dtype=np.float64)
    u = u / np.linalg.norm(u)
    lo, hi = np.inf, -np.inf
    for g in scene.entity_geoms(name):
        if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g, :3]
        reach = float(np.abs(rot.T @ u) @ m.geom_aabb[g, 3:])  # half the box's spread along u
        mid = float(centre @ u)
        lo, hi = min(lo, mid - reach), max(hi, mid + reach)
    if not np.isfinite(lo):
        raise ValueError(f"entity {name!r} has no colliding geom to measure")
    return hi - lo


__all__ = ["FingerGap", "collision_geoms_below", "extent_along"]
