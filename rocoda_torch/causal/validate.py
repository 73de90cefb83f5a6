"""Physical validation of counterfactual states in MuJoCo: a resampled partition touches no arm or object
outside it (a touch would be a causal interaction the partition does not have), sinks no deeper than a
tolerance into fixtures (the table it rests on), and its resting objects stay put over a short settle with
the arms held where they are."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..sim.scene import Scene

CONTACT = "contact"  # touches an arm or object outside its partition
PENETRATION = "penetration"  # sinks into a fixture
UNSETTLED = "unsettled"


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""  # CONTACT, PENETRATION or UNSETTLED when not ok
    detail: str = ""


VALID = Verdict(True)


class CounterfactualValidator:
    """Checks states of one scene. `labels` (one per scene entity, plus a last -1 for the world) give the
    partition each entity's state came from: -1 kept from the source, k >= 0 resampled partition k."""

    def __init__(
        self,
        scene: Scene,
        *,
        penetration_tol: float = 1e-3,
        settle_steps: int = 40,
        settle_tol: float = 3e-3,
        resting_speed: float = 0.02,
    ) -> None:
        self.scene = scene
        self.penetration_tol = penetration_tol
        self.settle_steps = settle_steps
        self.settle_tol = settle_tol
        self.resting_speed = resting_speed
        m = scene.model
        self._scratch = mujoco.MjData(m)
        # Position actuators on joints hold the arm where it is during a settle.
        # Entities with a state (arms, objects); fixtures and the world (the last entry) have none.
        self._stateful = np.array([e.kind != "fixture" for e in scene.entities] + [False])
        # Position servos hold their joints where they are; torque-driven arms (robosuite's motors) are
        # held kinematically instead, their joints put back after every physics step.
        servo_joints = set()
        pinned_q, pinned_v = [], []
        for spec in scene.arm_specs.values():
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in spec.joints]
            if spec.drive == "torque":
                pinned_q += [int(m.jnt_qposadr[j]) for j in ids]
                pinned_v += [int(m.jnt_dofadr[j]) for j in ids]
            else:
                servo_joints.update(ids)
        self._pinned_q, self._pinned_v = np.array(pinned_q, dtype=int), np.array(pinned_v, dtype=int)
        self._held = [
            (a, int(m.jnt_qposadr[m.actuator_trnid[a, 0]]))
            for a in range(m.nu)
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
            and (int(m.actuator_trnid[a, 0]) in servo_joints or not _is_motor(m, a))
        ]

    def contacts_ok(self, state: np.ndarray, labels: np.ndarray) -> Verdict:
        """Scan the contacts at `state`: between a resampled partition and an arm or object outside it, any
        contact is rejected; with a fixture or the world, penetration beyond `penetration_tol` is."""
        scene = self.scene
        pairs = scene.detect_contacts(state)
        if len(pairs) == 0:
            return VALID
        e1, e2, depth = pairs[:, 0].astype(int), pairs[:, 1].astype(int), pairs[:, 2]
        l1, l2 = labels[e1], labels[e2]  # labels[-1] is the world's: -1
        crossing = (l1 != l2) & ((l1 >= 0) | (l2 >= 0))
        both_stateful = self._stateful[e1] & self._stateful[e2]
        bad = crossing & (both_stateful | (depth > self.penetration_tol))
        if not bad.any():
            return VALID
        i = int(np.flatnonzero(bad)[0])
        names = [scene.entities[e].name if e >= 0 else "world" for e in (e1[i], e2[i])]
        reason = CONTACT if both_stateful[i] else PENETRATION
        return Verdict(False, reason, f"{names[0]} / {names[1]} {1000 * depth[i]:.1f} mm")

    def settles(self, state: np.ndarray, resampled_objects: Sequence[str]) -> Verdict:
        """Step `settle_steps` physics steps from `state` with the arms held; each resampled object that was
        at rest must move less than `settle_tol`."""
        scene, m, d = self.scene, self.scene.model, self._scratch
        resting = []
        for name in resampled_objects:
            v = state[1 + m.nq + scene.object_qvel_slice(name).start :][:3]
            if np.linalg.norm(v) < self.resting_speed:
                resting.append(name)
        if not resting:
            return VALID
        d.time = state[0]
        d.qpos[:] = state[1 : 1 + m.nq]
        d.qvel[:] = state[1 + m.nq :]
        d.qacc_warmstart[:] = 0.0
        for a, q in self._held:
            d.ctrl[a] = d.qpos[q]
        before = {n: d.qpos[scene.object_qpos_slice(n)][:3].copy() for n in resting}
        if len(self._pinned_q):
            q_pinned = d.qpos[self._pinned_q].copy()
            for _ in range(self.settle_steps):
                mujoco.mj_step(m, d)
                d.qpos[self._pinned_q] = q_pinned
                d.qvel[self._pinned_v] = 0.0
        else:
            mujoco.mj_step(m, d, nstep=self.settle_steps)
        for name in resting:
            moved = float(np.linalg.norm(d.qpos[scene.object_qpos_slice(name)][:3] - before[name]))
            if moved > self.settle_tol:
                return Verdict(False, UNSETTLED, f"{name} moved {1000 * moved:.1f} mm")
        return VALID


def _is_motor(m: mujoco.MjModel, a: int) -> bool:
    return int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)


def recorded_penetration(scene: Scene, episodes, stride: int = 2) -> float:
    """The deepest an object sinks into a fixture or the world in the source demos (every `stride`-th
    state): contacts as soft as the recorded model's are no deeper in a counterfactual than in the data
    itself (a robosuite cube lands ~2 mm deep in the first steps of a demo)."""
    objects = np.array([e.kind == "object" for e in scene.entities] + [False])
    static = np.array([e.kind == "fixture" for e in scene.entities] + [True])  # the last entry: the world
    deepest = 0.0
    for ep in episodes:
        for state in np.asarray(ep.states)[::stride]:
            pairs = scene.detect_contacts(state)
            if len(pairs) == 0:
                continue
            e1, e2, depth = pairs[:, 0].astype(int), pairs[:, 1].astype(int), pairs[:, 2]
            mixed = (objects[e1] & static[e2]) | (objects[e2] & static[e1])
            if mixed.any():
                deepest = max(deepest, float(depth[mixed].max()))
    return deepest
