"""Pictures for docs/tasks.md: every built-in task from every camera, at the start, mid-way and at the end
of one expert demo. Writes docs/images/task_<name>.png."""

from __future__ import annotations

import os

# Headless rendering unless the caller chose a backend; must precede the first mujoco import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.pictures import label
from rocoda_torch.sim.record import record_expert
from rocoda_torch.sim.task_env import TaskEnv
from rocoda_torch.sim.tasks import TASKS, make_task

OUT = Path(__file__).resolve().parent.parent / "docs" / "images"


def task_picture(name: str, size: int) -> np.ndarray:
    env = TaskEnv(make_task(name))
    ep = record_expert(env, seed=0, index=0).episode
    steps = {"start": 0, "middle": len(ep) // 2, "end": len(ep) - 1}
    rows = []
    for camera in env.task.cameras:
        tiles = []
        for when, t in steps.items():
            env.set_state(ep.states[t])
            tiles.append(label(env.render(camera, size, size), f"{camera} / {when} (t={t})"))
        rows.append(np.concatenate(tiles, axis=1))
    env.scene.close()
    return np.concatenate(rows, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=224)
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name in sorted(TASKS):
        path = OUT / f"task_{name}.png"
        Image.fromarray(task_picture(name, args.size)).save(path)
        print(path)


if __name__ == "__main__":
    main()
