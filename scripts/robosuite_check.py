#!/usr/bin/env python
"""Replay the recorded states of a robomimic-layout HDF5 file inside robosuite itself and report per demo.

Runs with the robosuite virtual environment's python (scripts/setup_robosuite_venv.sh):

    MUJOCO_GL=egl .venv-robosuite/bin/python scripts/robosuite_check.py \
        tests/fixtures/robosuite/stack_panda.hdf5 [--demos 0 3] [--json out.jsonl] [--replay]

For each demo, the way robomimic's EnvRobosuite.reset_to loads a recorded episode: build the env from
data.attrs["env_args"], env.reset(), env.reset_from_xml_string(model_file) (robosuite 1.5.2 runs the xml
through env.edit_model_xml inside _initialize_sim, which re-points absolute asset paths that contain a
`robosuite` directory at this machine's install), env.sim.reset(), then for every recorded state
env.sim.set_state_from_flattened(state) and env.sim.forward(). One JSON line per demo:

    demo, loaded (model loaded), error (if not), nq, nv, state_dim, num_states,
    max_abs_state_diff (max |state read back - state set| over all states),
    cubeA_first, cubeA_last, cubeB_first, cubeB_last (world positions of the cube bodies),
    success_last (env._check_success() at the last state), seconds
    and with --replay: replay_max_abs_state_diff, replay_success_last (open-loop replay of the actions)

Camera observations are switched off in the rebuilt env unless --render (they are not needed to set states and
cost ~50 ms a frame on a CPU renderer). The file may come from other tools; nothing here assumes our recorder.
Exits 0 when it ran, whatever the checks found.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py
import numpy as np
import robosuite


def demo_names(data, wanted):
    names = sorted(data.keys(), key=lambda n: (len(n), n))
    if wanted:
        sel = []
        for w in wanted:
            name = w if str(w).startswith("demo_") else f"demo_{w}"
            if name not in data:
                raise SystemExit(f"no {name} in file (has {', '.join(names)})")
            sel.append(name)
        return sel
    return names


def build_env(env_args, render):
    kwargs = dict(env_args["env_kwargs"])
    if not render:
        kwargs.update(has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
    return robosuite.make(env_args["env_name"], **kwargs)


def body_pos(env, name):
    try:
        i = env.sim.model.body_name2id(name)
    except Exception:
        return None
    return [round(float(x), 6) for x in env.sim.data.body_xpos[i]]


def cube_body(env, attr, fallback):
    obj = getattr(env, attr, None)
    return obj.root_body if obj is not None else fallback


def check_demo(env, grp, replay=False):
    out = {}
    states = np.asarray(grp["states"][()], dtype=np.float64)
    out["num_states"] = int(states.shape[0])
    out["state_dim"] = int(states.shape[1]) if states.ndim == 2 else None
    xml = grp.attrs.get("model_file")
    if isinstance(xml, bytes):
        xml = xml.decode("utf-8")
    env.reset()
    try:
        if xml is None:
            raise KeyError("demo has no model_file attribute")
        env.reset_from_xml_string(xml)
        env.sim.reset()
        out["loaded"] = True
    except Exception as exc:  # report, keep going
        out["loaded"] = False
        out["error"] = f"{type(exc).__name__}: {exc}"
        return out
    out["nq"], out["nv"] = int(env.sim.model.nq), int(env.sim.model.nv)
    expected = 1 + env.sim.model.nq + env.sim.model.nv
    if out["state_dim"] != expected:
        out["error"] = f"state dim {out['state_dim']} != 1 + nq + nv = {expected}"
        return out
    a_name = cube_body(env, "cubeA", "cubeA_main")
    b_name = cube_body(env, "cubeB", "cubeB_main")
    max_diff = 0.0
    for t, s in enumerate(states):
        env.sim.set_state_from_flattened(s)
        env.sim.forward()
        back = env.sim.get_state().flatten()
        max_diff = max(max_diff, float(np.max(np.abs(back - s))))
        if t == 0:
            out["cubeA_first"], out["cubeB_first"] = body_pos(env, a_name), body_pos(env, b_name)
    out["cubeA_last"], out["cubeB_last"] = body_pos(env, a_name), body_pos(env, b_name)
    out["max_abs_state_diff"] = max_diff
    out["success_last"] = bool(env._check_success())
    if replay and "actions" in grp:
        out.update(replay_actions(env, states, np.asarray(grp["actions"][()], dtype=np.float64)))
    return out


def replay_actions(env, states, actions):
    """Open-loop replay: set the first state, step the recorded actions, compare with the recorded states.

    The OSC controller pulls the arm's nullspace toward its `initial_joint`, which robosuite takes at reset
    (with initialization noise at record time, the noise-free init_qpos after a deterministic xml reset).
    Setting a state does not update it, so we set it to the recorded first arm qpos, as the recording had."""
    env.sim.set_state_from_flattened(states[0])
    env.sim.forward()
    robot = env.robots[0]
    for arm in robot.arms:
        ctrl = robot.part_controllers[arm]
        robot.composite_controller.update_state()
        ctrl.update_initial_joints(env.sim.data.qpos[ctrl.qpos_index])
    robot.composite_controller.reset()
    worst = 0.0
    for t in range(len(actions)):
        if t > 0:
            worst = max(worst, float(np.max(np.abs(env.sim.get_state().flatten() - states[t]))))
        env.step(actions[t])
    return {"replay_max_abs_state_diff": worst, "replay_success_last": bool(env._check_success())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path", help="robomimic-layout HDF5 file")
    ap.add_argument("--demos", nargs="*", default=None, help="demo names or indices (default: all)")
    ap.add_argument("--json", default=None, help="also write the JSON lines to this file")
    ap.add_argument(
        "--render", action="store_true", help="keep the recorded camera settings in the rebuilt env"
    )
    ap.add_argument(
        "--replay",
        action="store_true",
        help="also replay the recorded actions open-loop from the first state and report the largest "
        "state difference (replay_max_abs_state_diff) and replay_success_last",
    )
    args = ap.parse_args(argv)

    lines = []
    with h5py.File(args.path, "r") as f:
        data = f["data"]
        env_args = json.loads(data.attrs["env_args"])
        env = build_env(env_args, args.render)
        header = {
            "file": os.path.abspath(args.path),
            "env_name": env_args.get("env_name"),
            "env_version_recorded": env_args.get("env_version"),
            "robosuite_version": robosuite.__version__,
            "robots": env_args["env_kwargs"].get("robots"),
            "demos_in_file": len(data.keys()),
        }
        print(json.dumps(header), flush=True)
        lines.append(header)
        for name in demo_names(data, args.demos):
            t0 = time.time()
            rec = {"demo": name}
            try:
                rec.update(check_demo(env, data[name], replay=args.replay))
            except Exception as exc:
                rec.setdefault("loaded", False)
                rec["error"] = f"{type(exc).__name__}: {exc}"
            rec["seconds"] = round(time.time() - t0, 2)
            print(json.dumps(rec), flush=True)
            lines.append(rec)
        env.close()
    if args.json:
        with open(args.json, "w") as fh:
            for rec in lines:
                fh.write(json.dumps(rec) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
