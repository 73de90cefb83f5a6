#!/usr/bin/env python
"""Record short scripted demos of robosuite's Stack task into a robomimic-layout HDF5 file.

Runs with the robosuite virtual environment's python (scripts/setup_robosuite_venv.sh), never the project's
.venv: robosuite 1.5.2 needs mujoco 3.3.7 and numpy<2.

    MUJOCO_GL=egl .venv-robosuite/bin/python scripts/record_robosuite_fixture.py \
        --robot Panda --demos 5 --seed 0 --out tests/fixtures/robosuite/stack_panda.hdf5

The file is laid out the way robomimic's / MimicGen's data collection writes it:

    data                     attrs total, env_args (JSON: env_name, type, env_version, env_kwargs)
    data/demo_<i>            attrs num_samples, model_file (the MJCF of env.sim.model.get_xml()), seed
        states   (T, S) f8   env.sim.get_state().flatten() = [time, qpos, qvel], taken BEFORE each action
        actions  (T, 7)      OSC_POSE delta (dx, dy, dz, ax, ay, az) in [-1, 1], gripper (-1 open, +1 close)
        rewards, dones (T,)
        obs/<key>            every robosuite observation key, taken BEFORE each action; `object-state`
                             is stored as `object` (robomimic's name); camera images uint8 (T, H, W, 3)
                             exactly as robosuite returns them (OpenGL convention: rows bottom-up, not
                             flipped here), gzip-compressed, one frame per chunk
        datagen_info/        MimicGen's per-step annotations, world frame, forward kinematics of `states`
                             (robosuite's own position obs and images lag them by one 2 ms physics
                             substep, see Probe.fresh):
            eef_pose (T, 4, 4)          pose of the grip site (gripper0_right_grip_site)
            target_pose (T, 4, 4)       the pose the delta action commands: eef position + scaled delta
                                        translation, eef rotation pre-multiplied by the scaled delta rotation
                                        (both deltas are given in the robot base frame, rotated to world here)
            object_poses/cubeA, cubeB (T, 4, 4)
            subtask_term_signals/grasp (T,) int   1 while cubeA is grasped (env._check_grasp)
            gripper_action (T, 1)

Only demos whose final step satisfies env._check_success() are kept. The file is written under a temporary
name and renamed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py
import mujoco
import robosuite
from robosuite.controllers import load_composite_controller_config

POS_SCALE = 0.05  # OSC_POSE output_max for translation (m per action unit), checked against the controller
ROT_SCALE = 0.5  # OSC_POSE output_max for rotation (rad per action unit)


# ----------------------------------------------------------------------------------------------------
# small rotation helpers (own code, numpy only)


def quat_wxyz_to_mat(q):
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotvec_to_mat(v):
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def pose(pos, rot):
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = pos
    return out


def wrap_quarter(angle):
    """Wrap an angle into [-pi/4, pi/4): a cube looks the same every quarter turn about its vertical axis."""
    return (angle + np.pi / 4) % (np.pi / 2) - np.pi / 4


# ----------------------------------------------------------------------------------------------------
# environment


def env_kwargs_for(robot: str, cameras: list[str], size: int, horizon: int) -> dict:
    controller = load_composite_controller_config(controller="BASIC")
    arm = controller["body_parts"]["right"]
    assert arm["type"] == "OSC_POSE" and arm["input_type"] == "delta", arm
    assert np.allclose(arm["output_max"], [POS_SCALE] * 3 + [ROT_SCALE] * 3), arm["output_max"]
    return {
        "robots": [robot],
        "controller_configs": controller,
        "gripper_types": "default",
        "has_renderer": False,
        "has_offscreen_renderer": bool(cameras),
        "use_camera_obs": bool(cameras),
        "use_object_obs": True,
        "camera_names": list(cameras) if cameras else ["agentview"],
        "camera_heights": size,
        "camera_widths": size,
        "camera_depths": False,
        "control_freq": 20,
        "reward_shaping": False,
        "ignore_done": True,
        "horizon": horizon,
        "hard_reset": False,
        "lite_physics": True,
    }


class Probe:
    """Reads what the expert and datagen_info need straight from the sim."""

    def __init__(self, env):
        self.env = env
        self.robot = env.robots[0]
        self.arm = self.robot.arms[0]
        self.controller = self.robot.part_controllers[self.arm]
        self.grip_site = self.robot.gripper[self.arm].important_sites["grip_site"]
        self.base_site = f"{self.robot.robot_model.naming_prefix}{self.arm}_center"
        self._kin = mujoco.MjData(env.sim.model._model)  # scratch data for forward kinematics of the state

    def fresh(self):
        """MjData whose kinematics match the current state (qpos). After a robosuite step, env.sim.data's
        xpos/xmat still belong to the last physics substep's pre-integration qpos (mj_step2 integrates without
        recomputing kinematics); robosuite's own position observations and images carry that 2 ms lag, the
        controller (which runs after mj_step1 of the next step) does not. datagen_info uses these fresh poses
        so that it agrees with `states` and with the goal the controller sets."""
        d = self._kin
        d.qpos[:] = self.env.sim.data.qpos
        d.qvel[:] = self.env.sim.data.qvel
        mujoco.mj_kinematics(self.env.sim.model._model, d)
        return d

    def fresh_site_pose(self, name):
        d = self.fresh()
        i = self.env.sim.model.site_name2id(name)
        return np.array(d.site_xpos[i]), np.array(d.site_xmat[i]).reshape(3, 3)

    def fresh_body_pose(self, name):
        d = self.fresh()
        i = self.env.sim.model.body_name2id(name)
        return np.array(d.xpos[i]), np.array(d.xmat[i]).reshape(3, 3)

    def site_pose(self, name):
        sim = self.env.sim
        i = sim.model.site_name2id(name)
        return np.array(sim.data.site_xpos[i]), np.array(sim.data.site_xmat[i]).reshape(3, 3)

    def eef(self):
        return self.site_pose(self.grip_site)

    def base_rot(self):
        # The controller's reference frame ("base"): the arm's <prefix><arm>_center site.
        return self.site_pose(self.base_site)[1]

    def body_pose(self, name):
        sim = self.env.sim
        i = sim.model.body_name2id(name)
        return np.array(sim.data.body_xpos[i]), np.array(sim.data.body_xmat[i]).reshape(3, 3)

    def closing_axis_local(self):
        """Unit vector between the two finger pads in the grip site's frame (x for the stock grippers)."""
        sim = self.env.sim
        gripper = self.robot.gripper[self.arm]
        _pos, rot = self.eef()
        pads = []
        for side in ("left_fingerpad", "right_fingerpad"):
            gid = sim.model.geom_name2id(gripper.important_geoms[side][0])
            pads.append(np.array(sim.data.geom_xpos[gid]))
        d = rot.T @ (pads[1] - pads[0])
        d[2] = 0.0
        return d / np.linalg.norm(d)

    def grasping_cubeA(self):
        return bool(self.env._check_grasp(gripper=self.robot.gripper, object_geoms=self.env.cubeA))

    def target_pose(self, action):
        """World pose the OSC delta action commands (the controller's goal for this policy step)."""
        pos, rot = self.fresh_site_pose(self.grip_site)
        R_base = self.fresh_site_pose(self.base_site)[1]
        a = np.clip(np.asarray(action[:6], dtype=np.float64), -1.0, 1.0)
        dpos = R_base @ (a[:3] * POS_SCALE)
        drot = R_base @ (a[3:6] * ROT_SCALE)
        return pose(pos + dpos, rotvec_to_mat(drot) @ rot)


# ----------------------------------------------------------------------------------------------------
# scripted expert


class StackExpert:
    """Move above cubeA, descend, close, lift, move above cubeB, lower, open. Computed from the sim state."""

    HOVER = 0.07  # grip site above cubeA's centre before descending (m)
    CLEAR = 0.025  # gap kept between cubeA's bottom and cubeB's top while carrying (m)
    GAIN = 2.0  # commanded translation per step = GAIN * remaining error (then capped)
    MAX_SPEED = 1.0  # cap, as a fraction of the largest translation per step (0.05 m)

    def __init__(self, probe: Probe, env):
        self.p = probe
        self.env = env
        self.half_a = float(env.cubeA.size[2])
        self.half_b = float(env.cubeB.size[2])
        self.phase = "approach"
        self.count = 0
        self.grip = -1.0
        _, rot0 = probe.eef()
        self.down = rot0[:, 2].copy()  # the tool axis at reset (points down) is kept throughout
        self.close_axis = probe.closing_axis_local()
        self.grasped_for = 0

    def _cube_yaw_error(self, cube_rot, eef_rot, other_pos, cube_pos):
        """Yaw (about world z) that lines the fingers' closing direction up with a side axis of the cube.
        Of the two side axes, take the one that keeps the fingers off the other cube's side."""
        gy = eef_rot @ self.close_axis
        grip_yaw = np.arctan2(gy[1], gy[0])
        cube_yaw = np.arctan2(cube_rot[1, 0], cube_rot[0, 0])
        away = other_pos[:2] - cube_pos[:2]
        away = away / max(np.linalg.norm(away), 1e-9)
        best = None
        for k in (0.0, np.pi / 2):
            err = (
                wrap_quarter(cube_yaw - grip_yaw) + k + np.pi / 2
            ) % np.pi - np.pi / 2  # fingers: pi-symmetric
            yaw = grip_yaw + err
            along = abs(np.cos(yaw) * away[0] + np.sin(yaw) * away[1])  # fingers' reach toward the other cube
            score = along + 0.05 * abs(err)
            if best is None or score < best[0]:
                best = (score, err)
        return best[1]

    def _action(self, dpos_world, yaw_err, grip):
        _, rot = self.p.eef()
        R_base = self.p.base_rot()
        step = self.GAIN * np.asarray(dpos_world, dtype=np.float64)
        n = np.linalg.norm(step)
        cap = self.MAX_SPEED * POS_SCALE
        if n > cap:
            step = step * cap / n
        tilt = np.cross(rot[:, 2], self.down)  # small-angle correction that keeps the tool axis vertical
        rotvec = tilt + np.array([0.0, 0.0, yaw_err])
        a = np.zeros(7)
        a[:3] = np.clip(R_base.T @ step / POS_SCALE, -1, 1)
        a[3:6] = np.clip(R_base.T @ rotvec / ROT_SCALE, -1, 1)
        a[6] = grip
        return a

    def _next(self, phase):
        self.phase = phase
        self.count = 0

    def act(self):
        p = self.p
        eef_pos, eef_rot = p.eef()
        a_pos, a_rot = p.body_pose(self.env.cubeA.root_body)
        b_pos, _b_rot = p.body_pose(self.env.cubeB.root_body)
        self.count += 1
        yaw = 0.0
        if self.phase == "approach":
            target = a_pos + np.array([0, 0, self.HOVER])
            yaw = self._cube_yaw_error(a_rot, eef_rot, b_pos, a_pos)
            err = target - eef_pos
            if (
                np.linalg.norm(err[:2]) < 0.008 and abs(err[2]) < 0.02 and abs(yaw) < 0.08
            ) or self.count > 45:
                self._next("descend")
            return self._action(err, yaw, -1.0)
        if self.phase == "descend":
            target = a_pos + np.array([0, 0, -0.003])
            yaw = self._cube_yaw_error(a_rot, eef_rot, b_pos, a_pos)
            err = target - eef_pos
            if np.linalg.norm(err) < 0.01 or self.count > 30:
                self._next("close")
            return self._action(err, yaw, -1.0)
        if self.phase == "close":
            target = a_pos + np.array([0, 0, -0.003])
            self.grasped_for = self.grasped_for + 1 if self.p.grasping_cubeA() else 0
            if (self.count >= 5 and self.grasped_for >= 3) or self.count >= 12:
                self._next("lift")
            return self._action(0.25 * (target - eef_pos), 0.0, 1.0)
        # carrying: steer cubeA itself (compensates the grasp offset)
        carry_z = b_pos[2] + self.half_b + self.half_a + self.CLEAR
        if self.phase == "lift":
            goal_a = np.array([a_pos[0], a_pos[1], carry_z])
            err = goal_a - a_pos
            if err[2] < 0.02 or self.count > 25:
                self._next("move")
            return self._action(err, 0.0, 1.0)
        if self.phase == "move":
            goal_a = np.array([b_pos[0], b_pos[1], carry_z])
            err = goal_a - a_pos
            if np.linalg.norm(err[:2]) < 0.006 or self.count > 40:
                self._next("lower")
            return self._action(err, 0.0, 1.0)
        if self.phase == "lower":
            goal_a = b_pos + np.array([0, 0, self.half_b + self.half_a + 0.004])
            err = goal_a - a_pos
            if (
                abs(err[2]) < 0.006
                or self.env.check_contact(self.env.cubeA, self.env.cubeB)
                or self.count > 25
            ):
                self._next("release")
            return self._action(err, 0.0, 1.0)
        if self.phase == "release":
            return self._action(np.zeros(3), 0.0, -1.0)
        raise AssertionError(self.phase)


# ----------------------------------------------------------------------------------------------------
# recording


def seed_episode(env, seed: int, attempt: int):
    """Per-demo RNG. In robosuite 1.5.2 the object placement sampler (UniformRandomSampler) and the robot's
    initialization noise draw from env.rng (a numpy Generator made from the env's `seed` kwarg); the sampler
    keeps its own reference to it from model-load time. We swap in a fresh Generator per demo derived from
    (seed, attempt index) so each demo is reproducible on its own. This reaches into robosuite internals;
    acceptable because this script lives outside the library. numpy's global RNG is seeded too, in case any
    code path still uses it."""
    rng = np.random.default_rng([seed, attempt])
    env.rng = rng
    env.placement_initializer.rng = rng
    np.random.seed((seed * 1_000_003 + attempt) % (2**32))


def run_demo(env, probe: Probe, max_steps: int, extra_after_success: int):
    obs = env.reset()
    expert = StackExpert(probe, env)
    steps = []
    success_at = None
    for t in range(max_steps):
        state = env.sim.get_state().flatten()
        eef_pos, eef_rot = probe.fresh_site_pose(probe.grip_site)
        a_pos, a_rot = probe.fresh_body_pose(env.cubeA.root_body)
        b_pos, b_rot = probe.fresh_body_pose(env.cubeB.root_body)
        grasp = probe.grasping_cubeA()
        action = expert.act()
        rec = {
            "state": state,
            "obs": {k: np.array(v) for k, v in obs.items()},
            "action": action,
            "eef_pose": pose(eef_pos, eef_rot),
            "target_pose": probe.target_pose(action),
            "cubeA": pose(a_pos, a_rot),
            "cubeB": pose(b_pos, b_rot),
            "grasp": int(grasp),
        }
        obs, reward, _done, _ = env.step(action)
        rec["reward"] = float(reward)
        steps.append(rec)
        if success_at is None and env._check_success():
            success_at = t
        if success_at is not None and t >= success_at + extra_after_success:
            break
    success = bool(env._check_success())
    return steps, success, expert.phase


def write_demo(grp, steps, model_xml, image_keys, seed_used):
    T = len(steps)
    grp.attrs["num_samples"] = T
    grp.attrs["model_file"] = model_xml
    grp.attrs["seed"] = json.dumps(seed_used)
    grp.create_dataset("states", data=np.stack([s["state"] for s in steps]).astype(np.float64))
    grp.create_dataset("actions", data=np.stack([s["action"] for s in steps]).astype(np.float64))
    grp.create_dataset("rewards", data=np.array([s["reward"] for s in steps], dtype=np.float64))
    dones = np.zeros(T, dtype=np.int64)
    dones[-1] = 1
    grp.create_dataset("dones", data=dones)
    og = grp.create_group("obs")
    for key in steps[0]["obs"]:
        name = "object" if key == "object-state" else key
        arr = np.stack([s["obs"][key] for s in steps])
        if key in image_keys:
            og.create_dataset(
                name,
                data=arr.astype(np.uint8),
                chunks=(1, *arr.shape[1:]),
                compression="gzip",
                compression_opts=9,
            )
        else:
            og.create_dataset(name, data=arr)
    dg = grp.create_group("datagen_info")
    dg.create_dataset("eef_pose", data=np.stack([s["eef_pose"] for s in steps]))
    dg.create_dataset("target_pose", data=np.stack([s["target_pose"] for s in steps]))
    op = dg.create_group("object_poses")
    op.create_dataset("cubeA", data=np.stack([s["cubeA"] for s in steps]))
    op.create_dataset("cubeB", data=np.stack([s["cubeB"] for s in steps]))
    st = dg.create_group("subtask_term_signals")
    st.create_dataset("grasp", data=np.array([s["grasp"] for s in steps], dtype=np.int64))
    dg.create_dataset("gripper_action", data=np.stack([s["action"][6:7] for s in steps]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--robot", default="Panda", help="robosuite robot name: Panda, UR5e, Sawyer, Kinova3, ..."
    )
    ap.add_argument("--demos", type=int, default=5, help="successful demos to keep")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--camera-size", type=int, default=84)
    ap.add_argument(
        "--cameras",
        nargs="*",
        default=["agentview", "robot0_eye_in_hand"],
        help="camera names; give none (--cameras) for a fast run without images",
    )
    ap.add_argument("--max-steps", type=int, default=200, help="steps per attempt before giving up")
    ap.add_argument("--extra-steps", type=int, default=4, help="steps kept after the first successful step")
    ap.add_argument("--max-attempts", type=int, default=0, help="0: 3 * demos + 5")
    ap.add_argument("--dry-run", action="store_true", help="run the expert, report, write nothing")
    args = ap.parse_args(argv)

    cameras = list(args.cameras)
    env_kwargs = env_kwargs_for(args.robot, cameras, args.camera_size, horizon=max(1000, args.max_steps + 10))
    env = robosuite.make("Stack", **env_kwargs)
    probe = Probe(env)
    image_keys = {f"{c}_image" for c in cameras} if cameras else set()
    max_attempts = args.max_attempts or 3 * args.demos + 5

    env_args = {
        "env_name": "Stack",
        "type": 1,  # robomimic EnvType.ROBOSUITE_TYPE
        "env_version": robosuite.__version__,
        "env_kwargs": env_kwargs,
    }

    kept, attempts, lengths = [], 0, []
    t0 = time.time()
    while len(kept) < args.demos and attempts < max_attempts:
        seed_episode(env, args.seed, attempts)
        steps, success, phase = run_demo(env, probe, args.max_steps, args.extra_steps)
        # get_xml() saves the compiled model, runtime edits included: env.reset() hides the sites by negating
        # their alpha, so the recorded XML carries those negative alphas, as robosuite's own recordings do
        xml = env.sim.model.get_xml()
        print(
            f"attempt {attempts}: {'success' if success else 'FAIL (' + phase + ')'} in {len(steps)} steps",
            file=sys.stderr,
        )
        if success:
            kept.append((steps, xml, [args.seed, attempts]))
            lengths.append(len(steps))
        attempts += 1
    env.close()

    summary = {
        "robot": args.robot,
        "kept": len(kept),
        "attempts": attempts,
        "success_rate": round(len(kept) / max(attempts, 1), 3),
        "lengths": lengths,
        "seconds": round(time.time() - t0, 1),
    }
    if args.dry_run:
        print(json.dumps(summary))
        return 0
    if len(kept) < args.demos:
        print(json.dumps(summary))
        print(f"only {len(kept)} of {args.demos} demos succeeded; nothing written", file=sys.stderr)
        return 1

    out = os.path.abspath(args.out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = f"{out}.tmp-{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            total = 0
            for i, (steps, xml, seed_used) in enumerate(kept):
                write_demo(data.create_group(f"demo_{i}"), steps, xml, image_keys, seed_used)
                total += len(steps)
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(env_args)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    summary["out"] = out
    summary["bytes"] = os.path.getsize(out)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
