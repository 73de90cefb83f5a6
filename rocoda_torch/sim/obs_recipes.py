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

robosuite 1.5 reads body and site poses before the last physics substep's positions are integrated, so
its observations (and camera frames) show each recorded state one physics step earlier. Both readings are
tried; `lag_steps` is 1 where the earlier one explains the file exactly (then `posed` gives the positions
a frame of the file was rendered at). A key that neither reading reproduces exactly is accepted to
`LOOSE_TOLERANCE`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..episodes import Episode
from .scene import Scene

TOLERANCE = 1e-5
LOOSE_TOLERANCE = 2e-3
SAMPLES = 24  # states per source demo compared, spread over the demo

# (data at the recorded state, data at the positions its observations show) -> value
Quantity = Callable[[mujoco.MjData, mujoco.MjData], np.ndarray]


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
            Candidate(f"{arm}.joint_pos", n, lambda d, p, i=qadr: d.qpos[i], arms=a),
            Candidate(f"{arm}.joint_cos", n, lambda d, p, i=qadr: np.cos(d.qpos[i]), arms=a),
            Candidate(f"{arm}.joint_sin", n, lambda d, p, i=qadr: np.sin(d.qpos[i]), arms=a),
            Candidate(f"{arm}.joint_vel", n, lambda d, p, i=vadr: d.qvel[i], arms=a),
        ]
        if nf:
            out += [
                Candidate(f"{arm}.finger_pos", nf, lambda d, p, i=fadr: d.qpos[i], arms=a),
                Candidate(f"{arm}.finger_vel", nf, lambda d, p, i=fvadr: d.qvel[i], arms=a),
            ]
        site = m.site(spec.tcp_site).id
        points.append((f"{arm}.tcp", lambda d, p, s=site: p.site_xpos[s].copy(), frozenset(), a))
        out.append(
            Candidate(f"{arm}.tcp_quat", 4, lambda d, p, s=site: _quat_xyzw(p.site_xmat[s]), True, arms=a)
        )
        # Orientation of every body from the hand up to the arm's base (robosuite reports a hand body's).
        b = int(m.site_bodyid[site])
        base = m.body(spec.base).id
        while b > 0 and b != base:
            out.append(
                Candidate(f"{arm}.body{b}_quat", 4, lambda d, p, i=b: _quat_xyzw(p.xmat[i]), True, arms=a)
            )
            b = int(m.body_parentid[b])
    for name in scene.object_names:
        o = frozenset([name])
        qp = scene.object_qpos_slice(name)
        points.append((name, lambda d, p, s=qp: p.qpos[s][:3].copy(), o, frozenset()))
        out.append(
            Candidate(f"{name}.quat", 4, lambda d, p, s=qp: p.qpos[s][[4, 5, 6, 3]].copy(), True, objects=o)
        )
    for name, fn, objs, arms in points:
        out.append(Candidate(f"{name}.pos", 3, fn, objects=objs, arms=arms))
    for i, (na, fa, oa, aa) in enumerate(points):
        for nb, fb, ob, ab in points[i + 1 :]:
            out.append(
                Candidate(
                    f"{na}-{nb}", 3, lambda d, p, f=fa, g=fb: f(d, p) - g(d, p), objects=oa | ob, arms=aa | ab
                )
            )
            out.append(
                Candidate(
                    f"{nb}-{na}", 3, lambda d, p, f=fa, g=fb: g(d, p) - f(d, p), objects=oa | ob, arms=aa | ab
                )
            )
    return out


class ObsRecipes:
    """Recipes for the low-dimensional keys of a set of source demos (see the module docstring)."""

    def __init__(self, scene: Scene, episodes: Sequence[Episode]) -> None:
        self.scene = scene
        self._data = mujoco.MjData(scene.model)
        self._posed = mujoco.MjData(scene.model)
        cands = candidates(scene)
        keys = _low_dim_keys(episodes)
        rows = _sample_rows(episodes)
        states = [np.asarray(episodes[e].states)[t] for e, t in rows]
        recorded = {
            k: np.stack([np.asarray(episodes[e].obs[k][t], dtype=np.float64) for e, t in rows]) for k in keys
        }
        found = {}
        for lag in (0, 1):
            values = self._evaluate(cands, states, lag)
            found[lag] = {
                k: r for k in keys if (r := _explain(recorded[k], cands, values, TOLERANCE)) is not None
            }
        self.lag_steps = 1 if len(found[1]) > len(found[0]) else 0
        self.recipes: dict[str, list[Candidate]] = dict(found[self.lag_steps])
        values = self._evaluate(cands, states, self.lag_steps)
        self.unexplained: list[str] = []
        for key in keys:
            if key in self.recipes:
                continue
            recipe = _explain(recorded[key], cands, values, LOOSE_TOLERANCE)
            if recipe is None:
                self.unexplained.append(key)
            else:
                self.recipes[key] = recipe
        self.recipes = {k: self.recipes[k] for k in keys if k in self.recipes}

    def posed(self, state: np.ndarray) -> np.ndarray:
        """The positions (qpos) that the file's observations and frames show for a flat state."""
        m = self.scene.model
        qpos = np.array(state[1 : 1 + m.nq], dtype=np.float64)
        if self.lag_steps:
            mujoco.mj_integratePos(m, qpos, np.asarray(state[1 + m.nq :], dtype=np.float64), -m.opt.timestep)
        return qpos

    def _evaluate(self, cands: list[Candidate], states: Sequence[np.ndarray], lag: int | None = None) -> dict:
        lag = self.lag_steps if lag is None else lag
        out = {c.name: np.empty((len(states), c.width)) for c in cands}
        m, now, posed = self.scene.model, self._data, self._posed
        for r, state in enumerate(states):
            now.qpos[:] = state[1 : 1 + m.nq]
            now.qvel[:] = state[1 + m.nq :]
            posed.qpos[:] = now.qpos
            if lag:
                mujoco.mj_integratePos(m, posed.qpos, now.qvel, -m.opt.timestep)
            mujoco.mj_kinematics(m, posed)
            for c in cands:
                out[c.name][r] = c.fn(now, posed)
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
    recorded: np.ndarray, cands: list[Candidate], values: dict[str, np.ndarray], tolerance: float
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
            if err < tolerance:
                recipe.append(c)
                at += c.width
                break
        else:
            return None
    return recipe
