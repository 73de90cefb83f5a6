"""Simulator speed: physics steps/s, control steps/s without rendering, render fps per camera, each
beside bare `mujoco.mj_step` / `mujoco.Renderer` on the same model in the same run."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import time

import mujoco
import numpy as np
from _report import pin_to_one_core, report, table

from rocoda_torch.sim.record import record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import TASKS, make_task


def timed(fn, min_seconds: float) -> float:
    """Calls per second of `fn`, measured over at least `min_seconds`."""
    fn()  # warm up (renderer context, caches)
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return n / elapsed


def control_speed(
    env: TaskEnv, actions: np.ndarray, initial: np.ndarray, seconds: float
) -> tuple[float, float]:
    """Control steps/s of our env replaying expert actions, and bare mj_step substeps/s on the same model."""
    state = {"t": 0}

    def ours():
        if state["t"] == len(actions):
            env.set_state(initial)
            state["t"] = 0
        env.step(actions[state["t"]])
        state["t"] += 1

    ours_rate = timed(ours, seconds)
    m, d = env.model, mujoco.MjData(env.model)
    d.qpos[:] = env.scene.data.qpos
    d.ctrl[:] = env.scene.data.ctrl
    bare_rate = timed(lambda: mujoco.mj_step(m, d, nstep=100), seconds) * 100
    return ours_rate, bare_rate


def render_speed(env: TaskEnv, camera: str, size: int, seconds: float) -> tuple[float, float]:
    """fps of Scene.render and of a bare mujoco.Renderer with the same (shadowless) scene flags."""
    ours = timed(lambda: env.scene.render(camera, size, size), seconds)
    r = mujoco.Renderer(env.model, size, size)

    def bare():
        r.update_scene(env.scene.data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.render()

    bare_rate = timed(bare, seconds)
    r.close()
    return ours, bare_rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a run of under a minute")
    args = parser.parse_args()
    seconds = 0.5 if args.quick else 3.0
    pinned = pin_to_one_core()
    rows, results = [], {}
    render_rows = []
    tasks = ["stack_three"] if args.quick else sorted(TASKS)
    for name in tasks:
        env = TaskEnv(make_task(name))
        attempt = record_expert(env, seed=0, index=0)
        ep = attempt.episode
        ctrl_rate, bare_phys = control_speed(env, ep.actions, ep.states[0], seconds)
        env.set_state(ep.states[len(ep) // 2])
        rows.append(
            [
                name,
                f"{ctrl_rate:,.0f}",
                f"{ctrl_rate * env.substeps:,.0f}",
                f"{bare_phys:,.0f}",
                f"{bare_phys / env.substeps:,.0f}",
                f"{bare_phys / (ctrl_rate * env.substeps):.2f}",
            ]
        )
        if name == "stack_three":
            results["control_steps_per_s"] = ctrl_rate
        for camera in env.task.cameras:
            for size in (84, 128):
                ours, bare = render_speed(env, camera, size, seconds / 2)
                render_rows.append(
                    [name, camera, f"{size}x{size}", f"{ours:,.0f}", f"{bare:,.0f}", f"{bare / ours:.2f}"]
                )
                if name == "stack_three" and camera == "agentview" and size == 84:
                    results["render_fps_84"] = ours
                    results["render_ratio_vs_bare"] = bare / ours
        env.scene.close()
    body = (
        f"One process, {pinned}. Control steps replay a recorded expert demo (delta end-effector actions, "
        f"{env.substeps} physics substeps of {env.model.opt.timestep * 1000:.1f} ms each per 20 Hz "
        "control step); "
        "bare figures run `mujoco.mj_step` on the same model.\n\n"
        + table(
            [
                "task",
                "control steps/s",
                "physics steps/s (ours)",
                "bare mj_step steps/s",
                "bare control-equivalent steps/s",
                "bare / ours",
            ],
            rows,
        )
        + "\n\nRendering (shadows off, as Scene renders by default; bare `mujoco.Renderer` given the "
        "same flags):\n\n"
        + table(
            ["task", "camera", "size", "Scene.render fps", "bare Renderer fps", "bare / ours"], render_rows
        )
        + "\n\nTargets: control steps/s >= 1,000 on stack_three on one core; rendering within 1.3x of bare."
    )
    report("sim_speed", "Simulator speed", body, results, args.quick)


if __name__ == "__main__":
    main()
