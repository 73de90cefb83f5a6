"""Arms, grippers and objects of a recorded model, found from robosuite's naming (robosuite 1.4 / 1.5,
MimicGen and LIBERO use it): arm `i`'s joints, actuators and base body carry the prefix `robot{i}_`, its
gripper's joints and actuators `gripper{i}_` (1.5 adds the arm side, `gripper{i}_right_`), its tool site
is `gripper{i}_right_grip_site` (1.5) or `gripper{i}_grip_site` (1.4); objects are free-jointed bodies
whose joint is `<object>_joint0`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np

from .arms import ArmSpec

ONE_DOF = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
ROBOSUITE_GRIPPER_SPEED = 0.2  # robosuite's grippers (Panda, Robotiq 85, Rethink) move 0.2 a step


class NamingError(ValueError):
    """The model's names do not follow robosuite's conventions and no override was given."""


def _names(model: mujoco.MjModel, kind: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, kind, i) or "" for i in range(count)]


def discover_arms(
    model: mujoco.MjModel, *, ready: Mapping[str, Sequence[float]] | None = None, where: str = "model"
) -> dict[str, ArmSpec]:
    """`{"robot0": ArmSpec, ...}` for every `robot{i}_` arm of the model; `ready[name]` replaces the
    model's reference configuration as the arm's ready pose."""
    joints = _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
    indices = sorted({int(m.group(1)) for j in joints if (m := re.match(r"robot(\d+)_", j))})
    if not indices:
        raise NamingError(
            f"{where}: no arm found: no joint is named robot<i>_... as robosuite names them "
            f"(joints: {joints[:12]}{'...' if len(joints) > 12 else ''}); give the arms explicitly"
        )
    return {f"robot{i}": _arm(model, i, joints, (ready or {}).get(f"robot{i}"), where) for i in indices}


def _arm(model: mujoco.MjModel, i: int, joints: list[str], ready, where: str) -> ArmSpec:
    name = f"robot{i}"
    arm_joints = [
        j for k, j in enumerate(joints) if j.startswith(f"robot{i}_") and int(model.jnt_type[k]) in ONE_DOF
    ]
    fingers = [
        j for k, j in enumerate(joints) if j.startswith(f"gripper{i}_") and int(model.jnt_type[k]) in ONE_DOF
    ]
    by_joint = _actuators_by_joint(model)
    missing = [j for j in arm_joints if j not in by_joint]
    if missing:
        raise NamingError(f"{where}: arm {name!r}: joints {missing} have no actuator")
    actuators = [by_joint[j] for j in arm_joints]
    act_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in actuators]
    motors = [_is_motor(model, a) for a in act_ids]
    if all(motors):
        drive = "torque"
    elif not any(motors):
        drive = "position"
    else:
        raise NamingError(f"{where}: arm {name!r} mixes torque and position actuators: {actuators}")
    act_names = _names(model, mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu)
    gripper_acts = [by_joint[j] for j in fingers if j in by_joint]
    gripper_acts += [a for a in act_names if a.startswith(f"gripper{i}_") and a not in gripper_acts]
    site = _tool_site(model, i, where)
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in arm_joints]
    limits = tuple(
        (float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1]))
        if model.jnt_limited[j]
        else (-2 * math.pi, 2 * math.pi)
        for j in jids
    )
    q_ready = (
        tuple(float(v) for v in ready)
        if ready is not None
        else tuple(float(model.qpos0[model.jnt_qposadr[j]]) for j in jids)
    )
    base = f"robot{i}_base"
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base) < 0:
        raise NamingError(f"{where}: arm {name!r}: the model has no base body {base!r}")
    site_body = int(model.site_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)])
    sides = finger_sides(model, site_body, fingers)
    open_, closed = _gripper_ends(model, gripper_acts, sides)
    return ArmSpec(
        joints=tuple(arm_joints),
        actuators=tuple(actuators),
        fingers=tuple(fingers),
        gripper_actuators=tuple(gripper_acts),
        base=base,
        hand=mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, site_body),
        tcp_site=site,
        limits=limits,
        ready=q_ready,
        drive=drive,
        gripper_open=open_,
        gripper_closed=closed,
        finger_bodies=tuple(side[0] for side in sides),
        gripper_speed=ROBOSUITE_GRIPPER_SPEED if gripper_acts else None,
        name=name,
    )


def _actuators_by_joint(model: mujoco.MjModel) -> dict[str, str]:
    out = {}
    for a in range(model.nu):
        if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
            j = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[a, 0]))
            out.setdefault(j, mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a))
    return out


def _is_motor(model: mujoco.MjModel, a: int) -> bool:
    """A plain force/torque actuator: fixed gain, no bias (a position servo has a bias -kp * q)."""
    return int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE) and not np.any(
        model.actuator_biasprm[a, :3]
    )


def _tool_site(model: mujoco.MjModel, i: int, where: str) -> str:
    for candidate in (f"gripper{i}_right_grip_site", f"gripper{i}_grip_site"):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, candidate) >= 0:
            return candidate
    sites = [s for s in _names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite) if s.startswith(f"gripper{i}_")]
    grip = [s for s in sites if s.endswith("grip_site")]
    if grip:
        return grip[0]
    raise NamingError(
        f"{where}: arm 'robot{i}': no tool site gripper{i}_right_grip_site or gripper{i}_grip_site "
        f"(gripper sites: {sites})"
    )


def finger_sides(model: mujoco.MjModel, tool_body: int, fingers: Sequence[str]) -> list[list[str]]:
    """The gripper's fingers as sides: the subtrees under the gripper's root body (the tool body's parent)
    that hold a finger joint, grouped by 'left' / 'right' in their names (a Robotiq finger has several
    such subtrees per side). Each side lists its body names, top body first."""
    root = int(model.body_parentid[tool_body])
    finger_jids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f) for f in fingers}
    children = [b for b in range(model.nbody) if int(model.body_parentid[b]) == root and b != root]
    sides: dict[str, list[str]] = {}
    for c in children:
        subtree = _subtree(model, c)
        has_finger = any(
            j in finger_jids
            for b in subtree
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])
        )
        if not has_finger:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, c) or str(c)
        label = _side(name)
        sides.setdefault(label, []).extend(
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in subtree
        )
    return list(sides.values())


def _side(body: str) -> str:
    """'left' or 'right' from a finger body's name, past robosuite's `gripper{i}_` and arm-side prefixes."""
    rest = re.sub(r"^gripper\d+_", "", body.lower())
    side_prefix = re.match(r"(right|left)_", rest)
    if side_prefix and re.search("left|right", rest[side_prefix.end() :]):
        rest = rest[side_prefix.end() :]  # robosuite 1.5's arm side, 'gripper0_right_left_inner_finger'
    return "left" if "left" in rest else "right" if "right" in rest else body


def _subtree(model: mujoco.MjModel, body: int) -> list[int]:
    out = [body]
    for b in range(body + 1, model.nbody):
        if int(model.body_parentid[b]) in out:
            out.append(b)
    return out


def _gripper_ends(
    model: mujoco.MjModel, actuators: Sequence[str], sides: list[list[str]]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(open, closed) command of each gripper actuator: the end of its control range that spreads the
    finger sides apart is 'open', found by placing the actuated joint at each end (kinematics only)."""
    data = mujoco.MjData(model)
    side_ids = [[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in s] for s in sides]
    open_, closed = [], []
    for name in actuators:
        a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        lo, hi = (float(v) for v in model.actuator_ctrlrange[a])
        spread = []
        for end in (lo, hi):
            data.qpos[:] = model.qpos0
            if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
                data.qpos[model.jnt_qposadr[int(model.actuator_trnid[a, 0])]] = end
            mujoco.mj_kinematics(model, data)
            spread.append(_spread(data, side_ids))
        if spread[0] >= spread[1]:
            open_.append(lo)
            closed.append(hi)
        else:
            open_.append(hi)
            closed.append(lo)
    return tuple(open_), tuple(closed)


def _spread(data: mujoco.MjData, sides: list[list[int]]) -> float:
    if len(sides) < 2:
        return 0.0
    centres = [data.xpos[ids].mean(axis=0) for ids in sides]
    return float(sum(np.linalg.norm(a - b) for k, a in enumerate(centres) for b in centres[k + 1 :]))


def discover_objects(
    model: mujoco.MjModel, names: Sequence[str] | None = None, *, where: str = "model"
) -> dict[str, str]:
    """`{object name: body name}`: each named object (MimicGen's `datagen_info/object_poses` keys) by its
    free joint `<name>_joint0`, a body `<name>` or `<name>_main`; without names, every free-jointed body,
    named by its joint without the `_joint0` suffix."""
    free = [j for j in range(model.njnt) if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)]
    by_joint = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "": j for j in free}
    body_of = {j: mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.jnt_bodyid[j])) for j in free}
    if names is None:
        return {(n.removesuffix("_joint0") or body_of[j]): body_of[j] for n, j in by_joint.items()}
    out = {}
    free_bodies = set(body_of.values())
    for name in names:
        if f"{name}_joint0" in by_joint:
            out[name] = body_of[by_joint[f"{name}_joint0"]]
        elif name in free_bodies:
            out[name] = name
        elif f"{name}_main" in free_bodies:
            out[name] = f"{name}_main"
        else:
            raise NamingError(
                f"{where}: object {name!r} has no free joint {name}_joint0 nor a free body {name!r}; "
                f"free bodies are {sorted(free_bodies)}"
            )
    return out


def fixture_bodies(model: mujoco.MjModel) -> tuple[str, ...]:
    """Static task bodies that objects rest on (robosuite's 'table')."""
    return tuple(b for b in ("table",) if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) >= 0)
