"""Signals and success for a recorded scene whose task code is not at hand (a robosuite / MimicGen / LIBERO
model file): predicates over contacts, chosen by agreement with what the source demos recorded.

- A subtask signal in `datagen_info/subtask_term_signals` (MimicGen's `grasp`, ...) becomes the contact
  predicate that agrees best with it over every recorded step: an arm's finger sides all touching an
  object (a grasp), or two entities touching.
- Success, by default, is the end configuration the source demos reach: every object the demos move comes
  to rest on the same support (another object, a fixture or the table) at the same relative place, and
  no arm still touches it where no source arm did.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..episodes import Episode
from .scene import Scene

SIGNAL_AGREEMENT = 0.9  # a signal's predicate must match the recorded signal on this share of steps
MOVED = 0.02  # metres: an object the demos moved further than this is part of the goal
REST_SPEED = 0.05  # m/s: an object at rest at the end


@dataclass(frozen=True)
class Grasp:
    """Every finger side of `arm` touches `obj`."""

    arm: str
    obj: str

    def __call__(self, scene: Scene, sides: Mapping[str, list[np.ndarray]]) -> bool:
        obj = scene.entity_geoms(self.obj)
        return len(sides[self.arm]) >= 2 and all(scene.geoms_in_contact(g, obj) for g in sides[self.arm])

    def describe(self) -> str:
        return f"{self.arm} grasps {self.obj}"


@dataclass(frozen=True)
class Touch:
    a: str
    b: str

    def __call__(self, scene: Scene, sides: Mapping[str, list[np.ndarray]]) -> bool:
        return scene.in_contact(self.a, self.b)

    def describe(self) -> str:
        return f"{self.a} touches {self.b}"


Predicate = Grasp | Touch


def finger_side_geoms(
    scene: Scene, sides: Mapping[str, Sequence[Sequence[str]]]
) -> dict[str, list[np.ndarray]]:
    """Geom ids of each finger side of each arm (each side: a list of body names)."""
    return {
        arm: [np.concatenate([scene.body_geoms(b) for b in side]) for side in s] for arm, s in sides.items()
    }


def infer_signals(
    scene: Scene, sides: Mapping[str, list[np.ndarray]], episodes: Sequence[Episode]
) -> tuple[dict[str, Predicate], dict[str, float]]:
    """For each recorded subtask signal, the best-agreeing predicate and its agreement; signals no
    predicate explains on `SIGNAL_AGREEMENT` of the steps are left out (they exist in the sources only)."""
    recorded: dict[str, list[np.ndarray]] = {}
    for ep in episodes:
        if ep.datagen is not None:
            for k, v in ep.datagen.subtask_term_signals.items():
                recorded.setdefault(k, []).append(np.asarray(v).astype(bool).reshape(-1))
    if not recorded:
        return {}, {}
    arms = list(scene.arm_specs)
    objects = list(scene.object_names)
    stateful = arms + objects
    candidates: list[Predicate] = [Grasp(a, o) for a in arms for o in objects]
    candidates += [Touch(a, b) for i, a in enumerate(stateful) for b in stateful[i + 1 :]]
    values = {c: [] for c in candidates}
    used = [ep for ep in episodes if ep.datagen is not None and ep.datagen.subtask_term_signals]
    for ep in used:
        rows = np.zeros((len(ep), len(candidates)), dtype=bool)
        for t, state in enumerate(np.asarray(ep.states)):
            scene.detect_contacts(state)
            rows[t] = [c(scene, sides) for c in candidates]
        for j, c in enumerate(candidates):
            values[c].append(rows[:, j])
    chosen, agreement = {}, {}
    for name, per_demo in recorded.items():
        truth = np.concatenate(per_demo)
        if len(truth) != sum(len(v) for v in values[candidates[0]]):
            continue
        scores = {c: float(np.mean(np.concatenate(values[c]) == truth)) for c in candidates}
        best = max(candidates, key=lambda c: scores[c])
        if scores[best] >= SIGNAL_AGREEMENT and truth.any():
            chosen[name], agreement[name] = best, scores[best]
    return chosen, agreement


@dataclass(frozen=True)
class RestsOn:
    """`obj` rests on `support` ('' for the world) with its centre at `offset` in the support's frame
    (yaw only), within `tol_xy` of it, or, where the support is a box, anywhere over its top face
    (`face`: its half extents)."""

    obj: str
    support: str
    offset: np.ndarray
    tol_xy: float
    tol_z: float
    released: bool  # no arm touched it at the end of the sources
    face: tuple[float, float] | None = None


class EndConfiguration:
    """Success as the end configuration of the source demos (see the module docstring)."""

    def __init__(self, placements: Sequence[RestsOn]) -> None:
        self.placements = tuple(placements)

    @classmethod
    def from_sources(cls, scene: Scene, episodes: Sequence[Episode]) -> EndConfiguration:
        objects = list(scene.object_names)
        first = np.stack([_positions(scene, np.asarray(ep.states)[0], objects) for ep in episodes])
        last = np.stack([_positions(scene, np.asarray(ep.states)[-1], objects) for ep in episodes])
        moved = np.linalg.norm(last - first, axis=-1) > MOVED  # (demos, objects)
        placements = []
        for k, obj in enumerate(objects):
            if moved[:, k].mean() < 0.5:
                continue
            found: dict[str, list[np.ndarray]] = {}
            released = True
            for ep in episodes:
                state = np.asarray(ep.states)[-1]
                support, offset = _support(scene, state, obj)
                found.setdefault(support, []).append(offset)
                released &= not any(scene.in_contact(a, obj) for a in scene.arm_specs)
            support = max(found, key=lambda s: len(found[s]))
            offsets = np.stack(found[support])
            spread = offsets.std(axis=0) if len(offsets) > 1 else np.zeros(3)
            if support == "":
                # On the world (the table is part of it): only the height is part of the goal.
                tol_xy = np.inf
            else:
                tol_xy = float(max(0.015, 3 * np.linalg.norm(spread[:2])))
            tol_z = float(max(0.01, 3 * spread[2]))
            face = _top_face(scene, support) if support else None
            placements.append(RestsOn(obj, support, offsets.mean(axis=0), tol_xy, tol_z, released, face))
        return cls(placements)

    def __call__(self, scene: Scene) -> bool:
        if not self.placements:
            return False
        d = scene.data
        for p in self.placements:
            offset = _offset(scene, p.obj, p.support)
            if p.face is not None:
                over = abs(offset[0]) <= p.face[0] and abs(offset[1]) <= p.face[1]
            else:
                over = np.linalg.norm(offset[:2] - p.offset[:2]) <= p.tol_xy
            if not over or abs(offset[2] - p.offset[2]) > p.tol_z:
                return False
            if p.support and not scene.in_contact(p.obj, p.support):
                return False
            v = d.qvel[scene.object_qvel_slice(p.obj)][:3]
            if np.linalg.norm(v) > REST_SPEED:
                return False
            if p.released and any(scene.in_contact(a, p.obj) for a in scene.arm_specs):
                return False
        return True

    def describe(self) -> list[str]:
        out = []
        for p in self.placements:
            on = p.support or "the table"
            if p.face is not None:
                where = f"over its {2 * p.face[0]:.3f} x {2 * p.face[1]:.3f} m top"
                out.append(f"{p.obj} rests on {on}, {p.offset[2]:.3f} m above its centre, {where}")
                continue
            out.append(
                f"{p.obj} rests on {on} at offset {np.round(p.offset, 3).tolist()} (+-{p.tol_xy:.3f} m xy)"
            )
        return out


def _top_face(scene: Scene, support: str) -> tuple[float, float] | None:
    """Half extents (x, y) of an upright box support's top face, in its own frame; None otherwise."""
    m = scene.model
    geoms = [g for g in scene.entity_geoms(support) if m.geom_contype[g] or m.geom_conaffinity[g]]
    if len(geoms) != 1 or int(m.geom_type[geoms[0]]) != int(mujoco.mjtGeom.mjGEOM_BOX):
        return None
    g = geoms[0]
    if not np.allclose(np.abs(m.geom_quat[g]), [1, 0, 0, 0], atol=1e-6) or np.any(
        np.abs(m.geom_pos[g][:2]) > 1e-6
    ):
        return None
    return float(m.geom_size[g][0]), float(m.geom_size[g][1])


def _positions(scene: Scene, state: np.ndarray, objects: Sequence[str]) -> np.ndarray:
    m = scene.model
    return np.stack([state[1 : 1 + m.nq][scene.object_qpos_slice(o)][:3] for o in objects])


def _support(scene: Scene, state: np.ndarray, obj: str) -> tuple[str, np.ndarray]:
    """What `obj` rests on at `state` (the touching object or fixture below its centre, else the world)
    and its offset in that support's frame."""
    scene.set_state(state)
    centre = scene.object_pose_matrix(obj)[:3, 3]
    best, best_z = "", -np.inf
    for e in scene.entities:
        if e.kind == "arm" or e.name == obj or not scene.in_contact(obj, e.name):
            continue
        z = scene.body_pose_matrix(e.body or e.name)[2, 3]
        if z < centre[2] and z > best_z:
            best, best_z = e.name, z
    return best, _offset(scene, obj, best)


def _offset(scene: Scene, obj: str, support: str) -> np.ndarray:
    centre = scene.object_pose_matrix(obj)[:3, 3]
    if not support:
        return centre.copy()
    entity = next(e for e in scene.entities if e.name == support)
    T = scene.body_pose_matrix(entity.body or entity.name)
    # The support's yaw only: a cube stacked on a cube sits above its centre whatever way either turns.
    yaw = np.arctan2(T[1, 0], T[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    d = centre - T[:3, 3]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
