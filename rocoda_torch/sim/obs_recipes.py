"""Low-dimensional observations of a recorded scene recomputed at new states, in the source file's own
keys and layout.

A robosuite file stores `robot0_eef_pos`, `robot0_eef_quat`, `cubeA_pos`, `gripper_to_cubeA`, an
`object` vector that concatenates several of these, and so on. Rather than hard-coding one framework's
formulas, each key's recipe is found by matching: quantities the model gives at a state (joint positions
and their cosines and sines, joint velocities, finger positions, site and body positions and orientations,
object positions and orientations, differences of positions) are compared with the recorded values on
sample states of the source demos, and a key is explained when a candidate, or a concatenation of them,
reproduces it to `TOLERANCE` on every sample. Keys no recipe explains (robosuite's `joint_acc`, which
needs the dynamics) cannot be recomputed: episodes with changed states leave them out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..episodes import Episode
from .scene import Scene

TOLERANCE = 2e-3
SAMPLES = 24  # states per source demo compared, spread over the demo

Quantity = Callable[[mujoco.MjData], np.ndarray]


@dataclass(frozen=True)
class Candidate:
    name: str
    width: int
    fn: Quantity
    quaternion: bool = False  # compared up to sign
    objects: frozenset = frozenset()  # objects whose state it depends on
    arms: frozenset = frozenset()


def _quat_xyzw(xmat: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(xmat, dtype=np.float64))
    return q[[1, 2, 3, 0]]


def candidates(scene: Scene) -> list[Candidate]:
    m = scene.model
    out: list[Candidate] = []
    points: list[tuple[str, Quantity, frozenset, frozenset]] = []
    for arm, spec in scene.arm_specs.items():
        a = frozenset([arm])
        qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in spec.joints])
        vadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in spec.joints])
        fadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in spec.fingers], dtype=np.int64)
        fvadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in spec.fingers], dtype=np.int64)
        n, nf = len(qadr), len(fadr)
        out += [
            Candidate(f"{arm}.joint_pos", n, lambda d, i=qadr: d.qpos[i], arms=a),
            Candidate(f"{arm}.joint_cos", n, lambda d, i=qadr: np.cos(d.qpos[i]), arms=a),
            Candidate(f"{arm}.joint_sin", n, lambda d, i=qadr: np.sin(d.qpos[i]), arms=a),
            Candidate(f"{arm}.joint_vel", n, lambda d, i=vadr: d.qvel[i], arms=a),
        ]
        if nf:
            out += [
                Candidate(f"{arm}.finger_pos", nf, lambda d, i=fadr: d.qpos[i], arms=a),
                Candidate(f"{arm}.finger_vel", nf, lambda d, i=fvadr: d.qvel[i], arms=a),
            ]
        site = m.site(spec.tcp_site).id
        points.append((f"{arm}.tcp", lambda d, s=site: d.site_xpos[s].copy(), frozenset(), a))
        out.append(
            Candidate(f"{arm}.tcp_quat", 4, lambda d, s=site: _quat_xyzw(d.site_xmat[s]), True, arms=a)
        )
        # Orientation of every body from the hand up to the arm's base (robosuite reports a hand body's).
        b = int(m.site_bodyid[site])
        base = m.body(spec.base).id
        while b > 0 and b != base:
            out.append(
                Candidate(f"{arm}.body{b}_quat", 4, lambda d, i=b: _quat_xyzw(d.xmat[i]), True, arms=a)
            )
            b = int(m.body_parentid[b])
    for name in scene.object_names:
        o = frozenset([name])
        qp = scene.object_qpos_slice(name)
        points.append((name, lambda d, s=qp: d.qpos[s][:3].copy(), o, frozenset()))
        out.append(
            Candidate(f"{name}.quat", 4, lambda d, s=qp: d.qpos[s][[4, 5, 6, 3]].copy(), True, objects=o)
        )
    for name, fn, objs, arms in points:
        out.append(Candidate(f"{name}.pos", 3, fn, objects=objs, arms=arms))
    for i, (na, fa, oa, aa) in enumerate(points):
        for nb, fb, ob, ab in points[i + 1 :]:
            out.append(
                Candidate(f"{na}-{nb}", 3, lambda d, f=fa, g=fb: f(d) - g(d), objects=oa | ob, arms=aa | ab)
            )
            out.append(
                Candidate(f"{nb}-{na}", 3, lambda d, f=fa, g=fb: g(d) - f(d), objects=oa | ob, arms=aa | ab)
            )
    return out


class ObsRecipes:
    """Recipes for the low-dimensional keys of a set of source demos (see the module docstring)."""

    def __init__(self, scene: Scene, episodes: Sequence[Episode]) -> None:
        self.scene = scene
        self._data = mujoco.MjData(scene.model)
        cands = candidates(scene)
        keys = _low_dim_keys(episodes)
        rows = _sample_rows(episodes)
        values = self._evaluate(cands, [np.asarray(episodes[e].states)[t] for e, t in rows])
        self.recipes: dict[str, list[Candidate]] = {}
        self.unexplained: list[str] = []
        for key in keys:
            recorded = np.stack([np.asarray(episodes[e].obs[key][t], dtype=np.float64) for e, t in rows])
            recipe = _explain(recorded, cands, values)
            if recipe is None:
                self.unexplained.append(key)
            else:
                self.recipes[key] = recipe

    def _evaluate(self, cands: list[Candidate], states: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
        out = {c.name: np.empty((len(states), c.width)) for c in cands}
        m, d = self.scene.model, self._data
        for r, state in enumerate(states):
            d.qpos[:] = state[1 : 1 + m.nq]
            d.qvel[:] = state[1 + m.nq :]
            mujoco.mj_kinematics(m, d)
            for c in cands:
                out[c.name][r] = c.fn(d)
        return out

    def depends_on_objects(self, key: str) -> bool:
        return any(c.objects for c in self.recipes[key])

    def compute(self, states: np.ndarray, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The explained keys (or `keys` of them) along flat states (T, S), float64 (float32 as stored is
        the caller's choice)."""
        keys = list(self.recipes) if keys is None else list(keys)
        parts = {c.name: c for k in keys for c in self.recipes[k]}
        values = self._evaluate(list(parts.values()), np.atleast_2d(states))
        return {k: np.concatenate([values[c.name] for c in self.recipes[k]], axis=1) for k in keys}


def _low_dim_keys(episodes: Sequence[Episode]) -> list[str]:
    keys = None
    for ep in episodes:
        mine = [k for k, v in ep.obs.items() if len(getattr(v, "shape", ())) == 2]
        keys = mine if keys is None else [k for k in keys if k in mine]
    return keys or []


def _sample_rows(episodes: Sequence[Episode]) -> list[tuple[int, int]]:
    rows = []
    for e, ep in enumerate(episodes[:3]):
        n = len(ep)
        rows += [(e, int(t)) for t in np.unique(np.linspace(0, n - 1, min(SAMPLES, n)).astype(int))]
    return rows


def _explain(
    recorded: np.ndarray, cands: list[Candidate], values: dict[str, np.ndarray]
) -> list[Candidate] | None:
    """Candidates whose concatenation reproduces `recorded` (rows, D), found block by block."""
    width = recorded.shape[1]
    recipe: list[Candidate] = []
    at = 0
    while at < width:
        for c in sorted(cands, key=lambda c: -c.width):
            if at + c.width > width:
                continue
            block, v = recorded[:, at : at + c.width], values[c.name]
            err = np.abs(block - v).max()
            if c.quaternion:
                err = min(err, np.abs(block + v).max())
            if err < TOLERANCE:
                recipe.append(c)
                at += c.width
                break
        else:
            return None
    return recipe
